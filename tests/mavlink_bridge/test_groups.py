"""The whole-datagram fast path (wire.FrameGroup, Link.expect_group) against the generic one: the
same values, and for every kind of bad or odd chunk the same verdict, rejection counts, frame
counts and signing state, so taking a datagram whole changes nothing but the time it takes."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from controller.types import Command
from mavlink_bridge import codec
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport

KEY = bytes(range(5, 37))
VEHICLE, CONTROLLER = (1, 1), (1, 191)
OUTPUTS = dict(x=13.0, y=-55.0, z=-55.0, vx=0.5, vy=-0.25, vz=0.125, phi=0.01, theta=-0.02, psi=0.3,
               p=0.1, q=-0.2, r=0.05, img_u=300.0, img_v=200.0, visible=1.0)


def _sender(key=None, ids=VEHICLE):
    a, _ = MemoryTransport.pair()
    return Link(a, LinkConfig(*ids, key))


def _receivers(key=None, peer=VEHICLE, group=codec.STATE_GROUP):
    """Two receiving links with the same configuration, one taking ``group`` whole."""
    out = []
    for whole in (True, False):
        a, _ = MemoryTransport.pair()
        link = Link(a, LinkConfig(*CONTROLLER, key))
        link.expect_peer(peer)
        if whole:
            link.expect_group(group, peer)
        out.append(link)
    if key is not None:         # one signing clock for both (each link starts at its own "now")
        out[1].mav.signing.timestamp = out[0].mav.signing.timestamp
    return out


def _chunk(tx, parts) -> bytes:
    return b"".join(w.pack(tx.mav, v) for w, v in parts)


def _flat(items, group, signed):
    """What a receiver made of one chunk: the group's values, either way."""
    if len(items) == 1 and items[0].__class__ is tuple:
        return ("whole", items[0][0])
    if len(items) == len(group.wires) and all(m.get_msgId() == w.msg_id for m, w in zip(items, group.wires)):
        return ("whole", group.values_of(items))
    return ("parts", [m.get_type() for m in items])


def _same_verdicts(chunks, key=None, peer=VEHICLE, group=codec.STATE_GROUP):
    fast, generic = _receivers(key, peer, group)
    taken = 0
    for c in chunks:
        a, b = fast._ingest(c), generic._ingest(c)
        taken += len(a) == 1 and a[0].__class__ is tuple
        fa, fb = _flat(a, group, key is not None), _flat(b, group, key is not None)
        assert fa[0] == fb[0]
        if fa[0] == "whole":
            assert all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(fa[1], fb[1]))
        else:
            assert fa[1] == fb[1]
        assert fast.rejections == generic.rejections
        assert fast.frames_received == generic.frames_received
        assert fast._streams == generic._streams
        assert fast.mav.signing.timestamp == generic.mav.signing.timestamp
    return taken, fast.rejections


def test_unpack_gives_the_fields_of_the_decoded_messages():
    tx, (rx, _) = _sender(), _receivers()
    rng = random.Random(3)
    for i in range(200):
        out = {k: rng.uniform(-50.0, 50.0) for k in OUTPUTS} | {"visible": 1.0}
        chunk = _chunk(tx, codec.state_fields(out, 0.002 * (i + 1)))
        v = codec.STATE_GROUP.unpack(chunk, False)
        assert v is not None
        assert v == codec.STATE_GROUP.values_of(codec.STATE_GROUP.messages(chunk, False, False))
        assert rx._ingest(chunk) == [(v, chunk)]


@pytest.mark.parametrize("key", [None, KEY])
def test_every_odd_chunk_gets_the_generic_verdict(key):
    """Good chunks are taken whole; a cut payload, a bad CRC, a stranger, a foreign frame inside,
    a missing or extra frame, unsigned or forged or replayed frames go the generic way and end
    the same."""
    tx, stranger = _sender(key), _sender(key, ids=(7, 1))
    rng = random.Random(5)
    chunks = []
    for i in range(40):
        out = {k: rng.uniform(-5.0, 5.0) for k in OUTPUTS} | {"visible": 1.0}
        chunks.append(_chunk(tx, codec.state_fields(out, 0.002 * (i + 1))))
    good = len(chunks)
    odd = [_chunk(tx, codec.state_fields({**OUTPUTS, "r": 0.0}, 1.0)),       # yawspeed 0: ATTITUDE cut short
           _chunk(tx, codec.state_fields({**OUTPUTS, "visible": 0.0}, 1.002)),  # visible 0: IMAGE_FEATURES cut
           _chunk(stranger, codec.state_fields(OUTPUTS, 1.004)),
           _chunk(tx, codec.state_fields(OUTPUTS, 1.006)[:2]),
           _chunk(tx, codec.state_fields(OUTPUTS, 1.008)) + _chunk(tx, codec.state_fields(OUTPUTS, 1.01)[:1]),
           _chunk(tx, (codec.state_fields(OUTPUTS, 1.012)[0], codec.state_fields(OUTPUTS, 1.012)[0],
                       codec.state_fields(OUTPUTS, 1.012)[2])),
           chunks[3]]                                                          # a replay (signed: rejected)
    bad_crc = bytearray(_chunk(tx, codec.state_fields(OUTPUTS, 1.014)))
    bad_crc[60] ^= 0x10
    mixed = _chunk(tx, codec.state_fields(OUTPUTS, 1.016))
    mixed = mixed[:59] + _chunk(stranger, codec.state_fields(OUTPUTS, 1.016)[1:2]) + mixed[59 + 59:]
    odd += [bytes(bad_crc), mixed]
    if key is not None:
        unsigned = _sender(None)
        odd.append(_chunk(unsigned, codec.state_fields(OUTPUTS, 1.018)))
        forged = bytearray(_chunk(tx, codec.state_fields(OUTPUTS, 1.02)))
        forged[-1] ^= 1
        odd.append(bytes(forged))
    taken, rejections = _same_verdicts(chunks + odd, key)
    assert taken == good + (key is None)     # unsigned, a repeated chunk is just a chunk
    expected = {"wrong_source", "bad_crc"} | ({"replay", "unsigned", "bad_signature"} if key else set())
    assert expected <= set(rejections)


def test_the_reply_group_is_taken_whole_and_decodes_as_the_messages_do():
    tx = _sender(ids=CONTROLLER)
    group = codec.REPLY_GROUPS["torque"]
    fast, generic = _receivers(peer=CONTROLLER, group=group)
    limits = codec.SetpointLimits()
    for i, tau in enumerate(((0.5, -0.25, 0.125), (30.0, 0.0, 0.0), (math.nan, 0.0, 0.0))):
        cmd = Command(45.0, np.array(tau), np.zeros(3))
        chunk = _chunk(tx, (codec.setpoint_fields(cmd, 2000 * i, "torque", limits, VEHICLE),
                            codec.diagnostics_fields((1.0, 2.0, 3.0, 4.0), 2000 * i)))
        (v, _), = fast._ingest(chunk)
        sp_msg, diag_msg = generic._ingest(chunk)
        sp, diag = codec.reply_values("torque", v, limits, VEHICLE)
        ref = codec.decode_setpoint(sp_msg, limits, VEHICLE)
        assert type(sp) is type(ref)
        if isinstance(sp, str):
            assert sp == ref
        else:
            assert (sp.stamp_usec, sp.u) == (ref.stamp_usec, ref.u) and np.array_equal(sp.tau, ref.tau)
        assert diag == (diag_msg.time_usec, diag_msg.theta_hat_norm, diag_msg.e_norm, *diag_msg.e1)


def test_the_rate_reply_group_decodes_as_the_messages_do():
    tx = _sender(ids=CONTROLLER)
    group = codec.REPLY_GROUPS["rate"]
    fast, generic = _receivers(peer=CONTROLLER, group=group)
    limits = codec.SetpointLimits()
    cmd = Command(45.0, np.zeros(3), np.array((0.5, -0.25, 11.0)))
    for rates in ((0.5, -0.25, 0.125), (0.5, -0.25, 11.0)):
        cmd = Command(45.0, np.zeros(3), np.array(rates))
        chunk = _chunk(tx, (codec.setpoint_fields(cmd, 4000, "rate", limits, VEHICLE),
                            codec.diagnostics_fields((1.0, 2.0, 3.0, 4.0), 4000)))
        (v, _), = fast._ingest(chunk)
        sp_msg, _ = generic._ingest(chunk)
        sp, diag = codec.reply_values("rate", v, limits, VEHICLE)
        ref = codec.decode_setpoint(sp_msg, limits, VEHICLE)
        if isinstance(ref, str):
            assert sp == ref == "rate_out_of_range"
        else:
            assert sp.stamp_usec == ref.stamp_usec and sp.u == ref.u and np.array_equal(sp.rates, ref.rates)
        assert diag[0] == 4000


def test_a_bad_state_taken_whole_is_rejected_by_name_as_when_it_comes_in_parts():
    """The controller node's check of a whole state: NaN, out of range and too many features are
    rejected with the names the per-message check gives."""
    limits = codec.StateLimits()
    tx = _sender()
    for change, reason in (({"phi": math.nan}, "non_finite_state"), ({"x": 2e6}, "state_out_of_range"),
                           ({"img_u": math.inf}, "non_finite_state"), ({}, None),
                           ({"r": -101.0}, "state_out_of_range"), ({"vz": math.nan}, "non_finite_state"),
                           ({"img_v": -2e6}, "state_out_of_range"), ({"psi": 100.0, "vx": -1e3}, None)):
        chunk = _chunk(tx, codec.state_fields({**OUTPUTS, **change}, 0.5))
        v = codec.STATE_GROUP.unpack(chunk, False)
        per_message = [codec.state_problem(m, limits) for m in codec.STATE_GROUP.messages(chunk, False, False)]
        assert codec.state_values_problem(v, limits) == next((p for p in per_message if p), None) == reason


@pytest.mark.parametrize("key", [None, KEY])
def test_the_group_packer_writes_the_frames_the_message_packers_write(key):
    """FrameGroup.pack: the same bytes as MessageWire.pack frame by frame, the sequence number
    and the signing timestamp advanced the same; it declines (None, nothing advanced) where a
    payload ends in a zero byte, which MAVLink 2 cuts."""
    a, b = _sender(key), _sender(key)
    b.mav.signing.timestamp = a.mav.signing.timestamp
    rng = random.Random(11)
    limits = codec.SetpointLimits()
    for i in range(300):
        out = {k: rng.uniform(-50.0, 50.0) for k in OUTPUTS} | {"visible": 1.0}
        cmd = Command(rng.uniform(0, 90), np.array([rng.uniform(-5, 5) for _ in range(3)]), np.zeros(3))
        for group, parts in ((codec.STATE_GROUP, codec.state_fields(out, 0.002 * i)),
                             (codec.REPLY_GROUPS["torque"], (
                                 codec.setpoint_fields(cmd, 2000 * i, "torque", limits, VEHICLE),
                                 codec.diagnostics_fields((rng.random(), rng.random(), 1.0, 2.0), 2000 * i))),
                             (codec.REPLY_GROUPS["rate"], (
                                 codec.setpoint_fields(cmd, 2000 * i, "rate", limits, VEHICLE),
                                 codec.diagnostics_fields((rng.random(), rng.random(), 1.0, 2.0), 2000 * i)))):
            assert group.pack(a.mav, parts) == b"".join(w.pack(b.mav, v) for w, v in parts)
            assert ((a.mav.seq, a.mav.signing.timestamp, a.mav.total_packets_sent, a.mav.total_bytes_sent)
                    == (b.mav.seq, b.mav.signing.timestamp, b.mav.total_packets_sent, b.mav.total_bytes_sent))
    before = a.mav.seq, a.mav.signing.timestamp, a.mav.total_bytes_sent
    assert codec.STATE_GROUP.pack(a.mav, codec.state_fields({**OUTPUTS, "r": 0.0}, 1.0)) is None
    assert (a.mav.seq, a.mav.signing.timestamp, a.mav.total_bytes_sent) == before
    fast, _ = _receivers(key)
    a.send_group(codec.STATE_GROUP, codec.state_fields({**OUTPUTS, "r": 0.0}, 1.0))   # frame by frame
    a.send_group(codec.STATE_GROUP, codec.state_fields(OUTPUTS, 1.002))                # one call
    got = [fast._ingest(a.transport._tx.get_nowait()) for _ in range(2)]
    assert [len(g) for g in got] == [3, 1] and fast.rejected == 0


@pytest.mark.parametrize("block_s", [0.25, 0.0])
def test_the_tlog_of_whole_datagrams_holds_the_frames_the_generic_path_logs_in_time_order(tmp_path, block_s):
    """Whole datagrams are recorded late (at the next record or flush) but with their time of
    receipt: the tlog holds the same frames in the same order as the generic path's, its
    stamps never go back, and closing writes what was still waiting."""
    tx = _sender()
    logs = []
    for whole in (True, False):
        a, _ = MemoryTransport.pair()
        path = tmp_path / f"{whole}.tlog"
        link = Link(a, LinkConfig(*CONTROLLER, tlog=path, tlog_block_s=block_s))
        link.expect_peer(VEHICLE)
        if whole:
            link.expect_group(codec.STATE_GROUP, VEHICLE)
        logs.append((link, path))
    for i in range(50):
        chunk = _chunk(tx, codec.state_fields(OUTPUTS, 0.002 * (i + 1)))
        for link, _ in logs:
            link._ingest(chunk)
            link.send(codec.heartbeat("controller"))
    records = []
    for link, path in logs:
        link.close()
        data, out, i = path.read_bytes(), [], 0
        while i < len(data):
            stamp = int.from_bytes(data[i:i + 8], "big")
            n = 12 + data[i + 9] if data[i + 8] == 0xFD else 8 + data[i + 9]
            out.append((stamp, data[i + 8:i + 8 + n]))
            i += 8 + n
        assert [s for s, _ in out] == sorted(s for s, _ in out)
        records.append([f[:4] + f[5:] for _, f in out])    # frames, sequence byte aside
    assert len(records[0]) == 50 * 4 and records[0] == records[1]
