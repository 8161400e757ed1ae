"""The compiled readers and writers of the control loop (mavlink_bridge.loopjit) against the
reference path (wire.FrameGroup + codec) and pymavlink: byte for byte, value for value, and the
same verdict for every odd or corrupted datagram (a compiled one may only decline, never differ)."""
from __future__ import annotations

import math
import os
import random
import struct
import time

import numpy as np
import pytest

from controller.types import Command
from mavlink_bridge import codec, loopjit, wire
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport
from run_core import direct as divergence

mav = wire.mav
NUMBA_INTERPRETED = os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0")
VEHICLE, CONTROLLER = (1, 1), (1, 191)
NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v", "visible")
EXTREMES = (0.0, -0.0, math.inf, -math.inf, math.nan, 3.4028234663852886e38, -1.401298464324817e-45,
            1.17549435e-38, 7e-46, 1e-300, 123456.789)


def _endpoint(ids):
    return mav.MAVLink(None, *ids)


def _outputs(rng, extreme, wide=1e3):
    def one():
        if extreme and rng.random() < 0.2:
            return rng.choice(EXTREMES)
        return rng.uniform(-wide, wide) if rng.random() < 0.5 else rng.uniform(-1.0, 1.0)
    o = {n: one() for n in NAMES[:-1]}
    o["visible"] = 1.0 if rng.random() < 0.8 else 0.0
    return o


def _ref_state(o, t, ids=VEHICLE, seq=0):
    """The reference chunk of a state, and the endpoint after it (None: frame by frame)."""
    m = _endpoint(ids)
    m.seq = seq
    try:
        chunk = codec.STATE_GROUP.pack(m, codec.state_fields(o, t))
    except OverflowError:                    # struct refuses a float beyond float32's range
        chunk = "overflow"
    return chunk, m


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "extreme"])
def test_the_state_writer_packs_the_reference_bytes_or_declines_where_it_declines(extreme):
    rng = random.Random(3)
    writer = loopjit.StateWriter(NAMES)
    declined = 0
    for k in range(3000):
        o, t, seq = _outputs(rng, extreme), rng.randrange(0, 10**7) * 0.002, rng.randrange(256)
        ref, m_ref = _ref_state(o, t, seq=seq)
        m = _endpoint(VEHICLE)
        m.seq = seq
        ours = writer.pack(m, np.array([o[n] for n in NAMES]), t)
        if isinstance(ref, bytes):
            assert ours == ref, (k, o, t)
            assert (m.seq, m.total_packets_sent, m.total_bytes_sent) == (
                m_ref.seq, m_ref.total_packets_sent, m_ref.total_bytes_sent)
        else:                                # None (a payload ends in a zero byte) or an overflow
            assert ours is None, (k, o, t, ref)
            assert (m.seq, m.total_packets_sent) == (seq, 0)       # nothing advanced
            declined += 1
    assert 0 < declined < 3000 and (declined > 300) == extreme or not extreme


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "extreme"])
def test_the_nominal_state_writer_declines_exactly_what_the_plant_judges(extreme):
    """pack(nominal=True): the same bytes as pack() when divergence_reason finds nothing and the
    feature is visible, else None with nothing advanced (the plant node then judges the state)."""
    rng = random.Random(5)
    names = [*NAMES, "thrust_extra", "rotor_extra"]       # the FMU's vector: more names, another order
    rng.shuffle(names)
    writer = loopjit.StateWriter(names)
    lim = divergence.ATTITUDE_LIMIT_RAD
    taken = judged = 0
    for k in range(3000):
        o = _outputs(rng, extreme, wide=2.0)
        for att in ("phi", "theta"):         # around the attitude limit, on both sides
            if rng.random() < 0.3:
                o[att] = rng.choice((lim, -lim, math.nextafter(lim, 2.0), -math.nextafter(lim, 2.0),
                                     rng.uniform(-1.2, 1.2)))
        if rng.random() < 0.1:
            o["visible"] = rng.choice((0.5, 0.51, math.nan))
        o["thrust_extra"], o["rotor_extra"] = math.nan, 1e300     # not in the state: never judged
        t, seq = rng.randrange(0, 10**7) * 0.002, rng.randrange(256)
        y = np.array([o[n] for n in names])
        m, m_plain = _endpoint(VEHICLE), _endpoint(VEHICLE)
        m.seq = m_plain.seq = seq
        ours, plain = writer.pack(m, y, t, nominal=True), writer.pack(m_plain, y, t)
        nominal = divergence.divergence_reason(o) is None and o["visible"] > 0.5
        if nominal and plain is not None:
            assert ours == plain, (k, o)
            assert (m.seq, m.total_packets_sent) == (m_plain.seq, m_plain.total_packets_sent)
            taken += 1
        else:
            assert ours is None, (k, o, divergence.divergence_reason(o))
            assert (m.seq, m.total_packets_sent) == (seq, 0)
            judged += not nominal
    assert taken > 300 and judged > 300


def test_pymavlink_parses_the_written_state():
    o = {n: 0.25 * (i + 1) for i, n in enumerate(NAMES)}
    o["visible"] = 1.0
    chunk = loopjit.StateWriter(NAMES).pack(_endpoint(VEHICLE), np.array([o[n] for n in NAMES]), 1.234)
    rx = mav.MAVLink(None)
    msgs = rx.parse_buffer(chunk)
    assert [m.get_type() for m in msgs] == ["ATTITUDE", "LOCAL_POSITION_NED", "IMAGE_FEATURES"]
    att, pos, feat = msgs
    assert (att.time_boot_ms, pos.time_boot_ms, feat.time_usec) == (1234, 1234, 1234000)
    assert (att.roll, pos.x, pos.vz, feat.u[0], feat.v[0], feat.count, feat.visible) == (
        o["phi"], o["x"], o["vz"], o["img_u"], o["img_v"], 1, 1)
    assert rx.total_receive_errors == 0


def _state_chunk(rng, o, t, ids=VEHICLE):
    return _ref_state(o, t, ids, rng.randrange(256))[0]


def _corrupt(rng, chunk):
    b = bytearray(chunk)
    how = rng.randrange(4)
    if how == 0:
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)          # a bit anywhere (CRC, header, payload)
    elif how == 1:
        return bytes(b[:rng.randrange(len(b))])                  # truncated
    elif how == 2:
        return bytes(b) + bytes([rng.randrange(256)])              # one byte too many
    else:
        i = rng.choice(codec.STATE_GROUP.starts[False])
        b[i + rng.randrange(10)] = rng.randrange(256)            # a header byte
    return bytes(b)


def _reference_reading(chunk, limits):
    """What the reference path takes from a chunk: None, or (z, stamps) when nominal."""
    v = codec.STATE_GROUP.unpack(chunk, False, bytes(VEHICLE))
    if v is None:
        return None
    if not (v[codec._COUNT] == 1 and v[codec._VISIBLE] & 1 and codec.state_values_problem(v, limits) is None):
        return "judged"                      # taken whole, but judged by the reference path
    z = np.empty(15)
    codec.pack_state(v, z)
    return z, codec.state_values_times(v)


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "extreme"])
def test_the_state_reader_takes_what_the_reference_takes_with_the_same_values(extreme):
    rng = random.Random(5)
    limits = codec.StateLimits(angle_max_rad=3.0, rate_max_rad_s=3.3)
    reader = loopjit.StateReader(limits, VEHICLE)
    seen = {"taken": 0, "declined": 0}
    for k in range(3000):
        o, t = _outputs(rng, extreme, wide=3.5), rng.randrange(0, 10**6) * 0.002
        chunk = _state_chunk(rng, o, t, VEHICLE if rng.random() < 0.9 else (1, 2))
        if not isinstance(chunk, bytes):
            continue
        if rng.random() < 0.3:
            chunk = _corrupt(rng, chunk)
        ref, ours = _reference_reading(chunk, limits), reader.read(chunk)
        if isinstance(ref, tuple):
            assert ours is not None, (k, o)
            assert np.array_equal(ours[:15], ref[0], equal_nan=True) and tuple(ours[15:]) == ref[1]
            seen["taken"] += 1
        else:
            assert ours is None, (k, o, ref)
            seen["declined"] += 1
    assert seen["taken"] > 100 and seen["declined"] > 100


def test_the_state_reader_declines_stamps_outside_the_window_as_the_node_would():
    """Three messages stamped apart (each from its own time): taken only when LOCAL_POSITION_NED
    and IMAGE_FEATURES are less than the window from ATTITUDE, the controller node's own test."""
    rng = random.Random(9)
    window_us = 1000
    reader = loopjit.StateReader(codec.StateLimits(), VEHICLE, window_us)
    o = {**{n: 0.5 for n in NAMES}, "visible": 1.0}
    taken = declined = 0
    for k in range(600):
        t0 = rng.randrange(1, 10**6) * 0.002
        times = [t0 + rng.choice((0.0, 0.0005, -0.0005, 0.00099, 0.001, -0.001, 0.0011, 0.003)) for _ in range(3)]
        times[0] = t0
        parts = [codec.state_fields(o, t)[i] for i, t in enumerate(times)]
        chunk = codec.STATE_GROUP.pack(_endpoint(VEHICLE), parts)
        t_att, t_pos, t_feat = codec.state_values_times(codec.STATE_GROUP.unpack(chunk, False, bytes(VEHICLE)))
        one = abs(t_pos - t_att) < window_us and abs(t_feat - t_att) < window_us
        ours = reader.read(chunk)
        assert (ours is not None) == one, (k, times)
        taken, declined = taken + one, declined + (not one)
    assert taken > 50 and declined > 50
    parts = list(codec.state_fields(o, 1.0))
    parts[1] = codec.state_fields(o, 1.003)[1]
    chunk = codec.STATE_GROUP.pack(_endpoint(VEHICLE), parts)
    assert reader.read(chunk) is None
    assert loopjit.StateReader(codec.StateLimits(), VEHICLE).read(chunk) is not None   # no window: taken


def test_the_state_reader_declines_a_stamp_that_a_float_cannot_hold():
    o = {n: 1.0 for n in NAMES}
    m = _endpoint(VEHICLE)
    parts = list(codec.state_fields(o, 1.0))
    w, feat = parts[2]
    parts[2] = (w, (2**53 + 1, *feat[1:]))
    chunk = codec.STATE_GROUP.pack(m, parts)
    assert codec.STATE_GROUP.unpack(chunk, False, bytes(VEHICLE)) is not None
    assert loopjit.StateReader(codec.StateLimits(), VEHICLE).read(chunk) is None


def _diag(rng, extreme):
    if extreme:
        return tuple(rng.choice(EXTREMES) for _ in range(4))
    return (rng.uniform(0, 10), rng.uniform(0, 1e3), rng.uniform(-1, 1), rng.choice((0.0, rng.uniform(-1, 1))))


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "extreme"])
def test_the_reply_writer_packs_the_reference_bytes_or_declines_where_it_declines(extreme):
    rng = random.Random(7)
    limits = codec.SetpointLimits()
    writer = loopjit.ReplyWriter(VEHICLE)
    group = codec.REPLY_GROUPS["torque"]
    outcomes = set()
    for k in range(3000):
        pick = (lambda: rng.choice(EXTREMES)) if extreme else (lambda: rng.uniform(-30, 30))
        cmd = Command(abs(pick()), np.array([pick(), pick(), pick()]), np.full(3, np.nan))
        diag, stamp, seq = _diag(rng, extreme), rng.randrange(0, 2**40), rng.randrange(256)
        m_ref, m = _endpoint(CONTROLLER), _endpoint(CONTROLLER)
        m_ref.seq = m.seq = seq
        try:
            ref = group.pack(m_ref, (codec.setpoint_fields(cmd, stamp, "torque", limits, VEHICLE),
                                     codec.diagnostics_fields(diag, stamp)))
        except OverflowError:
            ref = None
        ours = writer.pack(m, stamp, cmd.u, cmd.tau, np.zeros(3), diag)
        if not all(map(math.isfinite, (cmd.u, *cmd.tau))):
            ref = None                       # a non-finite command: the node refuses to send it
        assert ours == ref, (k, cmd, diag, stamp)
        assert (m.seq, m.total_packets_sent, m.total_bytes_sent) == (
            m_ref.seq, m_ref.total_packets_sent, m_ref.total_bytes_sent) if ref else m.seq == seq
        outcomes.add(ref is None)
    assert outcomes == ({False, True} if extreme else {False, True})


def _reference_reply(chunk, limits):
    """What the reference path takes from a reply chunk: None, or the ten values when the
    setpoint and its diagnostics pass their judges."""
    v = codec.REPLY_GROUPS["torque"].unpack(chunk, False, bytes(CONTROLLER))
    if v is None:
        return None
    sp, (stamp, *diag) = codec.reply_values("torque", v, limits, VEHICLE)
    if isinstance(sp, str) or codec.diagnostics_values_problem(*diag) is not None:
        return "judged"
    return (sp.stamp_usec, sp.u, *sp.tau, stamp, *diag)


@pytest.mark.parametrize("extreme", [False, True], ids=["random", "extreme"])
def test_the_reply_reader_takes_what_the_reference_takes_with_the_same_values(extreme):
    rng = random.Random(11)
    limits = codec.SetpointLimits(thrust_max_n=80.0, tau_max=(5.0, 6.0, 7.0))
    reader = loopjit.ReplyReader(limits, VEHICLE, CONTROLLER)
    group = codec.REPLY_GROUPS["torque"]
    seen = {"taken": 0, "declined": 0}
    for k in range(4000):
        pick = (lambda: rng.choice(EXTREMES)) if extreme and rng.random() < 0.3 else (lambda: rng.uniform(-9, 9))
        cmd = Command(rng.uniform(-5, 90) if rng.random() < 0.9 else pick(), np.array([pick(), pick(), pick()]),
                      np.full(3, np.nan))
        diag = _diag(rng, extreme and rng.random() < 0.5)
        if rng.random() < 0.1:
            diag = (-1.0, *diag[1:])
        target = VEHICLE if rng.random() < 0.9 else (1, 7)
        sender = CONTROLLER if rng.random() < 0.95 else (2, 191)
        m = _endpoint(sender)
        m.seq = rng.randrange(256)
        try:
            chunk = group.pack(m, (codec.setpoint_fields(cmd, rng.randrange(2**40), "torque", limits, target),
                                   codec.diagnostics_fields(diag, rng.randrange(2**40))))
        except OverflowError:
            continue
        if chunk is None:
            continue
        if rng.random() < 0.2:
            b = bytearray(chunk)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            chunk = bytes(b)
        ref, ours = _reference_reply(chunk, limits), reader.read(chunk)
        if isinstance(ref, tuple):
            assert ours is not None, (k, cmd, diag)
            assert np.array_equal(ours, np.array(ref, float), equal_nan=True)
            seen["taken"] += 1
        else:
            assert ours is None, (k, cmd, diag, ref)
            seen["declined"] += 1
    assert seen["taken"] > 150 and seen["declined"] > 300


def test_the_reply_writer_declines_a_command_that_is_not_finite():
    writer = loopjit.ReplyWriter(VEHICLE)
    ok = dict(u=40.0, tau=np.zeros(3), rates=np.zeros(3))
    assert writer.pack(_endpoint(CONTROLLER), 2000, ok["u"], ok["tau"], ok["rates"], (1.0,) * 4) is not None
    for name, bad in (("u", math.nan), ("tau", np.array([0.0, math.inf, 0.0])), ("rates", np.array([0.0, 0.0, math.nan]))):
        m = _endpoint(CONTROLLER)
        args = {**ok, name: bad}
        assert writer.pack(m, 2000, args["u"], args["tau"], args["rates"], (math.nan,) * 4) is None, name
        assert m.seq == 0 and m.total_packets_sent == 0


def test_the_reply_writer_declines_what_it_cannot_write_exactly():
    """A stamp beyond 2**53 (the kernel works on float64 values) and diagnostics that are not all
    floats (a plug-in's trace() with an int) go the struct path, which writes them exactly."""
    writer = loopjit.ReplyWriter(VEHICLE)
    group = codec.REPLY_GROUPS["torque"]
    cmd = Command(40.0, np.array([0.1, 0.2, 0.3]), np.zeros(3))
    for stamp, diag in ((2**53 + 1, (1.0, 2.0, 3.0, 4.0)), (2000, (0, 2.0, 3.0, 4.0))):
        m, m_ref = _endpoint(CONTROLLER), _endpoint(CONTROLLER)
        ours = writer.pack(m, stamp, cmd.u, cmd.tau, cmd.rates_sp, diag)
        ref = group.pack(m_ref, (codec.setpoint_fields(cmd, stamp, "torque", codec.SetpointLimits(), VEHICLE),
                                 codec.diagnostics_fields(diag, stamp)))
        assert ref is not None and struct.unpack_from("<Q", ref, 10)[0] == stamp
        if stamp > 2**53 or not NUMBA_INTERPRETED:
            assert ours is None and m.seq == 0
            assert writer.untyped == (stamp < 2**53)       # it declines from now on, at no cost
        else:                                # interpreted, the int is simply a number: the same bytes
            assert ours == ref


def test_a_link_reads_through_the_compiled_reader_and_keeps_its_bookkeeping(tmp_path):
    """Link.expect_group(read=...): the reader's result is the item's values; counts, peer
    binding and the tlog as for the struct path; a declined chunk still goes the reference way."""
    a, b = MemoryTransport.pair()
    tx = Link(a, LinkConfig(*VEHICLE))
    rx = Link(b, LinkConfig(*CONTROLLER, tlog=str(tmp_path / "rx.tlog")))
    rx.expect_peer(VEHICLE)
    reader = loopjit.StateReader(codec.StateLimits(), VEHICLE)
    rx.expect_group(codec.STATE_GROUP, VEHICLE, read=reader.read)
    o = {**{n: 0.5 for n in NAMES}, "visible": 1.0}
    tx.send_group(codec.STATE_GROUP, codec.state_fields(o, 0.002))            # nominal: compiled
    tx.send_group(codec.STATE_GROUP, codec.state_fields({**o, "x": math.nan}, 0.004))   # judged by the node
    got = rx.poll(1.0) + rx.poll(1.0)
    assert [m[0].__class__ for m in got] == [np.ndarray, tuple]
    assert got[0][0][17] == 2000 and math.isnan(got[1][0][codec.STATE_GROUP.at(1, "x")])
    assert rx.frames_received == 6 and rx.rejected == 0
    rx.close()
    data = (tmp_path / "rx.tlog").read_bytes()
    assert len(data) == 2 * (codec.STATE_GROUP.size(False) + 3 * 8)


def test_a_signed_link_never_uses_a_compiled_reader():
    a, _ = MemoryTransport.pair()
    rx = Link(a, LinkConfig(*CONTROLLER, bytes(range(32))))
    rx.expect_group(codec.STATE_GROUP, VEHICLE, read=lambda chunk: pytest.fail("asked"))
    assert rx._read is None


def test_the_plan_covers_every_byte_of_each_payload():
    for group in (codec.STATE_GROUP, *codec.REPLY_GROUPS.values()):
        plan = loopjit.group_plan(group)
        nf, nv = plan[0], plan[1]
        fields = plan[3 + 4 * nf:].reshape(nv, 2)
        covered = sum(loopjit._WIDTH[k] for k in fields[:, 1])
        assert covered == sum(w._size for w in group.wires)
        assert plan[2] == group.size(False) == struct.calcsize("<" + "".join(
            "12x" for _ in group.wires)) + sum(w._size for w in group.wires)


class _FixedController:
    """A controller plug-in with the packed step: the same thrust ``u`` [N] at every step (NaN:
    one that goes wrong), tau and rates zero; ``trace()`` if ``with_trace``."""

    def __init__(self, u: float, with_trace: bool = True):
        self.u = u
        if with_trace:
            self.trace = lambda: (1.0, 2.0, 3.0, 4.0)

    def step_packed(self, t, z):
        return Command(self.u, np.zeros(3), np.zeros(3))

    def diagnostics(self):
        return {}


@pytest.mark.parametrize("with_trace", [True, False], ids=["compiled_writer", "reference"])
def test_a_non_finite_command_is_never_sent_on_either_path(with_trace):
    """The compiled writer declines the command and the node's own check ends the run with exit
    status 4, nothing sent, exactly as without it."""
    from mavlink_bridge.controller_node import EXIT_BAD_COMMAND, ControllerNode, ControllerNodeConfig

    a, b = MemoryTransport.pair()
    vehicle = Link(a, LinkConfig(*VEHICLE))
    node = ControllerNode(Link(b, LinkConfig(*CONTROLLER)), _FixedController(math.nan, with_trace),
                          ControllerNodeConfig(target=VEHICLE, startup_timeout_s=2.0))
    assert (node._writer is not None) == with_trace
    vehicle.send_group(codec.STATE_GROUP, codec.state_fields({**{n: 0.5 for n in NAMES}, "visible": 1.0}, 0.002))
    assert node.run() == EXIT_BAD_COMMAND and "non-finite command" in node.message
    got = []
    while (item := vehicle.poll(0.0)) or not vehicle.transport._rx.empty():
        got += item
    assert not any(m.get_msgId() == mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT for m in got)
    assert any(m.get_msgId() == mav.MAVLINK_MSG_ID_HEARTBEAT for m in got)


_LOOP_MESSAGES = {mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_IMAGE_FEATURES,
                  mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT, mav.MAVLINK_MSG_ID_IBVS_DIAGNOSTICS}


def _loop_frames(tlog):
    """(msg id, source ids, payload) of the loop's messages in a tlog, in order. Left out: the
    HEARTBEATs (they follow the wall clock) and the sequence numbers they shift, and everything
    stamped 0 (the start-up handshake repeats the first state every 0.1 s of wall clock)."""
    from mavlink_bridge import dialect
    return [(m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), bytes(m.get_payload()))
            for m in dialect.read_tlog(tlog) if m.get_msgId() in _LOOP_MESSAGES
            and getattr(m, "time_usec", None) != 0 and getattr(m, "time_boot_ms", None) != 0]


def test_publishing_first_sends_and_records_what_judging_first_does(tmp_path, monkeypatch):
    """A lockstep run with the plant node's publish-first path (and the compiled readers and
    writers) against the same run with every state judged before it is published: the same
    frames in the same order, the same trajectory, the same counters."""
    from mavlink_bridge.cosim import run_cosim
    from mavlink_bridge.plant_node import PlantNode
    from run_core.scenario import load_scenario

    scenario = load_scenario("paper", duration_s=0.5)
    original, taken = PlantNode._publish_nominal, []
    monkeypatch.setattr(PlantNode, "_publish_nominal", lambda self, vec, t: taken.append(original(self, vec, t))
                        or taken[-1])
    first = run_cosim(scenario, tmp_path / "first", transport="memory", plots=False)
    monkeypatch.setattr(PlantNode, "_publish_nominal", lambda self, vec, t: False)
    judged = run_cosim(scenario, tmp_path / "judged", transport="memory", plots=False)
    assert len(taken) == first["steps"] and all(taken)               # every state of the run went first
    assert (tmp_path / "first" / "trajectory.csv").read_bytes() == (tmp_path / "judged" / "trajectory.csv").read_bytes()
    frames = _loop_frames(tmp_path / "first" / "link.tlog")
    assert len(frames) == 5 * first["steps"] and frames == _loop_frames(tmp_path / "judged" / "link.tlog")
    for key in ("steps", "reason", "rejected_messages", "rejections", "stale_setpoints", "time_out_of_view_s",
                "out_of_view_episodes", "failsafe"):
        assert first[key] == judged[key], key
    assert first["round_trip_us"]["n"] == judged["round_trip_us"]["n"] == first["steps"] + 1


def _serve_states(compiled: bool) -> tuple:
    """A controller node served three whole state chunks (in the window, LOCAL_POSITION_NED 1.5 ms
    off, in the window again) one after the other, then the end of the run: what it did."""
    import threading

    from mavlink_bridge.controller_node import ControllerNode, ControllerNodeConfig

    a, b = MemoryTransport.pair()
    vehicle = Link(a, LinkConfig(*VEHICLE))
    node = ControllerNode(Link(b, LinkConfig(*CONTROLLER)), _FixedController(10.0), ControllerNodeConfig(target=VEHICLE))
    assert node._reader is not None
    if not compiled:
        node.link.expect_group(codec.STATE_GROUP, VEHICLE)           # the struct path only
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("status", node.run()))
    thread.start()
    o = {**{n: 0.5 for n in NAMES}, "visible": 1.0}
    answered = []
    for t, pos_off in ((0.002, 0.0005), (0.004, 0.0015), (0.006, 0.0)):
        parts = list(codec.state_fields(o, t))
        parts[1] = codec.state_fields(o, t + pos_off)[1]
        vehicle.send_group(codec.STATE_GROUP, parts)
        deadline = time.monotonic() + (0.3 if pos_off > 0.001 else 10.0)
        while time.monotonic() < deadline:
            got = [m.time_usec for m in vehicle.poll(0.01) if m.get_msgId() == mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT]
            answered += got
            if got:
                break
    vehicle.send(codec.heartbeat("vehicle", active=False))
    thread.join(10.0)
    return (result.get("status"), node.steps, answered, dict(node.link.rejections), node.states_skipped,
            node.last_stamp)


def test_the_controller_node_treats_an_out_of_window_state_alike_with_and_without_the_compiled_reader():
    compiled, reference = _serve_states(True), _serve_states(False)
    assert compiled == reference
    assert compiled[:3] == (0, 2, [2000, 6000])           # the 1.5 ms-off state is never stepped on
