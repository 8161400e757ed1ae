"""run_core.results and run_core.scenario: scoring rules and scenario validation."""
import csv
import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.types import Command
from run_core.results import BLOCK_ROWS, COLUMNS, RunRecorder, Targets, read_trajectory
from run_core.scenario import ScenarioError, build_scenario, load_scenario

REPO = Path(__file__).resolve().parents[2]
TARGETS = Targets(z_bar=-55.0, psi_bar=0.0, y_d=(382.0, 280.0))


def outputs(err_px, z=-55.0, visible=1.0):
    o = {c: 0.0 for c in ("x", "y", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "depth")}
    o.update(z=z, img_u=382.0 + err_px, img_v=280.0, visible=visible)
    return o


CMD = Command(u=44.0, tau=np.zeros(3), rates_sp=np.zeros(3))


def test_time_to_1px_is_first_time_after_which_error_stays_below(tmp_path):
    rec = RunRecorder(tmp_path, TARGETS)
    for t, e in [(0.0, 5.0), (1.0, 0.5), (2.0, 1.5), (3.0, 0.9), (4.0, 0.2)]:
        rec.record(t, outputs(e), CMD, None)
    s = rec.finish(False, "completed", plots=False)
    assert s["time_to_1px_s"] == 3.0
    assert s["final_image_error_px"] == pytest.approx(0.2)
    assert s["steps"] == 4


def test_never_below_1px_gives_null_and_height_error_is_max(tmp_path):
    rec = RunRecorder(tmp_path, TARGETS)
    for t, (e, z) in enumerate([(3.0, -55.0), (0.5, -54.2), (2.0, -55.3)]):
        rec.record(float(t), outputs(e, z), CMD, None)
    s = rec.finish(False, "completed", plots=False)
    assert s["time_to_1px_s"] is None
    assert s["max_abs_height_error_m"] == pytest.approx(0.8)
    assert json.loads((tmp_path / "summary.json").read_text())["time_to_1px_s"] is None


def test_invisible_feature_counts_as_not_converged(tmp_path):
    rec = RunRecorder(tmp_path, TARGETS)
    rec.record(0.0, outputs(0.1), CMD, None)
    rec.record(1.0, outputs(0.1, visible=0.0), None, None)
    s = rec.finish(True, "feature lost from view", plots=False)
    assert s["final_image_error_px"] is None and s["time_to_1px_s"] is None and s["diverged"]


def test_csv_round_trips_exactly_and_equals_the_binary_trajectory(tmp_path):
    rec = RunRecorder(tmp_path, TARGETS)
    vals = [0.1 + 1e-17 * k for k in range(3)]
    for t, e in enumerate(vals):
        rec.record(t * 0.002, outputs(e), CMD, {"theta_hat_norm": 1.0 / 3.0, "e_norm": 0.0, "e1": (1.0, 2.0)})
    rec.finish(False, "completed", plots=False)
    rows = list(csv.DictReader(open(tmp_path / "trajectory.csv")))
    assert len(rows) == 3 and tuple(rows[0]) == COLUMNS
    assert float(rows[2]["img_u"]) == 382.0 + vals[2]
    assert float(rows[0]["theta_hat_norm"]) == 1.0 / 3.0
    a, b = read_trajectory(tmp_path / "trajectory.npy"), read_trajectory(tmp_path / "trajectory.csv")
    assert all(np.array_equal(a[c], b[c], equal_nan=True) for c in COLUMNS)
    assert not (tmp_path / "trajectory.csv.part").exists()


def test_a_killed_process_loses_at_most_the_block_being_filled(tmp_path):
    """SIGKILL after 600 rows: trajectory.npy is a valid .npy of the 2 complete blocks, exact."""
    code = f"""
import os, signal
import numpy as np
from controller.types import Command
from run_core.results import RunRecorder, Targets
rec = RunRecorder({str(tmp_path)!r}, Targets())
o = {{c: 0.0 for c in ("x", "y", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "depth",
                      "img_u", "img_v")}}
for k in range(600):
    rec.record(k * 0.002, {{**o, "z": -55.0 + k / 3.0, "visible": 1.0}},
               Command(u=44.0, tau=np.zeros(3), rates_sp=np.zeros(3)), None)
os.kill(os.getpid(), signal.SIGKILL)
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO)
    assert p.returncode == -signal.SIGKILL
    a = np.load(tmp_path / "trajectory.npy")
    assert a.shape == (600 // BLOCK_ROWS * BLOCK_ROWS, len(COLUMNS)) and 600 - len(a) < BLOCK_ROWS
    assert np.array_equal(a[:, COLUMNS.index("z")], -55.0 + np.arange(len(a)) / 3.0)


def test_paper_scenario_loads_with_the_paper_values():
    s = load_scenario("paper")
    assert s.period_s == 0.002 and s.duration_s == 60.0
    assert s.controller_cfg.variant == "paper"
    assert s.controller_cfg.true_camera is None          # uncalibrated: no truth for the controller
    assert s.plant_params["x0"] == 13.0 and s.plant_params["m"] == 4.5
    assert np.allclose(np.diag(s.controller_cfg.gains.K1), 2e-6)


@pytest.mark.parametrize("doc, words", [
    ({"plant": {"mass": 1.0}}, "plant.mass: unknown key: not an FMU parameter"),
    ({"controller": {"K9": 1.0}}, "controller.K9: unknown key"),
    ({"run": {"period_s": 0.0}}, r"run.period_s: must be a finite number >= 1e-05"),
    ({"bogus": {}}, "bogus: unknown key"),
])
def test_bad_scenarios_are_named(doc, words):
    with pytest.raises(ScenarioError, match=words):
        build_scenario(doc)


def test_missing_scenario_file_is_named():
    with pytest.raises(ScenarioError, match="no scenario file"):
        load_scenario("does-not-exist")


def test_targets_are_taken_and_nan_targets_rejected():
    s = build_scenario({"targets": {"z_bar": -20.0}})
    assert math.isclose(s.targets.z_bar, -20.0)
    with pytest.raises(ScenarioError, match="targets"):
        build_scenario({"targets": {"y_d": [math.nan, 280.0]}})


@pytest.mark.parametrize("first, last, diverged, verdict", [
    (10.0, 4.9, False, "converges"), (10.0, 5.0, False, "inconclusive"),
    (10.0, 10.1, False, "diverges"), (10.0, 1.0, True, "diverges"),
])
def test_convergence_verdict(first, last, diverged, verdict):
    from run_core.results import convergence_verdict
    assert convergence_verdict(first, last, diverged) == verdict


@pytest.mark.parametrize("rows", [0, 1, 63, 64, 30001, 10**6, 10**12])
def test_the_npy_header_is_numpys_own(tmp_path, rows):
    """TrajectoryFile writes the header numpy writes (format 1.0, same padding), so the file
    numpy loads after every block is the one it would have written."""
    import io

    from run_core.results import COLUMNS, TrajectoryFile

    f = TrajectoryFile(tmp_path / "t.npy", len(COLUMNS))
    ref = io.BytesIO()
    np.lib.format.write_array_header_1_0(ref, {"descr": "<f8", "fortran_order": False, "shape": (rows, len(COLUMNS))})
    assert f.header(rows) == ref.getvalue()
    f.close()
