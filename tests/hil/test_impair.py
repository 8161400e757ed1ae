"""The link impairment layer, the link budget and the hil command line, without real time:
a fake clock drives hil.impair.ImpairedTransport, so every number here is exact and
reproducible (no timing on a shared machine involved)."""
from __future__ import annotations

import collections

import numpy as np
import pytest

from controller.types import Command
from hil import budget
from mavlink_bridge import codec
from helivs import cli
from hil import config, rehearsal
from hil.impair import (
    ImpairedTransport,
    ImpairSpec,
    SpecError,
    count_frames,
    split_frames,
)
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)

mav = codec.mav


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeInner:
    """A transport on the fake clock: records what is sent, delivers scripted arrivals."""

    def __init__(self, clock: Clock, datagram: bool = True):
        self.clock, self.datagram = clock, datagram
        self.sent: list[tuple[float, bytes]] = []
        self.incoming: collections.deque = collections.deque()       # (arrival, bytes)
        self.send_errors = 0

    def send(self, data: bytes) -> None:
        self.sent.append((self.clock.t, bytes(data)))

    def recv(self, timeout: float):
        if self.incoming and self.incoming[0][0] <= self.clock.t + timeout:
            at, data = self.incoming.popleft()
            self.clock.t = max(self.clock.t, at)
            return data
        self.clock.t += timeout
        return None

    def close(self) -> None:
        pass


def frames(n: int, sysid: int = 1) -> list[bytes]:
    """n distinct valid MAVLink 2 frames (THRUST_TORQUE_SETPOINT, 38 bytes each)."""
    m = mav.MAVLink(None, sysid, 191)
    out = []
    for k in range(n):
        cmd = Command(44.0 + 1e-3 * k, np.array([0.1, 0.2, 0.3]), np.zeros(3))
        out.append(codec.setpoint_message(cmd, 2000 * k, "torque", codec.SetpointLimits(), (1, 1)).pack(m))
    return out


def run_down(spec: str, n: int = 2000, gap: float = 0.002, speed: float = 1.0, datagram=True, sim=None):
    """Send n packets from the plant, one every ``gap`` s of wall clock; return (transport, arrivals)."""
    clock = Clock()
    inner = FakeInner(clock, datagram)
    imp = ImpairedTransport(inner, ImpairSpec.parse(spec), speed=speed, wall=clock)
    if sim is not None:
        imp.sim_clock = lambda: clock.t * speed
    pk = frames(n)
    for k, p in enumerate(pk):
        imp.send(p)
        serve_until(imp, clock, (k + 1) * gap)
    imp.drain(10.0)
    return imp, inner.sent, pk


def serve_until(imp, clock: Clock, t_end: float) -> None:
    """What the plant node does between steps: poll the link until wall time t_end."""
    while clock.t < t_end - 1e-12:
        imp.recv(t_end - clock.t)
    clock.t = t_end


# --- the spec ------------------------------------------------------------------------------

def test_spec_grammar():
    s = ImpairSpec.parse("delay=10ms, jitter=2ms,loss=5%,up.dup=1%,down.reorder=0.02,corrupt=1%,"
                         "rate=57600bps,queue=4096,outage@10:0.5,down.outage@12:250ms,occlude@3:1,seed=7")
    assert s.down.delay_s == s.up.delay_s == pytest.approx(0.010)
    assert s.down.jitter_s == pytest.approx(0.002) and s.up.loss == pytest.approx(0.05)
    assert s.up.dup == pytest.approx(0.01) and s.down.dup == 0.0
    assert s.down.reorder == pytest.approx(0.02) and s.up.reorder == 0.0
    assert s.down.rate_bytes_s == pytest.approx(5760.0) and s.up.queue_bytes == 4096
    assert s.seed == 7
    assert [(w.kind, w.start_s, w.duration_s, w.direction) for w in s.windows] == [
        ("occlude", 3.0, 1.0, "both"), ("outage", 10.0, 0.5, "both"), ("outage", 12.0, 0.25, "down")]
    assert s.occluded(3.5) and not s.occluded(4.0)
    assert ImpairSpec.parse("") == ImpairSpec() and not ImpairSpec.parse(None).down.active
    assert ImpairSpec.parse("rate=20000").up.rate_bytes_s == 20000.0


@pytest.mark.parametrize("bad, says", [("delay=10parsecs", "not a time"), ("loss=150%", "between 0 and 1"),
                                       ("latency=10ms", "unknown key"), ("outage@10", "KIND@START:DURATION"),
                                       ("up.occlude@1:1", "no direction"), ("sideways.loss=1%", "up. or down."),
                                       ("loss", "KEY=VALUE"), ("outage@1:0", "> 0"), ("queue=-3", "> 0")])
def test_spec_errors_say_what_is_wrong(bad, says):
    with pytest.raises(SpecError, match=says):
        ImpairSpec.parse(bad)


def test_faults_parse():
    assert config.Fault.parse("kill@5") == config.Fault("kill", 5.0, None)
    assert config.Fault.parse("restart@2.5:500ms") == config.Fault("restart", 2.5, 0.5)
    for bad in ("restart@2", "kill@2:1", "explode@1"):
        with pytest.raises(config.HilError):
            config.Fault.parse(bad)


# --- framing ---------------------------------------------------------------------------------

def test_split_frames_keeps_every_byte_and_waits_for_partial_frames():
    pk = frames(3)
    stream = b"\x01\x02junk" + pk[0] + pk[1] + pk[2][:7]
    out, rest = split_frames(stream)
    assert out == [b"\x01\x02junk", pk[0], pk[1]] and rest == pk[2][:7]
    out2, rest2 = split_frames(rest + pk[2][7:])
    assert out2 == [pk[2]] and rest2 == b""
    assert count_frames(b"".join(pk)) == 3


# --- the impairments ---------------------------------------------------------------------------

def test_no_spec_is_a_passthrough():
    imp, sent, pk = run_down("", n=50)
    assert [d for _, d in sent] == pk and [t for t, _ in sent] == [k * 0.002 for k in range(50)]


def test_delay_is_simulation_time_divided_by_the_speed():
    for speed in (1.0, 4.0):
        _, sent, pk = run_down("delay=10ms", n=100, speed=speed)
        lat = [t - k * 0.002 for k, (t, _) in enumerate(sent)]
        assert [d for _, d in sent] == pk
        assert min(lat) >= 0.010 / speed - 1e-12 and max(lat) < 0.010 / speed + 1e-9


def test_loss_is_seeded_and_reproducible():
    a, sa, pk = run_down("loss=5%,seed=3", n=4000)
    b, sb, _ = run_down("loss=5%,seed=3", n=4000)
    c, sc, _ = run_down("loss=5%,seed=4", n=4000)
    assert sa == sb and sa != sc
    lost = a.stats["down"].dropped["loss"]
    assert 0.04 * 4000 < lost < 0.06 * 4000 and len(sa) == 4000 - lost
    assert a.report()["down"]["lost_frames"] == lost


def test_jitter_bounds_and_order():
    _, sent, pk = run_down("delay=10ms,jitter=2ms", n=2000, datagram=True)
    order = [pk.index(d) for _, d in sent]
    lat = [t - order[i] * 0.002 for i, (t, _) in enumerate(sent)]
    assert 0.008 - 1e-9 <= min(lat) and max(lat) <= 0.012 + 1e-9
    assert order != sorted(order)                    # UDP: a jittered datagram may overtake
    _, sent, pk = run_down("delay=10ms,jitter=2ms", n=2000, datagram=False)
    assert [d for _, d in sent] == pk                # a byte stream keeps its order


def test_serial_line_rate_serialises_frames():
    # 38-byte frames every 0.2 ms (190 kB/s offered) on a 921600 baud line (92 160 bytes/s)
    spec = ImpairSpec.parse("").with_line_rate(92160.0)
    clock = Clock()
    inner = FakeInner(clock, datagram=False)
    imp = ImpairedTransport(inner, spec, wall=clock)
    pk = frames(200)
    for k, p in enumerate(pk):
        imp.send(p)
        serve_until(imp, clock, (k + 1) * 0.0002)
    imp.drain(10.0)
    t = np.array([t for t, _ in inner.sent])
    assert [d for _, d in inner.sent] == pk
    assert np.diff(t) == pytest.approx(np.full(199, 38 / 92160.0), abs=2e-9)   # back to back at the line rate
    assert t[-1] == pytest.approx(200 * 38 / 92160.0, abs=1e-9)


def test_queue_overflow_drops():
    spec = ImpairSpec.parse("rate=10000,queue=400")
    clock = Clock()
    inner = FakeInner(clock)
    imp = ImpairedTransport(inner, spec, wall=clock)
    for p in frames(50):                              # 50 x 38 bytes at once into a 400-byte buffer
        imp.send(p)
    imp.drain(10.0)
    assert len(inner.sent) == 10 and imp.stats["down"].dropped["overflow"] == 40


def test_outage_window_on_the_simulation_clock_and_one_direction():
    imp, sent, pk = run_down("outage@1:0.5", n=1000, gap=0.002, sim=True)
    got = {pk.index(d) for _, d in sent}
    assert got == set(range(1000)) - set(range(500, 750))
    assert imp.stats["down"].dropped == {"outage": 250}
    imp, sent, _ = run_down("up.outage@1:0.5", n=1000, sim=True)
    assert len(sent) == 1000                                    # only the up direction is out
    imp, sent, _ = run_down("outage@1:0.5", n=1000, sim=None)   # no clock yet: windows inactive
    assert len(sent) == 1000


def test_duplication_and_reordering():
    imp, sent, pk = run_down("dup=10%,seed=1", n=2000)
    d = imp.stats["down"].duplicated
    assert 150 < d < 250 and len(sent) == 2000 + d
    imp, sent, pk = run_down("reorder=10%,reorder_gap=5ms,seed=1", n=2000, datagram=False)
    order = [pk.index(x) for _, x in sent]
    r = imp.stats["down"].reordered
    assert 150 < r < 250 and sorted(order) == list(range(2000)) and order != list(range(2000))


def test_corruption_flips_single_bits_and_is_counted():
    imp, sent, pk = run_down("corrupt=10%,seed=2", n=2000)
    diff = [bin(int.from_bytes(a, "big") ^ int.from_bytes(b, "big")).count("1") for (_, a), b in zip(sent, pk)]
    assert set(diff) == {0, 1}
    assert sum(diff) == imp.stats["down"].corrupted_packets == imp.stats["down"].corrupted_frames
    assert 150 < sum(diff) < 250
    imp, sent, pk = run_down("ber=1e-3,seed=2", n=2000)      # 38 * 8 bits: ~26 % of the frames hit
    bits = sum(bin(int.from_bytes(a, "big") ^ int.from_bytes(b, "big")).count("1") for (_, a), b in zip(sent, pk))
    assert bits == imp.stats["down"].corrupted_bits and 0.7 * 608 < bits < 1.3 * 608


def test_uplink_stream_is_reassembled_into_frames_before_impairment():
    clock = Clock()
    inner = FakeInner(clock, datagram=False)
    imp = ImpairedTransport(inner, ImpairSpec.parse("up.delay=5ms"), wall=clock)
    pk = frames(4)
    blob = b"".join(pk)
    inner.incoming.extend([(0.0, blob[:10]), (0.0, blob[10:90]), (0.0, blob[90:])])  # cut anywhere
    got = []
    while len(got) < 4 and clock.t < 1.0:
        d = imp.recv(0.01)
        if d:
            got.append((clock.t, d))
    assert [d for _, d in got] == pk and all(t >= 0.005 for t, _ in got)


# --- CRC: corrupted frames are rejected and counted, never accepted -------------------------

def test_every_single_bit_error_of_a_setpoint_is_rejected_and_counted():
    good = frames(1)[0]
    accepted = rejected = 0
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        ours, theirs = MemoryTransport.pair()
        with Link(ours, LinkConfig(1, 1)) as link:
            theirs.send(bytes(bad))
            accepted += len(link.poll(0.1))
            rejected += link.rejected > 0
    assert accepted == 0 and rejected == len(good) * 8


# --- the link budget ---------------------------------------------------------------------------

def test_link_budget_of_the_paper_rate():
    rows = budget.link_budget(0.002)
    size = {r.message: r.frame_bytes for r in rows}
    assert size == {"vehicle HEARTBEAT": 21, "ATTITUDE": 40, "LOCAL_POSITION_NED": 40, "IMAGE_FEATURES": 87,
                    "controller HEARTBEAT": 21, "THRUST_TORQUE_SETPOINT": 38, "IBVS_DIAGNOSTICS": 36}
    tot = budget.totals(rows)
    assert tot == {"down": 21 + 500 * 167, "up": 21 + 500 * 74}
    fast, slow = budget.check(rows, 92160), budget.check(rows, 5760)
    assert fast["fits"] and fast["warn"] and fast["utilisation"]["down"] == pytest.approx(0.906, abs=1e-3)
    assert not slow["fits"] and slow["utilisation"]["down"] > 14
    assert "do not fit" in budget.verdict_text(slow, 57600) and "91 % loaded" in budget.verdict_text(fast, 921600)
    signed = budget.check(budget.link_budget(0.002, signed=True), 92160)
    assert not signed["fits"]                        # 13 signature bytes a frame: 112 % of 921600 baud
    assert budget.check(budget.link_budget(0.01), 5760)["fits"] is False
    assert budget.check(budget.link_budget(0.04), 5760)["fits"] is True


def test_hil_refuses_a_link_that_cannot_carry_the_rates(tmp_path):
    from run_core.scenario import load_scenario
    sc = load_scenario("hil")
    with pytest.raises(config.HilError, match=r"refusing to start.*do not fit.*57600 baud"):
        rehearsal.run_hil(sc, tmp_path, config.HilConfig(link="serial", baud=57600))
    assert not list(tmp_path.glob("trajectory.*"))


def test_cli_help_budget_and_errors(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["hil", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("--link", "--baud", "--impair", "--speed", "--fault", "outage@10:0.5", "jitter", "restart@T:D",
                 "hil_report.json", "exit status"):
        assert word in text
    assert cli.main(["hil", "hil", "--link", "serial", "--baud", "57600", "--budget-only"]) == 2
    out = capsys.readouterr().out
    assert "REFUSED" in out and "IMAGE_FEATURES" in out and "1450 %" in out
    assert cli.main(["hil", "hil", "--link", "serial", "--baud", "921600", "--budget-only"]) == 0
    assert "WARNING" in capsys.readouterr().out
    assert cli.main(["hil", "hil", "--impair", "loss=200%", "--budget-only"]) == 2
    assert "--impair" in capsys.readouterr().err
    assert cli.main(["hil", "hil", "--link", "udp", "--baud", "57600"]) == 2
