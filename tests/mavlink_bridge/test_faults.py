"""Faults: a killed controller, a killed plant, hostile traffic during a run, Ctrl-C."""
from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.types import Command
from mavlink_bridge import codec, dialect
from mavlink_bridge.cosim import run_cosim
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import MemoryTransport, UdpTransport
from run_core.results import COLUMNS
from run_core.scenario import load_scenario

mav = codec.mav
ROOT = Path(__file__).resolve().parents[2]
HOVER = "mavlink_bridge.onboard:hover_controller"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def controller_process(url: str, scenario, *extra: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "helivs", "controller", "--connect", url,
                          "--config-stdin", "--factory", HOVER, *extra], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=False, env=ENV,
                         start_new_session=True)
    p.stdin.write(pickle.dumps((scenario.controller_cfg, scenario.period_s)))
    p.stdin.close()
    p.stdin = None
    return p


def csv_rows(path: Path) -> np.ndarray:
    """Every complete row (a crash may cut the last line)."""
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == list(COLUMNS)
    rows = [ln.split(",") for ln in lines[1:]]
    rows = [r for r in rows if len(r) == len(COLUMNS)]
    return np.array(rows, dtype=float)


def test_controller_killed_mid_run_fires_the_failsafe(tmp_path):
    scenario = load_scenario("paper", duration_s=30.0)
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    proc = controller_process("udpout:127.0.0.1:%d" % ours.address[1], scenario)

    def kill_at_one_second(t, _err):
        if t >= 1.0 and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    try:
        with Link(ours, LinkConfig(1, 1, tlog=tmp_path / "link.tlog")) as link:
            s = PlantNode(link, PlantNodeConfig(setpoint_timeout_s=0.5)).run(scenario, tmp_path, kill_at_one_second)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    fs = s["failsafe"]
    assert s["diverged"] and "controller link lost" in s["reason"] and "failsafe" in s["reason"]
    assert 1.0 <= fs["t_fire_s"] <= 1.02 and "0.5" in fs["cause"]
    rows = csv_rows(tmp_path / "trajectory.csv")
    t = rows[:, 0]
    assert t[-1] == pytest.approx(fs["t_fire_s"] + 5.0, abs=0.003)    # 5 s of failsafe flight
    assert np.isfinite(rows[:-1, COLUMNS.index("u")]).all()
    after = rows[t > fs["t_fire_s"] + 1.0]
    assert np.abs(after[:, COLUMNS.index("phi")]).max() < 0.05        # levelled
    assert after[-1, COLUMNS.index("vz")] == pytest.approx(1.0, abs=0.3)  # descending
    msgs = dialect.read_tlog(tmp_path / "link.tlog")
    types = {m.get_type() for m in msgs}
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "IMAGE_FEATURES", "THRUST_TORQUE_SETPOINT"} <= types
    assert "BAD_DATA" not in types


def test_plant_killed_makes_the_controller_exit_nonzero(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    plant = subprocess.Popen([sys.executable, "-m", "helivs", "bridge", "--connect",
                              f"udpin:127.0.0.1:{port}", "--duration", "60", "--out", str(tmp_path)],
                             env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    ctrl = subprocess.Popen([sys.executable, "-m", "helivs", "controller", "paper", "--connect",
                             f"udpout:127.0.0.1:{port}", "--factory", HOVER, "--silence-timeout", "1.0"],
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        npy = tmp_path / "trajectory.npy"                # ~500 rows (whole blocks) written
        while time.monotonic() < deadline and (not npy.exists() or npy.stat().st_size < 100_000):
            time.sleep(0.1)
        os.killpg(plant.pid, signal.SIGKILL)
        plant.wait()
        _, err = ctrl.communicate(timeout=30)
    finally:
        for p in (plant, ctrl):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    assert ctrl.returncode == 3
    assert b"plant went silent" in err and b"vehicle 1/1" in err
    rows = np.load(npy)                                   # SIGKILL: the complete blocks, exact
    assert len(rows) >= 256 and rows.shape[1] == len(COLUMNS) and np.isfinite(rows[:, 0]).all()
    msgs = dialect.read_tlog(tmp_path / "link.tlog")
    assert len(msgs) > 300 and "BAD_DATA" not in {m.get_type() for m in msgs}


class _Hostile:
    """Frames an attacker or a broken peer puts on the plant's link at t = 1 s."""

    def __init__(self, rx_queue, key: bytes | None):
        self.tx = MemoryTransport(None, rx_queue)
        self.foreign = Link(self.tx, LinkConfig(7, 191))              # wrong system id
        self.spoof = Link(self.tx, LinkConfig(1, 191))                # right ids, no / wrong key
        self.wrong_key = Link(self.tx, LinkConfig(1, 191, bytes(32)))
        self.key = key
        self.sent = False

    def __call__(self, t, _err):
        if t < 1.0 or self.sent:
            return
        self.sent = True
        stamp, us = codec.stamp_usec(t + 0.002), (1, 1)              # the state about to be published
        crazy = Command(99.0, np.array([19.0, -19.0, 19.0]), np.zeros(3))
        bad = [Command(np.nan, np.zeros(3), np.zeros(3)), Command(44.0, np.array([0, np.inf, 0]), np.zeros(3)),
               Command(-1.0, np.zeros(3), np.zeros(3)), Command(500.0, np.zeros(3), np.zeros(3)),
               Command(44.0, np.array([0, 0, 50.0]), np.zeros(3))]
        self.foreign.send(codec.setpoint_message(crazy, stamp, "torque", codec.SetpointLimits(), us))
        sender = self.spoof if self.key is None else self.wrong_key
        for cmd in bad:
            sender.send(codec.setpoint_message(cmd, stamp, "torque", codec.SetpointLimits(), us))
        sender.send(codec.setpoint_message(crazy, stamp + 10_000_000, "torque", codec.SetpointLimits(), us))
        sender.send(codec.setpoint_message(crazy, stamp, "rate", codec.SetpointLimits(), us))
        self.tx.send(bytes(range(200)))                               # no frame marker in it
        self.tx.send(b"\xfd\x09\x00\x00\x00\x01\xbf\x00\x00\x00" + bytes(11))     # bad CRC


def _run(tmp_path, name, key=None, attack=False):
    scenario = load_scenario("paper", duration_s=1.5)
    ours, theirs = MemoryTransport.pair()
    hostile = _Hostile(ours._rx, key) if attack else None
    from mavlink_bridge.cosim import ControllerThread
    peer = ControllerThread(theirs, scenario, "torque", key, "controller:make_controller")
    with Link(ours, LinkConfig(1, 1, key)) as link:
        s = PlantNode(link, PlantNodeConfig()).run(scenario, tmp_path / name, hostile)
    peer.stop(5.0)
    return s, (tmp_path / name / "trajectory.csv").read_bytes()


@pytest.mark.parametrize("key", [None, bytes(range(32))], ids=["unsigned", "signed"])
def test_hostile_traffic_is_counted_and_never_reaches_the_fmu(tmp_path, key):
    clean, clean_csv = _run(tmp_path, "clean", key)
    hit, hit_csv = _run(tmp_path, "hit", key, attack=True)
    assert clean["rejected_messages"] == 0
    assert hit_csv == clean_csv                      # not one applied input changed
    r = dict(hit["rejections"])
    assert r.pop("garbage") == 1 and r.pop("bad_crc") == 1
    if key is None:
        assert r == {"wrong_source": 1, "non_finite": 2, "thrust_out_of_range": 2, "tau_out_of_range": 1,
                     "future_stamp": 1, "wrong_setpoint_type": 1}
    else:                                            # the foreign frame is unsigned: dropped first
        assert r == {"unsigned": 1, "bad_signature": 7}
    assert hit["rejected_messages"] == sum(hit["rejections"].values())


def _children() -> set[int]:
    """pids of this process's children (zombies included: they still have a /proc entry)."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(stat[1]) == os.getpid():
                out.add(int(d.name))
    return out


def test_ctrl_c_stops_every_process_and_keeps_the_results(tmp_path):
    scenario = load_scenario("paper", duration_s=30.0)
    before = _children()               # left by earlier tests of the session: not this run's
    children: set[int] = set()

    def interrupt(t, _err):
        children.update(_children() - before)
        if t >= 0.5:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run_cosim(scenario, tmp_path, transport="udp", progress=interrupt,
                  controller_factory=HOVER, grace_s=0.5)
    assert children                    # the controller process was seen
    for pid in children:
        assert not Path(f"/proc/{pid}").exists()
    s = (tmp_path / "summary.json").read_text()
    assert '"reason": "interrupted"' in s and len(csv_rows(tmp_path / "trajectory.csv")) > 200


def test_signed_udp_run_passes_the_key_through_the_environment(tmp_path):
    key = bytes(range(100, 132))
    s = run_cosim(load_scenario("paper", duration_s=0.3), tmp_path, transport="udp", signing_key=key,
                  controller_factory=HOVER)
    assert s["reason"] == "completed" and s["rejected_messages"] == 0 and s["controller_exit_code"] == 0
    msgs = dialect.read_tlog(tmp_path / "link.tlog")
    assert msgs and all(m.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED for m in msgs)
    assert key.hex() not in (tmp_path / "controller.log").read_text()
