"""Hardware-in-the-loop rehearsal in real time: the serial pty at 921600 baud with K = 1, a lossy
delayed UDP link, and a loop delay beyond the delay margin of `helivs stability`.

Scenario: scenarios/hil.toml (documented there and in docs/hil.md): the paper's vehicle, camera,
gains and 30 %-low estimates, 10 s from an 8.6 px offset near hover. "Converges" is the criterion
of stability.convergence: the largest image error over the last 3 s is below half the
largest over the first 3 s (measured ~0.38 without faults).

On a busy machine (other work on both cores) these tests judge what the machine achieved. The
report's ``timing.schedule_kept`` says whether it delivered real time (the plant's own pacing: no
slip and 99 % of its steps less than one wall-clock period late; the controller's 99 % of steps
waiting less than half a period for a CPU). Always checked: convergence,
the achieved pace, the controller's cost per step in its own CPU time (which other processes
cannot lengthen) under the period, every published state answered or superseded by a newer one,
a link that lost nothing, every failsafe recovered. Only when the schedule was kept: the
wall-clock figures (compute-time p99 under the period, >= 4500 answered states, at most one short
failsafe, the setpoint age of an idle machine). When it was not, the wall-clock figures are
bounded by what the plant measured (its lateness), not by an idle machine's.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from helivs import cli
from hil import config, rehearsal, report
from hil.impair import ImpairSpec
from mavlink_bridge import dialect
from run_core.scenario import load_scenario

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("hil")


@pytest.fixture(scope="module")
def delay_margin(scenario):
    """The delay margin from stability (the linear analysis of `helivs stability`)."""
    return report.auto_delay_margin(scenario)["delay_margin_s"]


def test_realtime_k1_over_the_serial_pty_at_921600_baud(scenario, tmp_path):
    cfg = config.HilConfig(link="serial", baud=921600, speed=1.0, delay_margin_s=None)
    r = rehearsal.run_hil(scenario, tmp_path, cfg)
    assert r["result"]["reason"].startswith("completed") and not r["result"]["diverged"]
    assert r["device"].startswith("/dev/pts/")            # the controller opened a real device path
    # converges: the image error over the last 3 s < 1/2 of that over the first 3 s
    c = r["convergence"]
    assert c["verdict"] == "converges" and c["ratio"] < 0.5, c
    assert c["final_px"] < 0.5 * c["initial_px"]
    # timing: the wall-clock rate, and the controller's p99 compute time under its 2 ms period
    tm = r["timing"]
    kept = tm["schedule_kept"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    ctl = r["controllers"][0]
    # (a plant step more than 20 ms late shifts the schedule: the run then takes longer than 10 s)
    assert tm["achieved_speed"] > 0.97 and tm["achieved_rate_hz"] == pytest.approx(500 * tm["achieved_speed"])
    assert tm["slipped_wall_s"] < 0.3
    comp, cpu = tm["controller_compute_us"], tm["controller_compute_cpu_us"]
    assert comp["n"] == cpu["n"] == ctl["steps"] and comp["p50"] <= comp["p99"] <= comp["max"]
    assert cpu["p99"] < 2000.0 and tm["compute_cpu_p99_under_period"], cpu        # its own cost, always
    off = tm["controller_off_cpu_us"]           # per step wall - CPU: never more than the wall figure
    assert off["n"] == comp["n"] and 0.0 <= off["p50"] <= comp["p50"] and off["p99"] <= comp["p99"], off
    # every state the plant published was answered, or superseded by a newer one before it could be
    assert ctl["steps"] + ctl["states_skipped"] >= summary["steps"], ctl
    assert tm["interval_jitter_us"]["p99_abs"] > 0 and tm["lateness_us"]["median"] < 2000
    age = r["delay"]["setpoint_age_ms"]["median"]
    if kept:                                     # an idle machine: the wall-clock figures as well
        assert comp["n"] >= 4500 and comp["p99"] < 2000.0 and tm["compute_p99_under_period"], comp
        assert 2.0 <= age <= 8.0 + 1e-9
    else:                                        # loaded: most states answered, the loop stayed closed
        assert comp["n"] >= 0.5 * summary["steps"], comp
        assert 2.0 <= age <= 8.0 + tm["lateness_us"]["p99"] / 1000.0, (age, tm["lateness_us"])
    # the line model: 90.6 % of 921600 baud down, warned about; ~2 periods of loop delay
    assert r["link_budget"]["fits"] and r["link_budget"]["utilisation"]["down"] == pytest.approx(0.906, abs=1e-3)
    assert any("91 % loaded" in w for w in r["warnings"])
    # a clean link: nothing lost, nothing rejected, every frame accounted for; under load a pty
    # the controller does not read in time overflows like a UART: then the bytes the plant could
    # not write are counted, and what the controller rejected is only what they broke
    m = r["messages"]
    assert m["plant"]["rejected"] == 0
    if m["plant"]["dropped_bytes"] == 0:
        assert m["controller"][0]["rejected"] == 0, m["controller"][0]
    else:
        assert not kept and set(m["controller"][0]["rejections"]) <= {"garbage", "bad_crc", "truncated"}
    assert m["lost_frames"] == {"down": 0, "up": 0}
    assert m["link"]["down"]["delivered_frames"] == m["link"]["down"]["frames"]
    assert r["controllers"][0]["exit_code"] == 0
    # no failsafe should fire; a CPU stall of the controller > 0.1 s on a loaded machine can fire
    # short ones, which must then have recovered (and are in the report)
    assert all(e["recovered_t_s"] for e in r["failsafe_episodes"])
    assert len(r["failsafe_episodes"]) <= (1 if kept else 10), r["failsafe_episodes"]
    # results as `helivs run` plus the report and the plot
    for name in ("summary.json", "trajectory.csv", "link.tlog", "controller.log", "controller.tlog",
                 "hil_report.json", "hil_image_error.png", "fig3a_image_error.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "hil_report.json").read_text())["timing"] == tm
    types = {x.get_type() for x in dialect.read_tlog(tmp_path / "controller.tlog")}
    assert {"ATTITUDE", "IMAGE_FEATURES", "THRUST_TORQUE_SETPOINT"} <= types and "BAD_DATA" not in types


def test_10ms_delay_2ms_jitter_5pct_loss_still_converges(scenario, delay_margin, tmp_path, capsys):
    # through the command line (what `helivs hil` runs), K = 2: the timing is not the point here
    status = cli.main(["hil", "hil", "--link", "udp", "--impair", "delay=10ms,jitter=2ms,loss=5%,seed=1",
                       "--speed", "2", "--delay-margin", repr(delay_margin), "--out", str(tmp_path), "-q"])
    r = json.loads((tmp_path / "hil_report.json").read_text())
    assert status == 0, r["result"]
    assert "converges" in capsys.readouterr().out
    assert r["convergence"]["verdict"] == "converges" and r["convergence"]["ratio"] < 0.5
    link = r["messages"]["link"]
    for d in ("down", "up"):
        lost = link[d]["dropped"].get("loss", 0) / link[d]["packets"]
        assert 0.03 < lost < 0.07, (d, lost)
    # loop delay: 2 x 10 ms +- jitter + up to a period of hold: ~22 ms, far inside the margin; on a
    # loaded machine (timing.schedule_kept false) plus what the plant measured its steps to be late
    # (wall ms x K = simulated ms)
    age = r["delay"]["setpoint_age_ms"]
    tm = r["timing"]
    slack = 0.0 if tm["schedule_kept"] else tm["lateness_us"]["p99"] / 1000.0 * tm["speed"]
    assert 18.0 <= age["median"] <= 30.0 + 1e-9 + slack, (age, tm["lateness_us"])
    assert r["delay"]["predicted"] == "converges" and r["delay"]["agrees"]
    assert r["delay"]["ratio_to_margin"] < 0.1
    assert all(e["recovered_t_s"] for e in r["failsafe_episodes"]) and r["impair"]["seed"] == 1


@pytest.mark.parametrize("factor, expect", [(0.8, "converges"), (1.5, "diverges")])
def test_loop_delay_beyond_the_delay_margin_does_not_converge(scenario, delay_margin, tmp_path, factor, expect):
    """Below the margin (0.8 x) the loop converges, beyond it (1.5 x) it does not; the report
    says which and whether it agrees with the prediction from stability."""
    # one-way delay = factor x margin / 2 each way; the setpoint timeout must exceed the loop
    # delay, or the failsafe would fire long before the instability (0.1 s default << margin)
    one_way = factor * delay_margin / 2
    cfg = config.HilConfig(link="udp", speed=2.0, impair=ImpairSpec.parse(f"delay={one_way:.4f}"),
                        setpoint_timeout_s=1.5, delay_margin_s=delay_margin)
    r = rehearsal.run_hil(scenario, tmp_path, cfg)
    d = r["delay"]
    assert d["loop_delay_s"] == pytest.approx(factor * delay_margin, abs=0.02)
    assert d["predicted"] == expect and r["convergence"]["verdict"] == expect
    assert d["agrees"] and d["delay_margin_s"] == pytest.approx(delay_margin)
    assert r["failsafe"] is None                     # not cut off by the failsafe
    e = np.genfromtxt(tmp_path / "trajectory.csv", delimiter=",", names=True)["image_error_px"]
    if expect == "diverges":                         # a growing oscillation (or the feature lost)
        assert np.nanmax(e) > 3 * e[0]
    else:
        assert r["result"]["reason"].startswith("completed")
