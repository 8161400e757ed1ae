"""The prebuilt packers and parsers (mavlink_bridge.wire) against pymavlink itself: frames byte for
byte, unsigned and signed, random and extreme values; pymavlink's own parser accepts ours (and
verifies their signatures); ours decodes pymavlink's frames to the same fields and header."""
from __future__ import annotations

import math
import random
import time

import pytest

from mavlink_bridge import codec, wire
from mavlink_bridge.cosim import ControllerProcess
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport, UdpTransport
from run_core.scenario import load_scenario

mav = wire.mav
KEY = bytes(range(7, 39))
_INT = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
        "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
        "uint64_t": (0, 2**64 - 1)}
_FLOAT_EXTREMES = (0.0, -0.0, math.inf, -math.inf, math.nan, 3.4028234663852886e38, -3.4028234663852886e38,
                   1.401298464324817e-45, -1.17549435e-38, 1.0)
#: every message of the dialect without text fields (the generator is generic, not per message)
ALL = [cls for cls in mav.mavlink_map.values() if "char" not in cls.fieldtypes]


class _Frames:
    def __init__(self):
        self.frames = []

    def write(self, data):
        self.frames.append(bytes(data))


def _endpoint(key=None, sysid=1, compid=191):
    m = mav.MAVLink(_Frames(), sysid, compid)
    if key is not None:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = key, True, 5
        m.signing.timestamp = 0xABCDEF012345        # > 2^40: the 48-bit field is filled
    return m


def _value(rng, ftype, extreme):
    if ftype in _INT:
        lo, hi = _INT[ftype]
        return rng.choice((lo, hi, 0)) if extreme else rng.randint(lo, hi)
    if extreme:
        return rng.choice(_FLOAT_EXTREMES)
    return rng.uniform(-1e6, 1e6) if rng.random() < 0.5 else rng.uniform(-1.0, 1.0)


def _values(rng, cls, extreme):
    n = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return tuple([_value(rng, t, extreme) for _ in range(n[f])] if n[f] else _value(rng, t, extreme)
                 for f, t in zip(cls.fieldnames, cls.fieldtypes))


def _same(a, b):
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b and math.copysign(1, a) == math.copysign(1, b)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_frames_are_byte_identical_to_pymavlink_for_every_message(key):
    rng = random.Random(17)
    ours, theirs = _endpoint(key), _endpoint(key)
    for cls in ALL:
        w = wire.MessageWire(cls)
        for i in range(6):
            values = _values(rng, cls, extreme=i % 2 == 1)
            frame = w.pack(ours, values)
            theirs.send(cls(*values))
            assert frame == theirs.file.frames[-1], cls.msgname
            assert (ours.seq, ours.signing.timestamp) == (theirs.seq, theirs.signing.timestamp)
    assert ours.total_bytes_sent == theirs.total_bytes_sent
    assert ours.seq == len(ALL) * 6 % 256


def test_messages_with_text_are_refused():
    with pytest.raises(ValueError, match="STATUSTEXT"):
        wire.MessageWire(mav.MAVLink_statustext_message)


def test_all_zero_payload_keeps_one_byte_as_pymavlink_does():
    ours, theirs = _endpoint(), _endpoint()
    w = wire.BY_ID[mav.MAVLINK_MSG_ID_HEARTBEAT]
    frame = w.pack(ours, (0, 0, 0, 0, 0, 0))
    theirs.send(w.cls(0, 0, 0, 0, 0, 0))
    assert frame == theirs.file.frames[-1] and frame[1] == 1


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_pymavlink_parses_and_verifies_our_frames(key):
    rng = random.Random(3)
    ours, twin = _endpoint(key), _endpoint(key)
    receivers = [mav.MAVLink(None, 1, 1), mav.MAVLink(None, 1, 1)]
    if key is not None:
        for r in receivers:
            r.signing.secret_key = key
            r.signing.allow_unsigned_callback = lambda _m, _id: False
    for w in wire.BY_ID.values():
        for i in range(20):
            values = _values(rng, w.cls, extreme=i % 3 == 0)
            twin.send(w.cls(*values))
            got = [r.parse_buffer(f) for r, f in zip(receivers, (w.pack(ours, values), twin.file.frames[-1]))]
            assert [len(g) for g in got] == [1, 1], w.cls.msgname
            m, theirs = got[0][0], got[1][0]
            assert m.get_msgId() == w.msg_id and m._signed == (key is not None)
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
            assert all(_same(getattr(m, f), getattr(theirs, f)) for f in w.fields), w.cls.msgname
    assert receivers[0].signing.badsig_count == 0 and receivers[0].signing.goodsig_count == (
        20 * len(wire.BY_ID) if key else 0)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_our_decode_equals_pymavlinks_for_its_frames(key):
    rng = random.Random(5)
    sender = _endpoint(key)
    receiver = mav.MAVLink(None, 1, 1)
    receiver.signing.secret_key = key
    for w in wire.BY_ID.values():
        for i in range(20):
            sender.send(w.cls(*_values(rng, w.cls, extreme=i % 3 == 0)))
            frame = sender.file.frames[-1]
            theirs = receiver.decode(bytearray(frame))
            mine = w.decode(frame, key is not None, key is not None)
            assert type(mine) is type(theirs)
            assert all(_same(getattr(mine, f), getattr(theirs, f)) for f in w.fields), w.cls.msgname
            assert vars(mine.get_header()) == vars(theirs.get_header())
            assert (mine._signed, mine._link_id, mine._crc) == (theirs._signed, theirs._link_id, theirs._crc)
            assert mine.get_msgbuf() == bytes(theirs.get_msgbuf()) and mine._payload == bytes(theirs._payload)
            assert mine.get_type() == theirs.get_type() and mine.to_dict().keys() == theirs.to_dict().keys()


def test_link_interleaves_prebuilt_and_pymavlink_frames_on_one_signed_stream():
    """Link.send (pymavlink) and Link.send_wire (prebuilt) share sequence and signing stream: a
    signed receiver accepts every frame, none as a replay."""
    a, b = MemoryTransport.pair()
    with Link(a, LinkConfig(1, 191, KEY)) as tx, Link(b, LinkConfig(1, 1, KEY)) as rx:
        rx.expect_peer((1, 191))
        got = []
        for k in range(50):
            tx.send_wire((wire.IBVS_DIAGNOSTICS, (k, 1.0, 2.0, [3.0, 4.0])),
                         (wire.THRUST_TORQUE_SETPOINT, (k, 40.0, [0.1, 0.2, 0.3], 1, 1)))
            tx.send(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            got += rx.poll(1.0) + rx.poll(1.0)
        assert rx.rejections == {}
        assert [m.get_type() for m in got[:3]] == ["IBVS_DIAGNOSTICS", "THRUST_TORQUE_SETPOINT", "HEARTBEAT"]
        assert len(got) == 150 and all(m._signed for m in got)
        assert [m.get_seq() for m in got] == [i % 256 for i in range(150)]
        assert [m.time_usec for m in got if m.get_type() == "THRUST_TORQUE_SETPOINT"] == list(range(50))


def test_a_bad_frame_inside_a_datagram_is_counted_and_spares_the_others():
    a, b = MemoryTransport.pair()
    with Link(a, LinkConfig(1, 191, KEY)) as tx, Link(b, LinkConfig(1, 1, KEY)) as rx:
        rx.expect_peer((1, 191))
        good = [wire.ATTITUDE.pack(tx.mav, (1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
                wire.LOCAL_POSITION_NED.pack(tx.mav, (1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)),
                wire.IMAGE_FEATURES.pack(tx.mav, (1000, [1.0] * 8, [2.0] * 8, 0, 1, 1))]
        forged = bytearray(good[1])
        forged[-1] ^= 0xFF                                        # signature broken
        crc = bytearray(good[2])
        crc[12] ^= 0x01                                           # payload bit flip: CRC fails
        stranger = _endpoint(KEY, 1, 99)
        stranger.signing.timestamp = tx.mav.signing.timestamp
        a.send(good[0] + bytes(forged) + b"\x00junk" + bytes(crc)
               + wire.BY_ID[mav.MAVLINK_MSG_ID_HEARTBEAT].pack(stranger, (1, 2, 3, 4, 5, 6)) + good[2])
        got = rx.poll(1.0)
        assert [m.get_type() for m in got] == ["ATTITUDE", "IMAGE_FEATURES"]
        assert rx.rejections == {"bad_signature": 1, "garbage": 1, "bad_crc": 1}
        assert rx.foreign_heartbeats == 1


def test_one_datagram_each_way_with_a_controller_process(tmp_path):
    """The controller process answers each state datagram (three frames) with one datagram: the
    setpoint, then IBVS_DIAGNOSTICS, both with the state's stamp."""
    scenario = load_scenario("paper", duration_s=1.0)
    udp = UdpTransport("127.0.0.1", 0, listen=True)
    with Link(udp, LinkConfig(1, 1)) as plant:
        plant.expect_peer((1, 191))
        proc = ControllerProcess("udpout:127.0.0.1:%d" % udp.address[1], scenario, "torque", None,
                                 tmp_path / "controller.log", "controller:make_controller")
        out = {n: 0.01 for n in ("x", "y", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")}
        out.update(z=-55.0, img_u=320.0, img_v=240.0, visible=1.0)
        try:
            deadline = time.monotonic() + 30.0
            while not udp.peer and time.monotonic() < deadline:     # its HEARTBEAT names it
                plant.poll(0.1)
            replies = []
            for k in range(20):
                plant.send_wire(*codec.state_fields(out, k * 0.002))
                while True:
                    data = udp.recv(5.0)
                    assert data is not None, "no answer"
                    msgs = plant._ingest(data)
                    if any(m.get_type() == "THRUST_TORQUE_SETPOINT" for m in msgs):
                        replies.append(msgs)
                        break
            for _ in range(3):
                plant.send(codec.heartbeat("vehicle", active=False))
            assert proc.stop(10.0)["controller_exit_code"] == 0
        finally:
            proc.stop(0.0)
    assert plant.rejections == {}
    for k, msgs in enumerate(replies):
        assert [m.get_type() for m in msgs] == ["THRUST_TORQUE_SETPOINT", "IBVS_DIAGNOSTICS"]
        assert msgs[0].time_usec == msgs[1].time_usec == k * 2000


def test_the_crc_fallback_for_a_pymavlink_without_fastcrc_agrees():
    """pymavlink 2.4.40 (the declared lower bound) has no mcrf4xx: wire then uses its x25crc."""
    slow = wire._mcrf4xx_of(wire.mav.x25crc)
    rng = random.Random(7)
    for n in (0, 1, 9, 255):
        data = bytes(rng.randrange(256) for _ in range(n))
        for init in (0xFFFF, 0x0000, 0xBEEF):
            assert slow(data, init) == wire.mcrf4xx(data, init)


def test_the_controller_takes_the_cameras_features_and_nothing_else_from_the_camera(tmp_path):
    """A vehicle (SITL, real) sends IMAGE_FEATURES from its camera component (1, 100), on the
    camera's clock (here 37 ms newer, as through ArduPilot SITL), and the state from its autopilot
    (1, 1): with ``--state-window 0.1`` (what helivs sitl sets) the controller steps on every one;
    anything else from the camera component is refused as wrong_source."""
    scenario = load_scenario("paper", duration_s=1.0)
    udp = UdpTransport("127.0.0.1", 0, listen=True)
    mav = wire.mav
    cam = mav.MAVLink(None, 1, mav.MAV_COMP_ID_CAMERA)
    with Link(udp, LinkConfig(1, 1)) as ap:
        ap.expect_peer((1, 191))
        proc = ControllerProcess("udpout:127.0.0.1:%d" % udp.address[1], scenario, "rate", None,
                                 tmp_path / "controller.log", "controller:make_controller",
                                 ("--state-window", "0.1"))
        out = {n: 0.01 for n in ("x", "y", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")}
        out.update(z=-55.0, img_u=320.0, img_v=240.0, visible=1.0)
        try:
            deadline = time.monotonic() + 60.0
            while not udp.peer and time.monotonic() < deadline:
                ap.poll(0.1)
            answers = 0
            for k in range(10):
                att, pos, _ = codec.state_messages(out, k * 0.02)
                feat = codec.state_messages(out, k * 0.02 + 0.037)[2]
                ap.send(att, pos)
                udp.send(feat.pack(cam))                              # the camera's frame
                udp.send(mav.MAVLink_attitude_message(0, 9, 9, 9, 9, 9, 9).pack(cam))   # refused
                t_end = time.monotonic() + (30.0 if k == 0 else 5.0)
                while time.monotonic() < t_end:
                    msgs = ap.poll(0.5)
                    if any(m.get_type() == "SET_ATTITUDE_TARGET" for m in msgs):
                        answers += 1
                        break
                else:
                    break                                         # no answer: fail below
            assert answers == 10
        finally:
            proc.stop(5.0)
