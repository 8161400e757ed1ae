"""Real-time mode keeps pace with the wall clock; its failsafe fires on stale setpoints;
`helivs run` drives it all from the command line."""
from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from helivs import cli
from mavlink_bridge.cosim import ControllerProcess, run_cosim
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import UdpTransport
from run_core.scenario import load_scenario

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)


def test_realtime_keeps_pace_and_follows_the_lockstep_run(tmp_path):
    scenario = load_scenario("paper", duration_s=2.0)
    rt = run_cosim(scenario, tmp_path / "rt", transport="udp", mode="realtime",
                   plant_cfg=PlantNodeConfig(setpoint_timeout_s=0.5))       # margin for a loaded machine
    ls = run_cosim(scenario, tmp_path / "ls", transport="udp")
    assert rt["reason"] == "completed" and rt["failsafe"] is None and rt["rejected_messages"] == 0
    rate, late = rt["realtime"]["achieved_rate_hz"], rt["realtime"]["lateness_us"]
    assert late["median"] < 2000
    # it keeps pace: a late step is caught up (no drift), so the run ends on schedule or as late as
    # its latest step started. On an idle machine (99 % of the steps less than a period late) that is
    # within 1 % of 500 Hz; on a loaded one, within the lateness the plant measured.
    if late["p99"] < 2000:
        assert abs(rate - 500.0) < 5.0
        assert 1.95 < rt["loop_wall_time_s"] < 2.2
    else:
        assert 1.95 < rt["loop_wall_time_s"] < 2.2 + late["max"] / 1e6, (rt["loop_wall_time_s"], late)
        assert 1000 / (rt["loop_wall_time_s"] + 0.002) < rate < 500.0 * 1.01, (rate, late)
    # one period of extra latency (the setpoint of step k is applied from step k + 1) barely matters
    assert abs(rt["final_image_error_px"] - ls["final_image_error_px"]) < 1.0
    a = np.genfromtxt(tmp_path / "rt" / "trajectory.csv", delimiter=",", names=True)
    assert np.isfinite(a["u"]).all()


def test_realtime_failsafe_fires_within_its_timeout(tmp_path):
    scenario = load_scenario("paper", duration_s=20.0)
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    peer = ControllerProcess("udpout:127.0.0.1:%d" % ours.address[1], scenario, "torque", None,
                              tmp_path / "controller.log", "mavlink_bridge.onboard:hover_controller")

    def kill(t, _err):
        if t >= 1.0 and peer.alive():
            os.killpg(peer.proc.pid, signal.SIGKILL)
    try:
        with Link(ours, LinkConfig(1, 1)) as link:
            cfg = PlantNodeConfig(mode="realtime")
            cfg.failsafe = type(cfg.failsafe)(duration_s=1.0)
            s = PlantNode(link, cfg).run(scenario, tmp_path, kill)
    finally:
        peer.stop(0.0)
    fs = s["failsafe"]
    held, timeout = fs["last_setpoint_t_s"], fs["timeout_s"]
    # the default timeout follows the measured schedule: 0.1 s on a quiet machine, at most 0.5 s
    assert 0.1 <= timeout <= 0.5 and s["setpoint_timeout"]["rule"] == "adaptive"
    assert 0.9 < held <= 1.002 and timeout < fs["t_fire_s"] - held <= timeout + 0.0021, fs   # first step past it
    assert f"older than {timeout:.3g} s" in fs["cause"] and s["diverged"]
    assert s["sim_time_s"] == round(fs["t_fire_s"] + 1.0, 3)


def test_helivs_run_from_the_command_line(tmp_path, capsys):
    assert cli.main(["run", "--duration", "0.4", "--out", str(tmp_path), "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["transport"] == "udp" and summary["mode"] == "lockstep" and summary["scenario"] == "paper"
    assert summary["rejected_messages"] == 0 and summary["controller_exit_code"] == 0
    for name in ("summary.json", "trajectory.csv", "link.tlog", "controller.log"):
        assert (tmp_path / name).stat().st_size > 0
    assert list(tmp_path.glob("*.png"))
