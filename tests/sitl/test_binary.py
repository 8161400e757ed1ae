"""The controller flies the paper scenario through a real SITL autopilot. Runs only when
HELIVS_ARDUPILOT_SITL (arducopter-heli) or HELIVS_PX4_SITL (px4) names a binary; skipped otherwise.

Bound (stated in docs/sitl.md): no divergence, and after the scenario's 60 s of vehicle time
from engagement the image error is below half its value at engagement. (ArduPilot's own rate
loop sits between the controller and the FMU, so the paper's convergence to < 1 px is not
expected; the bound checks that the image error decreases under the controller's command.)
Speed-up: HELIVS_SITL_SPEEDUP (default 1).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from helivs import cli
from sitl import runner


def _binary(env):
    p = os.environ.get(env)
    return p if p and Path(p).is_file() else None


def _fly(autopilot, binary, tmp_path):
    out = tmp_path / autopilot
    status = cli.main(["sitl", autopilot, "paper", "--binary", binary, "--out", str(out),
                          "--speedup", os.environ.get("HELIVS_SITL_SPEEDUP", "1")])
    summary = json.loads((out / "summary.json").read_text())
    return status, summary, out


@pytest.mark.skipif(_binary(runner.ARDUPILOT_ENV) is None, reason=f"{runner.ARDUPILOT_ENV} names no binary")
def test_paper_scenario_through_ardupilot(tmp_path):
    status, s, out = _fly("ardupilot", _binary(runner.ARDUPILOT_ENV), tmp_path)
    assert status == 0 and not s["diverged"], s["reason"]
    assert s["image_error_final_px"] < 0.5 * s["image_error_initial_px"]
    assert s["physics"]["frames"] > 0 and s["router"]["setpoints"] > 0
    assert (out / "autopilot.tlog").stat().st_size > 0 and (out / "link.tlog").stat().st_size > 0


@pytest.mark.skipif(_binary(runner.PX4_ENV) is None, reason=f"{runner.PX4_ENV} names no binary")
def test_paper_scenario_through_px4(tmp_path):
    status, s, out = _fly("px4", _binary(runner.PX4_ENV), tmp_path)
    assert status == 0 and not s["diverged"], s["reason"]
    assert s["image_error_final_px"] < 0.5 * s["image_error_initial_px"]
