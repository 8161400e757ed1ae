"""The learning estimator (EstimatorOptions.learning, controller/estimator.py Learner): batch least
squares of the stacked projection errors e_j = W_j theta over 10 Hz regressor samples.

* defaults unchanged: the paper's and the robust scenario fly bit-identically to before the option
  existed (hashes of 10 s of commands and of theta-hat, recorded on main at 4e85f37);
* the structured parameterisation (theta = the products n_kj x_l of eq. 7) is exact and its
  Jacobian is right; from synthetic level flight the 38-entry linear problem is rank-deficient;
* in the loop the structured learner brings theta-hat's angle to theta_true from 16 deg to below
  1 deg in 15 s, and the paper's law with it converges from the +30 % case where eq. 37 diverges.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from controller import EstimatorOptions, make_controller
from controller import camera_model as cm
from controller import estimator as est
from controller.backstepping import euler_to_R
from fmu_plant import Plant, ensure_fmu
from run_core.direct import estimate_quality, measurement_from_outputs
from run_core.scenario import build_scenario, camera_from_params, load_scenario, read_document, resolve_path

CAM = camera_from_params()
THETA_TRUE = cm.theta_from_N(CAM.N(True), CAM.feature)


def fly(sc, seconds, every=None):
    """Fly sc for ``seconds``; returns (ctrl, commands (n, 4), samples [(t, px, angle deg)])."""
    ctrl = make_controller(sc.controller_cfg)
    h = sc.period_s
    out, log = [], []
    with Plant(ensure_fmu(), sc.plant_params) as p:
        for k in range(int(round(seconds / h))):
            m = measurement_from_outputs(p.outputs(), k * h)
            assert m.pixel is not None, f"feature lost at {k * h:.2f} s"
            c = ctrl.step(k * h, m)
            out.append([c.u, *c.tau.tolist()])
            if every is not None and k % int(round(every / h)) == 0:
                log.append((k * h, float(np.linalg.norm(m.pixel - sc.targets.y_d)),
                            estimate_quality(ctrl.theta, CAM)["angle_deg"]))
            p.set_inputs(c.u, *c.tau)
            p.do_step(h)
        final_px = float(np.linalg.norm(measurement_from_outputs(p.outputs(), 0.0).pixel - sc.targets.y_d))
    return ctrl, np.array(out), log, final_px


def scenario(name, **over):
    doc = read_document(resolve_path(name))
    for k, v in over.items():
        sec, key = k.split("__")
        doc.setdefault(sec, {})[key] = v
    return build_scenario(doc)


def _sha(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()[:16]


@pytest.mark.parametrize("name, commands, theta", [("paper", "f2112846371696d3", "d5ba2be5cdbb353a"),
                                                   ("robust", "ac3ed1840ffcbd49", "ac591a4ea6dcc03d")])
def test_the_defaults_fly_bit_identically_to_before_the_option(name, commands, theta):
    assert EstimatorOptions().learning == "none"
    ctrl, out, _, _ = fly(load_scenario(name), 10.0)
    assert ctrl._learner is None
    assert (_sha(out), _sha(ctrl.theta)) == (commands, theta)


def test_the_structured_parameterisation_is_exact_and_its_jacobian_right():
    phi = est.structured_from_theta(THETA_TRUE)
    assert np.allclose(phi[12:], CAM.feature, rtol=0, atol=1e-9)
    assert np.allclose(est.structured_theta(phi), THETA_TRUE, rtol=1e-14, atol=1e-9)
    rng = np.random.default_rng(1)
    phi = phi * (1 + 0.3 * rng.standard_normal(15))
    J = est.structured_jacobian(phi)
    h = 1e-6 * (np.abs(phi) + 1)
    for i in range(15):
        d = np.zeros(15)
        d[i] = h[i]
        fd = (est.structured_theta(phi + d) - est.structured_theta(phi - d)) / (2 * h[i])
        assert np.allclose(J[:, i], fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())


def _synthetic(n, tilt_deg, z=-55.0):
    """Regressor samples of a pinhole view of the true camera over n positions, random tilt."""
    rng = np.random.default_rng(3)
    for _ in range(n):
        phi_, th_ = np.radians(tilt_deg) * rng.uniform(-1, 1, 2)
        R = euler_to_R(phi_, th_, 0.0)
        xi = np.array([rng.uniform(13, 40), rng.uniform(-55, -40), z])
        y, _ = cm.project(CAM.N(True), CAM.feature, R, xi)
        yield R, xi, y


@pytest.mark.parametrize("learning, tilt_deg, bound", [("structured", 3.0, 0.05), ("ls", 3.0, None)])
def test_from_exact_samples_only_the_structured_problem_recovers_theta(learning, tilt_deg, bound):
    theta0 = cm.to39(THETA_TRUE[cm.FREE38] * (1 + 0.3 * np.random.default_rng(0).choice([-1, 1], 38)))
    lr = est.Learner(EstimatorOptions(learning=learning, learn_iters=3), theta0)
    a0 = estimate_quality(theta0, CAM)["angle_deg"]
    for i, (R, xi, y) in enumerate(_synthetic(100, tilt_deg)):
        lr.sample(0.1 * i, R, xi, y)
    a1 = estimate_quality(lr.target, CAM)["angle_deg"]
    assert a0 > 10.0
    if bound is not None:
        assert a1 < bound, (a0, a1)
    else:          # the 38-entry linear problem: nearly rank-deficient, stays far off
        assert a1 > 2.0, (a0, a1)
        H = sum(W.T @ W for W in (cm.W_matrix(R, xi, y) for R, xi, y in _synthetic(100, tilt_deg)))
        S = np.abs(THETA_TRUE[cm.FREE38]) + 1.0
        ev = np.linalg.eigvalsh(H[np.ix_(cm.FREE38, cm.FREE38)] * S[:, None] * S[None, :])
        assert (ev < 1e-10 * ev[-1]).sum() >= 10, ev


def test_robust_with_the_learner_drives_the_angle_below_1_deg_in_15_s():
    sc = scenario("robust-learning", estimate__error="random", estimate__seed=0)
    ctrl, _, log, _ = fly(sc, 15.0, every=5.0)
    assert estimate_quality(sc.controller_cfg.theta0, CAM)["angle_deg"] > 16.0    # 16.1 deg
    assert estimate_quality(ctrl.theta, CAM)["angle_deg"] < 1.0, log
    assert ctrl.diagnostics()["learn_samples"] >= 140


def test_the_paper_law_with_the_learner_converges_from_30_percent_high():
    """Eq. 37 diverges here (feature lost at 17.8 s); with the learner: < 1 px at 60 s."""
    sc = load_scenario("paper-learning")
    ctrl, _, log, final_px = fly(sc, 60.0, every=10.0)
    q = estimate_quality(ctrl.theta, CAM)
    assert q["rel_error"] < 0.01 and q["angle_deg"] < 0.5, (q, log)
    assert final_px < 1.0, log


def test_with_pixel_noise_the_averaged_regressor_keeps_learning():
    """0.5 px of pixel noise: learn_sigma = 40 px m (depth ~80 m times 0.5 px) and the regressor
    averaged over each 0.1 s window: the angle falls from 16.1 deg (measured 2.9 deg at 20 s; not
    the < 2 deg of the noise-free runs) and the image converges; the instantaneous regressor
    (learn_average = False) ends further off than it started (measured 29 deg)."""
    from run_core.direct import PixelNoise
    sc = scenario("robust-learning", estimate__error="random", estimate__seed=0,
                  run__pixel_noise_px=0.5, estimator__learn_sigma=40.0)
    ctrl = make_controller(sc.controller_cfg)
    noise = PixelNoise(0.5, 0)
    h = sc.period_s
    with Plant(ensure_fmu(), sc.plant_params) as p:
        for k in range(int(round(30.0 / h))):
            m = noise.apply(measurement_from_outputs(p.outputs(), k * h))
            c = ctrl.step(k * h, m)
            p.set_inputs(c.u, *c.tau)
            p.do_step(h)
        y = measurement_from_outputs(p.outputs(), 0.0).pixel
    assert estimate_quality(ctrl.theta, CAM)["angle_deg"] < 5.0
    assert np.linalg.norm(y - sc.targets.y_d) < 1.0


def test_the_window_regressor_is_the_camera_models():
    R, xi, y = euler_to_R(0.1, -0.2, 0.3), np.array([1.0, -2.0, -55.0]), np.array([300.0, 250.0])
    W = np.zeros((2, 39))
    est.w_accumulate(W, R, xi, y)
    est.w_accumulate(W, R, xi, y)
    assert np.array_equal(W, 2 * cm.W_matrix(R, xi, y))


def test_learning_and_the_robust_adapt_option_are_refused_together():
    sc = scenario("robust-learning", robust__adapt=True)
    with pytest.raises(ValueError, match="choose one"):
        make_controller(sc.controller_cfg)
