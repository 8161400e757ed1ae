"""The robust variant's learned image Jacobian (RobustOptions.learn_jacobian, controller/robust.py):
recursive least squares of B in y_v' = B v_yaw (+ C dtilt, the de-rotation's residual).

With the true camera the learned B stays at the true Jacobian (d pixel / d position of the pinhole
model, computed here independently by finite differences); from a +-50 % estimate it moves from
theta-hat's value towards the true one, and that is what makes the slow +-50 % cases converge."""
from __future__ import annotations

import numpy as np
import pytest

from controller import camera_model as cm
from controller import make_controller
from fmu_plant import Plant, ensure_fmu
from run_core.direct import measurement_from_outputs, run_direct
from run_core.scenario import build_scenario, camera_from_params, read_document, resolve_path


def scenario(seed=None, error="random", learn=True, **estimate):
    doc = read_document(resolve_path("robust"))
    doc["estimate"].update(error=error, magnitude=0.5, **({} if seed is None else {"seed": seed}), **estimate)
    doc["robust"]["learn_jacobian"] = learn
    return build_scenario(doc)


def true_jacobian(xy) -> np.ndarray:
    """d pixel / d (x, y) NED at level flight, yaw 0, height 55 m (px/m), central differences."""
    cam = camera_from_params()
    pix = lambda x, y: cm.project(cam.N(True), cam.feature, np.eye(3), np.array([x, y, -55.0]))[0]
    h = 1e-4
    return np.column_stack([(pix(xy[0] + h, xy[1]) - pix(xy[0] - h, xy[1])) / (2 * h),
                            (pix(xy[0], xy[1] + h) - pix(xy[0], xy[1] - h)) / (2 * h)])


def fly(sc, seconds):
    ctrl = make_controller(sc.controller_cfg)
    h = sc.period_s
    with Plant(ensure_fmu(), sc.plant_params) as p:
        for k in range(int(round(seconds / h))):
            c = ctrl.step(k * h, measurement_from_outputs(p.outputs(), k * h))
            p.set_inputs(c.u, *c.tau)
            p.do_step(h)
        return ctrl, p.outputs()


def test_with_the_true_camera_the_learned_jacobian_is_the_true_one():
    ctrl, o = fly(scenario(error="true"), 15.0)
    B = ctrl.learned_jacobian
    J = true_jacobian((o["x"], o["y"]))
    assert ctrl.jacobian_updates > 50
    assert np.abs(B - J).max() < 0.15 * np.abs(J).max(), (B, J)


@pytest.mark.parametrize("seed", [13, 19])
def test_from_a_50_percent_estimate_it_moves_towards_the_true_jacobian(seed):
    sc = scenario(seed)
    prior = make_controller(sc.controller_cfg)
    prior.step(0.0, measurement_from_outputs(_first_outputs(sc), 0.0))
    B0 = prior.learned_jacobian
    ctrl, o = fly(sc, 15.0)
    J = true_jacobian((o["x"], o["y"]))
    # measured: 0.42-0.75 of the prior's error after 15 s (seeds 5, 7, 13, 19): part of the way
    assert np.linalg.norm(ctrl.learned_jacobian - J) < 0.8 * np.linalg.norm(B0 - J)


def _first_outputs(sc):
    with Plant(ensure_fmu(), sc.plant_params) as p:
        return p.outputs()


@pytest.mark.parametrize("seed", [2, 3])             # without learning: 1.26 and 1.41 px at 60 s
def test_learning_is_what_makes_the_slow_50_percent_cases_converge(tmp_path, seed):
    on = run_direct(scenario(seed), tmp_path / "on", plots=False, trajectory=False)
    off = run_direct(scenario(seed, learn=False), tmp_path / "off", plots=False, trajectory=False)
    assert not on["diverged"] and on["final_image_error_px"] < 1.0 and on["max_abs_height_error_m"] < 0.5
    assert off["final_image_error_px"] > 1.0             # without: still > 1 px at 60 s


def test_a_10_deg_mount_error_with_50_percent_errors_converges(tmp_path):
    s = run_direct(scenario(5, mount_pitch_deg=-10.0), tmp_path, plots=False, trajectory=False)
    assert not s["diverged"] and s["final_image_error_px"] < 1.0
