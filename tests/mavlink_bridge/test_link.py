"""Link layer: bad input of every kind is dropped and counted, never raised; signing; streams."""
from __future__ import annotations

import os
import random
import time
import tty

import pytest

from mavlink_bridge import codec, transport
from mavlink_bridge.link import Link, LinkConfig, load_key
from mavlink_bridge.transport import FdTransport, MemoryTransport, SerialTransport, UdpTransport

mav = codec.mav
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
OUTPUTS = dict(x=13.0, y=-55.0, z=-55.0, vx=0.0, vy=0.0, vz=0.0, phi=0.0, theta=0.0, psi=0.0,
               p=0.0, q=0.0, r=0.0, img_u=300.0, img_v=200.0, visible=1.0)


def frames(link, *msgs) -> list[bytes]:
    """The frames ``link`` would send for ``msgs`` (encoded by pymavlink, not sent)."""
    for m in msgs:
        link.mav.send(m)
    out, link._out.frames = link._out.frames, []
    return out


def endpoints(key_rx=None, key_tx=None, tlog=None):
    a, b = MemoryTransport.pair()
    return Link(a, LinkConfig(1, 1, key_rx, tlog=tlog)), Link(b, LinkConfig(1, 191, key_tx)), b


def test_random_and_truncated_bytes_are_counted_and_the_next_frame_still_parses():
    rx, tx, raw = endpoints()
    rng = random.Random(1)
    hb = frames(tx, codec.heartbeat("controller"))[0]
    for _ in range(300):
        raw.send(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
        assert all(m.get_type() != "BAD_DATA" for m in rx.poll(0.0))
    raw.send(hb[:-5])                                  # a frame cut short
    assert rx.poll(0.0) == []
    raw.send(hb)
    assert [m.get_type() for m in rx.poll(0.0)] == ["HEARTBEAT"]
    assert rx.rejections["truncated"] >= 1
    assert rx.rejected >= 300 and set(rx.rejections) <= {"garbage", "truncated", "bad_crc", "malformed",
                                                          "unknown_id"}


def test_bad_crc_and_unknown_ids_are_rejected():
    rx, tx, raw = endpoints()
    hb = bytearray(frames(tx, codec.heartbeat("controller"))[0])
    hb[-1] ^= 0xFF
    raw.send(bytes(hb))
    from pymavlink.dialects.v20 import ardupilotmega as apm
    other = apm.MAVLink(None, 1, 191)
    raw.send(apm.MAVLink_ahrs_message(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7).pack(other))   # id 163
    assert rx.poll(0.0) == [] and rx.poll(0.0) == []
    assert rx.rejections == {"bad_crc": 1, "unknown_id": 1}


def test_signing_accepts_signed_and_rejects_unsigned_wrong_key_and_replays():
    rx, tx, raw = endpoints(KEY, KEY)
    good = frames(tx, codec.heartbeat("controller"))[0]
    raw.send(good)
    assert len(rx.poll(0.0)) == 1
    raw.send(good)                                     # replay: same timestamp
    assert rx.poll(0.0) == []
    _, plain, _ = endpoints()
    raw.send(frames(plain, codec.heartbeat("controller"))[0])
    _, wrong, _ = endpoints(None, OTHER_KEY)
    raw.send(frames(wrong, codec.heartbeat("controller"))[0])
    assert rx.poll(0.0) == [] and rx.poll(0.0) == []
    assert rx.rejections == {"replay": 1, "bad_signature": 1, "unsigned": 1}


def test_forged_future_timestamp_does_not_lock_out_the_real_peer():
    rx, tx, raw = endpoints(KEY, KEY)
    _, forger, _ = endpoints(None, OTHER_KEY)
    forger.mav.signing.timestamp = tx.mav.signing.timestamp + 10 ** 9
    raw.send(frames(forger, codec.heartbeat("controller"))[0])   # same ids and link id, wrong key
    raw.send(frames(tx, codec.heartbeat("controller"))[0])
    assert rx.poll(0.0) == []
    assert [m.get_type() for m in rx.poll(0.0)] == ["HEARTBEAT"]
    assert rx.rejections == {"bad_signature": 1}


def test_flood_of_1e5_frames_is_counted_without_hanging(tmp_path):
    rx, tx, raw = endpoints(KEY, None, tlog=tmp_path / "flood.tlog")
    frame = frames(tx, codec.heartbeat("controller"))[0]        # unsigned while signing is on
    chunk = frame * 100
    t0 = time.perf_counter()
    for _ in range(1000):
        raw.send(chunk)
    accepted = 0
    while (got := rx.poll(0.0)) or not raw._tx.empty():
        accepted += len(got)
    elapsed = time.perf_counter() - t0
    assert accepted == 0 and rx.rejections == {"unsigned": 100_000}
    assert rx.frames_received == 100_000
    assert elapsed < 60.0
    rx.close()
    assert (tmp_path / "flood.tlog").stat().st_size == 100_000 * (8 + len(frame))


def test_stream_transport_reassembles_frames_split_anywhere():
    master, slave = os.openpty()
    tty.setraw(slave)
    sender = SerialTransport(os.ttyname(slave), 921600)
    os.close(slave)
    rx = Link(FdTransport(master), LinkConfig(1, 1))
    tx = Link(MemoryTransport.pair()[0], LinkConfig(1, 191))
    data = b"".join(b"".join(frames(tx, *codec.state_messages(OUTPUTS, 0.5 * i))) for i in range(50))
    rng = random.Random(2)
    i = 0
    with sender, rx:
        while i < len(data):
            n = rng.randrange(1, 40)
            sender.send(data[i:i + n])
            i += n
        got, deadline = [], time.monotonic() + 10
        while len(got) < 150 and time.monotonic() < deadline:
            got += rx.poll(0.2)
    assert len(got) == 150 and rx.rejected == 0
    assert [m.time_usec for m in got[2::3]] == [500_000 * i for i in range(50)]


def test_signing_key_from_file_and_env(tmp_path, monkeypatch):
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    monkeypatch.setenv("MY_KEY", KEY.hex())
    assert load_key(tmp_path / "raw") == load_key(tmp_path / "hex") == load_key(env="MY_KEY") == KEY
    assert load_key() is None
    (tmp_path / "short").write_bytes(b"x" * 31)
    with pytest.raises(ValueError):
        load_key(tmp_path / "short")


@pytest.mark.parametrize("backoff", [0, transport.SPIN_BACKOFF])
def test_udp_spin_reads_what_comes_during_and_after_it_and_keeps_the_timeout(monkeypatch, backoff):
    """UdpTransport.spin_s: a datagram waiting or arriving within the spin is read; one arriving
    after it by the blocking poll; with nothing sent, recv still returns None after ``timeout``
    (spinning on every wait, and with the back-off after an empty spin)."""
    import threading

    monkeypatch.setattr(transport, "SPIN_BACKOFF", backoff)
    rx = UdpTransport("127.0.0.1", 0, listen=True)
    tx = UdpTransport("127.0.0.1", rx.address[1], listen=False)
    rx.spin_s = 0.002
    try:
        tx.send(b"waiting")
        assert rx.recv(1.0) == b"waiting"
        late = threading.Timer(0.05, tx.send, (b"late",))     # after the 2 ms spin: poll reads it
        late.start()
        assert rx.recv(2.0) == b"late"
        t0 = time.perf_counter()
        assert rx.recv(0.05) is None
        assert 0.045 <= time.perf_counter() - t0 < 1.0
        rx.spin_s = 0.2                                        # a spin longer than the timeout
        t0 = time.perf_counter()
        assert rx.recv(0.02) is None
        assert time.perf_counter() - t0 < 0.15
        assert rx.datagrams_received == 2
    finally:
        tx.close()
        rx.close()


def test_the_spin_backs_off_one_wait_after_one_empty_spin_and_up_to_spin_backoff_after_many():
    """An empty spin makes the next 1, 3, 7, ... (at most SPIN_BACKOFF) waits block at once; a
    spin that catches its datagram halves the count: an idle machine's odd slow step costs one
    blocked wait, a machine that stays busy soon spins once in ~100 waits."""
    rx = UdpTransport("127.0.0.1", 0, listen=True)
    tx = UdpTransport("127.0.0.1", rx.address[1], listen=False)
    rx.spin_s = 0.0002
    spun = []
    spin = rx._spin
    rx._spin = lambda d: spun.append(len(calls)) or spin(d)
    calls = []
    try:
        for _ in range(300):                     # nothing comes: each spin is empty
            calls.append(rx.recv(0.0005))
        assert set(calls) == {None}
        assert spun == [0, 2, 6, 14, 30, 62, 126, 227]
        for _ in range(260):                     # now a datagram waits at every wait
            tx.send(b"x")
            calls.append(rx.recv(1.0))
        assert calls[300:] == [b"x"] * 260
        assert spun[8:] == list(range(328, 560)) and rx._backoff == 0     # every wait spins again
        for _ in range(3):                       # one slow step: one blocked wait, then spinning
            calls.append(rx.recv(0.0005))
        assert spun[-2:] == [560, 562]
        # what the run's summary reports as busy_wait: 8 + 2 empty spins, the 232 spins of the
        # second part caught their datagram, the other 292 + 28 + 1 waits blocked at once
        assert rx.busy_wait() == {"spin_s": 0.0002, "caught": 232, "empty": 10, "blocked": 321}
        rx.spin_s = 0.0
        assert rx.busy_wait() is None
    finally:
        tx.close()
        rx.close()


def test_a_datagram_caught_by_the_spin_after_an_empty_look_ends_the_drain_and_a_backlog_does_not():
    """UdpTransport.idle_before: a state caught by the spin after it saw the socket empty is
    read alone (nothing can be waiting behind it); states already queued are all read in one
    drain, so a late controller still steps on the newest only."""
    import threading

    rx_t = UdpTransport("127.0.0.1", 0, listen=True)
    tx_t = UdpTransport("127.0.0.1", rx_t.address[1], listen=False)
    rx_t.spin_s = 0.5
    rx, tx = Link(rx_t, LinkConfig(1, 191)), Link(tx_t, LinkConfig(1, 1))
    try:
        for t in (0.002, 0.004, 0.006):                       # a backlog of three states
            tx.send_wire(*codec.state_fields(OUTPUTS, t))
        time.sleep(0.05)
        got = rx.drain(1.0, budget_s=1.0)
        assert len(got) == 9 and not rx_t.idle_before
        later = threading.Timer(0.02, tx.send_wire, codec.state_fields(OUTPUTS, 0.008))
        later.start()
        got = rx.drain(1.0, budget_s=1.0)
        later.join()
        assert len(got) == 3 and rx_t.idle_before
        assert got[2].time_usec == 8000
    finally:
        rx.close()
        tx.close()
