"""controller.paper_points: the paper's adaptive law on n points with one shared camera matrix
(variants "paper-points", "paper-points-noadapt"; issue 18)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller import camera_model as cm
from controller import make_controller
from controller.backstepping import NO_REF, chain, euler_to_R, torque_law
from controller.scenario_camera import initial_theta, initial_theta_points
from controller.types import MEASUREMENT_LAYOUT
from run_core.scenario import camera_from_params, load_scenario

CAM = camera_from_params()
N = CAM.N()
# four coplanar ground points (NED, m): the 4 m square of scenarios/paper-points.toml
POINTS = CAM.feature + np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 4.0, 0.0], [0.0, 4.0, 0.0]])
START = np.array([13.0, -55.0, -55.0])


def pixels(R, xi, points=POINTS):
    return np.array([cm.project(N, x, R, xi)[0] for x in points])


def _cfg(variant, points_d, theta0, base="paper"):
    cfg = load_scenario(base).controller_cfg
    return dataclasses.replace(cfg, variant=variant, theta0=theta0,
                               targets=dataclasses.replace(cfg.targets, points_d=points_d))


def _fly(ctrls, seconds, points=None):
    """Fly the FMU from the paper's start with the first controller's commands, stepping every
    controller on the same measurements (the points rendered by the FMU); returns the command
    histories (steps, 7) per controller and the last measurement."""
    from fmu_plant import Plant, ensure_fmu

    params = {"x0": START[0], "y0": START[1], "z0": START[2]}
    if points is not None:
        params["n_features"] = len(points)
        for k, p in enumerate(points[1:], start=2):
            params.update({f"feat_{k}_x": p[0], f"feat_{k}_y": p[1], f"feat_{k}_z": p[2]})
    h, z = 0.002, np.empty(len(MEASUREMENT_LAYOUT))
    hist = [[] for _ in ctrls]
    with Plant(ensure_fmu(), params) as p:
        idx = np.array([p.output_vector_names.index(n) for n in MEASUREMENT_LAYOUT])
        for k in range(int(round(seconds / h))):
            p.output_vector().take(idx, out=z)
            px, _, vis = p.features()
            cmds = []
            for c in ctrls:
                cmd = (c.step_points(k * h, z.copy(), px, None, vis) if hasattr(c, "step_points")
                       else c.step_packed(k * h, z.copy()))
                cmds.append(cmd)
            for hi, cmd in zip(hist, cmds):
                hi.append([cmd.u, *cmd.tau, *cmd.rates_sp])
            p.set_inputs(cmds[0].u, *cmds[0].tau)
            p.do_step(h)
    return [np.array(hi) for hi in hist], z, px


def test_one_point_is_the_paper():
    """n = 1: Theta is theta39 itself and the means are the single terms, so over an 8 s closed
    loop (adaptation on, 16 stored images) the commands and theta-hat equal the variant "paper"'s."""
    paper = make_controller(load_scenario("paper").controller_cfg)
    cfg = load_scenario("paper").controller_cfg
    pp = make_controller(_cfg("paper-points", cfg.targets.y_d[None], cfg.theta0))
    (a, b), _, _ = _fly([paper, pp], 8.0)
    assert len(pp.inner.store.Ws) == len(paper.store.Ws) == 16
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pp.theta, paper.theta, rtol=1e-12)
    assert not np.array_equal(paper.theta, cm.to39(cfg.theta0))          # it did adapt


def test_the_stacked_initial_estimate_extends_the_single_point_one():
    """Point 1's theta (its products and N-hat) is drawn as initial_theta draws it, seed for seed."""
    for kind in ("random", "random_uniform", "uniform_high"):
        one = initial_theta(CAM, kind, 0.3, seed=7)
        four = initial_theta_points(CAM, POINTS, kind, 0.3, seed=7)
        assert four.size == 27 * 4 + 11
        th = cm.points_full(four, 4)
        np.testing.assert_array_equal(th[cm.points_selection(4)[0]], cm.to39(one))
        assert th[cm.points_n33(4)] == 1.0


def test_true_theta_zeroes_every_projection_error():
    """Theta of the true N and points: e_j,i = W_j,i S_i Theta = 0 for every point of an image."""
    th = cm.theta_points_from_N(N, POINTS)
    sel = cm.points_selection(4)
    for eul, dx in [((0.0, 0.0, 0.0), (0, 0, 0)), ((0.05, -0.04, 0.3), (2.0, -1.0, 4.0))]:
        R, xi = euler_to_R(*eul), START + np.array(dx)
        y = pixels(R, xi)
        for i in range(4):
            np.testing.assert_array_equal(th[sel[i]], cm.theta_from_N(N, POINTS[i]))
        W = cm.W_points(R, xi, y, sel)
        scale = np.abs(W) @ np.abs(th)
        assert np.all(np.abs(W @ th) <= 1e-12 * scale)


def _first_step(variant, theta0, z):
    ctrl = make_controller(_cfg(variant, pixels(euler_to_R(0.0, 0.0, 0.1), START + [3, 3, 5]), theta0))
    R = euler_to_R(*z[6:9])
    px = pixels(R, z[0:3])
    cmd = ctrl.step_points(0.0, z, px, None, np.ones(4, bool))
    return ctrl, cmd, px, R


def test_the_summed_image_terms_are_the_mean_of_the_single_point_regressor_forms():
    """For a random Theta (40 % off, random signs), the first command equals the torque law fed
    img3 = R (1/n) sum_i Y1_i theta_i and img_yaw = cos(phi) sec(theta) (1/n) sum_i Y2_i theta_i
    (eq. 33, the exact regressors of camera_model), and eq. 37's explicit part equals
    (1/n) sum_i S_i^T (Y1_i^T R^T delta4 + cos sec Y2_i^T eps4), to 1e-9 relative."""
    rng = np.random.default_rng(4)
    full = cm.theta_points_from_N(N, POINTS) * (1.0 + 0.4 * rng.choice([-1.0, 1.0], 27 * 4 + 12))
    full[cm.points_n33(4)] = 1.0
    theta0 = np.delete(full, cm.points_n33(4))
    z = np.zeros(15)
    z[0:3], z[3:6], z[6:9], z[9:12] = START + [0.5, -0.3, 1.0], [0.4, -0.2, 0.1], [0.04, -0.03, 0.05], [0.02, -0.01, 0.03]
    ctrl, cmd, px, R = _first_step("paper-points", theta0, z.copy())
    cfg, sel = ctrl.cfg, cm.points_selection(4)
    K1, K2, veh = cfg.gains.K1, cfg.gains.K2, cfg.vehicle
    y1 = np.zeros(3)
    y2 = 0.0
    for i in range(4):
        dy = px[i] - ctrl.points_d[i]
        y1 += cm.Y1_matrix(R, z[0:3], px[i], K1 @ dy) @ full[sel[i]] / 4
        y2 += cm.Y2_row(R, z[0:3], px[i], K2 @ dy) @ full[sel[i]] / 4
    sec = math.cos(z[6]) / math.cos(z[7])
    ch = chain(z[0:3], z[3:6], R, z[9:12], z[6:9], veh.m * veh.g, 0.0, veh.m, veh.g,
               cfg.targets.z_bar, cfg.targets.psi_bar, NO_REF)
    ddu, _, tau = torque_law(ch, tuple(R @ y1), sec * y2, 0.0, veh.I, np.linalg.inv(veh.P), veh.c1, veh.c2)
    np.testing.assert_allclose(cmd.tau, tau, rtol=1e-9)
    assert ctrl.inner.ddu == pytest.approx(ddu, rel=1e-9)
    rhs = np.zeros_like(full)
    for i in range(4):
        dy = px[i] - ctrl.points_d[i]
        Y1 = cm.Y1_matrix(R, z[0:3], px[i], K1 @ dy)
        Y2 = cm.Y2_row(R, z[0:3], px[i], K2 @ dy)
        rhs[sel[i]] += (Y1.T @ (R.T @ np.array(ch.d4)) + sec * Y2 * ch.e4) / 4
    np.testing.assert_allclose(ctrl.inner._rhs, rhs, rtol=1e-9, atol=1e-9 * np.abs(rhs).max())


def test_the_frozen_variant_keeps_theta_and_the_adapted_one_moves_it():
    cfg = load_scenario("paper-points").controller_cfg
    frozen = make_controller(dataclasses.replace(cfg, variant="paper-points-noadapt"))
    adapted = make_controller(cfg)
    theta0 = cm.points_full(cfg.theta0, 4)
    _fly([adapted, frozen], 2.0, points=POINTS)
    np.testing.assert_array_equal(frozen.theta, theta0)
    assert not frozen.inner.store.Ws and len(adapted.inner.store.Ws) == 4
    assert np.max(np.abs(adapted.theta - theta0) / (np.abs(theta0) + 1e-9)) > 1e-6
    assert adapted.theta[cm.points_n33(4)] == 1.0


def test_wrong_sizes_and_the_learning_estimator_are_refused():
    cfg = load_scenario("paper-points").controller_cfg
    with pytest.raises(ValueError, match="need 119"):
        make_controller(dataclasses.replace(cfg, theta0=cfg.theta0[:38]))
    with pytest.raises(ValueError, match="no learning estimator"):
        make_controller(dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator,
                                                                              learning="structured")))
    with pytest.raises(ValueError, match="at least 1 points"):
        make_controller(dataclasses.replace(cfg, targets=dataclasses.replace(cfg.targets, points_d=None)))
