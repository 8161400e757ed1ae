"""controller.jit: the compiled controller and the same functions interpreted
(NUMBA_DISABLE_JIT=1, numba's own switch) fly the same closed loop to rounding, every variant."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

#: A 1 s closed loop with the FMU (500 steps), printing every command as JSON.
_LOOP = """
import json, sys
import numpy as np
from controller import make_controller
from controller.types import pack_measurement
from fmu_plant import Plant, ensure_fmu
from run_core.direct import measurement_from_outputs
from run_core.scenario import load_scenario
sc = load_scenario(sys.argv[1])
cfg = sc.controller_cfg
if sys.argv[2] != "-":
    cfg.variant = sys.argv[2]
    if cfg.variant == "ibvs-calibrated":
        from run_core.scenario import camera_from_params
        cfg.true_camera = camera_from_params()
ctrl = make_controller(cfg)
out = []
with Plant(ensure_fmu(), sc.plant_params) as p:
    for k in range(500):
        m = measurement_from_outputs(p.outputs(), k * 0.002)
        if hasattr(ctrl, "step_points"):
            px, _, vis = p.features()
            c = ctrl.step_points(k * 0.002, pack_measurement(m, np.empty(15)), px, None, vis)
        else:
            c = ctrl.step(k * 0.002, m)
        out.append([c.u, *c.tau.tolist(), *c.rates_sp.tolist(), *ctrl.trace()])
        p.set_inputs(c.u, *c.tau)
        p.do_step(0.002)
print(json.dumps(out))
"""


def _fly(scenario: str, variant: str, jit: bool) -> np.ndarray:
    env = {**os.environ, "PYTHONPATH": str(REPO), "NUMBA_DISABLE_JIT": "0" if jit else "1"}
    p = subprocess.run([sys.executable, "-c", _LOOP, scenario, variant], capture_output=True,
                       text=True, env=env, cwd=REPO, timeout=600)
    assert p.returncode == 0, p.stderr
    return np.array(json.loads(p.stdout), dtype=float)


@pytest.mark.parametrize("scenario, variant", [("paper", "-"), ("robust", "-"),
                                               ("paper", "ibvs-calibrated"), ("paper", "paper-noadapt"),
                                               ("robust-learning", "-"), ("paper-points", "-")])
def test_compiled_and_interpreted_controllers_agree(scenario, variant):
    a, b = _fly(scenario, variant, True), _fly(scenario, variant, False)
    assert a.shape == b.shape == (500, 11)
    assert np.isfinite(a[:, :7]).all()
    # the same operations in the same order; only BLAS/LAPACK calls (39x39 inverse, dot products)
    # round differently between numba's and NumPy's libraries: measured 1e-13 relative on the
    # commands; e_norm = sqrt(theta^T G theta) cancels (|theta| ~ 1e5, e ~ 1e3): 4e-9
    assert np.array_equal(np.isnan(a), np.isnan(b))
    a, b = np.nan_to_num(a), np.nan_to_num(b)          # columns that are NaN (no stored image yet)
    rel = np.abs(a - b).max(axis=0) / (np.abs(a).max(axis=0) + 1e-300)
    assert rel[:7].max() < 1e-11 and rel[[7, 9, 10]].max() < 1e-11, rel
    assert rel[8] < 1e-7, rel


def test_the_machine_code_is_cached_per_digest_of_the_sources(tmp_path):
    """HELIVS_CACHE_DIR/numba/<digest of controller/*.py> receives the compiled kernels."""
    from controller.jit import sources_digest
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(REPO), HELIVS_CACHE_DIR=str(tmp_path))
    code = ("from controller.jit import cache_dir; from controller.backstepping import euler_to_R; "
            "euler_to_R(0.1, 0.2, 0.3); print(cache_dir())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    where = tmp_path / "numba" / sources_digest()
    assert p.stdout.strip() == str(where)
    assert list(where.rglob("*euler_to_R*.nbi")) and list(where.rglob("*euler_to_R*.nbc"))
