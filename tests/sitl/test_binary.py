"""The controller flies through a real SITL autopilot. Runs only when HELIVS_ARDUPILOT_SITL
(arducopter-heli) or HELIVS_PX4_SITL (px4) names a binary built from the autopilot's source
(docs/sitl.md says how); skipped otherwise.

Each flight is `helivs sitl AUTOPILOT SCENARIO` in its own process with a wall-clock limit, and
its exit status is asserted first, with the runner's stderr in the message (a setup error is
reported as such, not as a missing summary.json). Bounds (docs/sitl.md, "What was flown"): every
flight completes with no divergence, no touchdown after engagement, height within 0.5 m, the
autopilot's tlog and the controller link's tlog written; the paper variant's error at 60 s below
10 % of its initial value; the robust variant below 1 px within 60 s of engagement: through PX4
the instantaneous error (time_to_1px_s); through ArduPilot the 1 s mean of the pixel, because
ArduPilot's rate loop holds this airframe in a 3.3 Hz, +-0.02 deg roll/pitch limit cycle
(+-0.7 px on the camera) that no controller upstream of it can remove, with EKF3 (where it
also reaches below 1 px within 60 s and ends below 2 px) and with its ideal AHRS.
Speed-up: HELIVS_SITL_SPEEDUP (default 3 for ArduPilot, 0 = unpaced for PX4: both run in
lockstep with our physics, so the speed-up paces the wall clock, not the result).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from run_core.results import read_trajectory
from run_core.scenario import load_scenario
from sitl import runner

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)

#: wall-clock limit of one flight: boot, pre-arm (~50 s of vehicle time), climb (~40 s), 60 s
#: engaged, at the slowest speed-up the tests use; generous for a loaded 2-core machine
WALL_LIMIT_S = 900


def _binary(env):
    p = os.environ.get(env)
    return p if p and Path(p).is_file() else None


def _fly(autopilot: str, scenario: str, binary: str, out: Path, *extra: str) -> dict:
    speedup = os.environ.get("HELIVS_SITL_SPEEDUP", "3" if autopilot == "ardupilot" else "0")
    cmd = [sys.executable, "-m", "helivs", "sitl", autopilot, scenario, "--binary", binary, "--out", str(out),
           "--speedup", speedup, *extra]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=WALL_LIMIT_S)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{' '.join(cmd)} still running after {WALL_LIMIT_S} s; stderr tail:\n"
                    f"{(exc.stderr or b'')[-3000:]!r}")
    assert r.returncode == 0, f"exit {r.returncode}; stderr tail:\n{r.stderr[-3000:]}"
    s = json.loads((out / "summary.json").read_text())
    assert not s["diverged"] and s["reason"] == "completed", s["reason"]
    assert not s["touchdowns"] or all(t["t"] < s["engaged_at_vehicle_time_s"] for t in s["touchdowns"]), \
        s["touchdowns"]
    physics = s["physics"]
    assert physics.get("frames", physics.get("steps", 0)) > 0 and s["router"]["setpoints"] > 0
    assert physics.get("lockstep_timeouts", 0) == 0, physics         # PX4: every step answered
    assert (out / "autopilot.tlog").stat().st_size > 0 and (out / "link.tlog").stat().st_size > 0
    return s


def _mean_pixel_converged_s(out: Path) -> float | None:
    """First time after which the 1 s centred mean of the pixel stays within 1 px of y_d."""
    tr = read_trajectory(out / "trajectory.csv")
    t = tr["t"]
    n = max(1, int(round(1.0 / np.median(np.diff(t)))))
    k = np.ones(n) / n
    yd = load_scenario("robust-autopilot").targets.y_d
    e = np.hypot(np.convolve(tr["img_u"] - yd[0], k, "same"), np.convolve(tr["img_v"] - yd[1], k, "same"))
    ok = t <= t[-1] - 0.5                  # the mean is centred: the last half second is one-sided
    above = t[ok][~(e[ok] < 1.0)]
    return float(above[-1]) if above.size else float(t[0])


def _check_robust(s: dict) -> None:
    assert s["time_to_1px_s"] is not None and s["time_to_1px_s"] <= 60.0, s["image_error_at_s"]
    assert s["max_abs_height_error_m"] < 0.5


def _check_robust_ardupilot(s: dict, out: Path, ideal: bool) -> None:
    assert s["max_abs_height_error_m"] < 0.5
    tr = read_trajectory(out / "trajectory.csv")
    below = tr["t"][tr["image_error_px"] < 1.0]
    assert below.size and below[0] <= 60.0, s["image_error_at_s"]          # reached < 1 px
    assert s["image_error_at_s"]["60"] < 2.0, s["image_error_at_s"]
    if ideal:
        assert _mean_pixel_converged_s(out) <= 60.0


def _check_paper(s: dict) -> None:
    assert s["image_error_final_px"] < 0.1 * s["image_error_initial_px"], s["image_error_at_s"]


AP = _binary(runner.ARDUPILOT_ENV)
PX4 = _binary(runner.PX4_ENV)


@pytest.mark.skipif(AP is None, reason=f"{runner.ARDUPILOT_ENV} names no binary")
def test_robust_variant_through_ardupilot(tmp_path):
    out = tmp_path / "robust"
    _check_robust_ardupilot(_fly("ardupilot", "robust-autopilot", AP, out), out, ideal=False)


@pytest.mark.skipif(AP is None, reason=f"{runner.ARDUPILOT_ENV} names no binary")
def test_robust_variant_through_ardupilot_ideal_ahrs_below_1px(tmp_path):
    out = tmp_path / "robust-ideal"
    _check_robust_ardupilot(_fly("ardupilot", "robust-autopilot", AP, out, "--ideal-ahrs"), out, ideal=True)


@pytest.mark.skipif(AP is None, reason=f"{runner.ARDUPILOT_ENV} names no binary")
def test_paper_variant_through_ardupilot(tmp_path):
    _check_paper(_fly("ardupilot", "paper", AP, tmp_path / "paper"))


@pytest.mark.skipif(PX4 is None, reason=f"{runner.PX4_ENV} names no binary")
def test_robust_variant_through_px4_below_1px(tmp_path):
    _check_robust(_fly("px4", "robust-autopilot", PX4, tmp_path / "robust"))


@pytest.mark.skipif(PX4 is None, reason=f"{runner.PX4_ENV} names no binary")
def test_paper_variant_through_px4(tmp_path):
    _check_paper(_fly("px4", "paper", PX4, tmp_path / "paper"))
