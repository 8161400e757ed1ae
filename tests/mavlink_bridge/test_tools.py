"""Tools written by others work on our link: pymavlink reads link.tlog (mavutil, mavlogdump.py);
MAVProxy between plant and controller routes a lockstep run unchanged."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge import dialect
from mavlink_bridge.cosim import ControllerProcess, run_cosim
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import UdpTransport
from run_core.scenario import load_scenario

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def signed_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tlog")
    summary = run_cosim(load_scenario("paper", duration_s=0.5), out, transport="memory",
                        signing_key=bytes(range(32)))
    return summary, out


def test_tlog_holds_every_frame_and_mavutil_reads_it(signed_run):
    from pymavlink import mavutil
    summary, out = signed_run
    saved, mavutil.mavlink = mavutil.mavlink, dialect.load()
    try:
        log = mavutil.mavlink_connection(str(out / "link.tlog"))
        msgs = []
        while (m := log.recv_match()) is not None:
            msgs.append(m)
    finally:
        mavutil.mavlink = saved
    assert len(msgs) == summary["frames_sent"] + summary["frames_received"]
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time()) < 600
    types = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "IMAGE_FEATURES", "THRUST_TORQUE_SETPOINT",
            "IBVS_DIAGNOSTICS", "COMMAND_LONG", "COMMAND_ACK"} <= types
    assert all(m.get_header().incompat_flags & dialect.load().MAVLINK_IFLAG_SIGNED for m in msgs)
    rows = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    pos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len({m.time_boot_ms for m in pos}) == len(rows)
    last = pos[-1]
    assert last.x == float(np.float32(rows["x"][-1])) and last.z == float(np.float32(rows["z"][-1]))


@pytest.mark.skipif(not (BIN / "mavlogdump.py").exists(), reason="mavlogdump.py not installed")
def test_mavlogdump_reads_the_tlog(signed_run):
    summary, out = signed_run
    r = subprocess.run([sys.executable, str(BIN / "mavlogdump.py"), str(out / "link.tlog")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert sum(" ATTITUDE {" in ln for ln in lines) >= summary["steps"] + 1    # + the start repeats
    assert sum("UNKNOWN_44001" in ln for ln in lines) >= summary["steps"] + 1   # our setpoints, undecoded
    assert not any("BAD_DATA" in ln for ln in lines)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(shutil.which("mavproxy.py", path=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}") is None,
                    reason="MAVProxy (PyPI mavproxy) not installed")
def test_mavproxy_as_router_keeps_the_lockstep_run_identical(tmp_path):
    scenario = load_scenario("paper", duration_s=1.0)
    reference = run_cosim(scenario, tmp_path / "udp", transport="udp")
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    ctrl_port = _free_port()
    mavproxy = shutil.which("mavproxy.py", path=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    out = tmp_path / "routed"
    out.mkdir()
    router = subprocess.Popen([sys.executable, mavproxy, "--master", f"udpout:127.0.0.1:{ours.address[1]}",
                               "--out", f"udpin:127.0.0.1:{ctrl_port}", "--daemon", "--non-interactive",
                               "--default-modules", "", "--nowait", "--state-basedir", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    peer = None
    try:
        time.sleep(3.0)                                  # MAVProxy binds its --out port
        assert router.poll() is None
        peer = ControllerProcess(f"udpout:127.0.0.1:{ctrl_port}", scenario, "torque", None,
                                  out / "controller.log", "controller:make_controller")
        with Link(ours, LinkConfig(1, 1, tlog=out / "link.tlog")) as link:
            node = PlantNode(link, PlantNodeConfig(setpoint_timeout_s=5.0))
            node.extra_at_end = lambda: peer.stop(5.0)
            routed = node.run(scenario, out)
    finally:
        if peer is not None:
            peer.stop(0.0)
        os.killpg(router.pid, signal.SIGTERM)
        router.wait(10)
    assert routed["reason"] == "completed" and routed["controller_exit_code"] == 0
    assert routed["foreign_heartbeats"] >= 1                       # MAVProxy's own HEARTBEATs
    assert (out / "trajectory.csv").read_bytes() == (tmp_path / "udp" / "trajectory.csv").read_bytes()
    assert reference["steps"] == routed["steps"]
