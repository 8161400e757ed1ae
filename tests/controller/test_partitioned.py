"""controller.partitioned: ground coordinates and the similarity of point sets against closed forms."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller import camera_model as cm
from controller.backstepping import euler_to_R
from controller.partitioned import ground_coords, image_yaw_height_rates, level_pixels, similarity_fit
from run_core.scenario import camera_from_params

CAM = camera_from_params()
N = CAM.N()
N3 = N[:, :3]
# four coplanar ground points (NED, m): a 4 m square at the paper feature's height
POINTS = CAM.feature + np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 4.0, 0.0], [0.0, 4.0, 0.0]])
START = np.array([13.0, -55.0, -55.0])      # the paper's start: all four points in view


def pixels(R, xi):
    return np.array([cm.project(N, x, R, xi)[0] for x in POINTS])


def closed_form_g(R, xi, psi):
    """Eq. 1: Rz(psi)^T (X - X_c)[:2] / H, X_c = xi + R tc, H = height of the camera above the points."""
    xc = xi + R @ CAM.tc
    rz = euler_to_R(0.0, 0.0, psi)
    d = (POINTS - xc) @ rz                    # rows: Rz^T (X - X_c)
    return d[:, :2] / d[:, 2:3]


@pytest.mark.parametrize("euler", [(0.0, 0.0, 0.0), (0.0, 0.0, 0.4), (0.05, -0.08, -0.3), (-0.1, 0.12, 1.0)])
def test_ground_coords_of_level_pixels_are_the_closed_form(euler):
    xi = START + np.array([1.0, -2.0, 3.0])
    R = euler_to_R(*euler)
    r_tilt = euler_to_R(0.0, 0.0, euler[2]).T @ R
    y = pixels(R, xi)
    g = ground_coords(level_pixels(y, N3, r_tilt), N3)
    np.testing.assert_allclose(g, closed_form_g(R, xi, euler[2]), rtol=0, atol=1e-12)


def test_the_unknown_scale_of_n_cancels():
    R, xi = euler_to_R(0.03, -0.04, 0.2), START + np.array([-2.0, 1.0, -4.0])
    r_tilt = euler_to_R(0.0, 0.0, 0.2).T @ R
    y = pixels(R, xi)
    a = ground_coords(level_pixels(y, N3, r_tilt), N3)
    b = ground_coords(level_pixels(y, 7.3 * N3, r_tilt), 7.3 * N3)
    np.testing.assert_allclose(a, b, rtol=1e-13)


def test_similarity_fit_recovers_height_ratio_yaw_and_offset_exactly():
    """Eq. 2 with the true camera: s = H_d / H, delta = psi_d - psi, t = Rz(psi)^T (X_d - X_c) / H."""
    psi_d, xd = 0.1, START + np.array([3.0, 1.0, 5.0])
    psi, xi = -0.35, START + np.array([-2.0, -3.0, -6.0])
    g_d = closed_form_g(euler_to_R(0.0, 0.0, psi_d), xd, psi_d)
    R = euler_to_R(0.0, 0.0, psi)
    g = ground_coords(pixels(R, xi), N3)
    s, delta, t = similarity_fit(g, g_d)
    xc, xcd = xi + R @ CAM.tc, xd + euler_to_R(0.0, 0.0, psi_d) @ CAM.tc
    H, Hd = POINTS[0, 2] - xc[2], POINTS[0, 2] - xcd[2]
    assert s == pytest.approx(Hd / H, rel=1e-12)
    assert delta == pytest.approx(psi_d - psi, abs=1e-12)
    np.testing.assert_allclose(t, (euler_to_R(0.0, 0.0, psi).T @ (xcd - xc))[:2] / H, atol=1e-12)


def test_at_the_goal_the_fit_is_identity_whatever_the_estimate():
    """With a 30 % wrong N3 the desired and the current set go through the same wrong map: at
    y = y_d the fit is s = 1, delta = 0, t = 0 exactly; away from it it still points the right way."""
    rng = np.random.default_rng(3)
    n3_hat = N3 * (1.0 + rng.uniform(-0.3, 0.3, (3, 3)))
    yd = pixels(euler_to_R(0.0, 0.0, 0.0), START)
    g_d = ground_coords(yd, n3_hat)
    s, delta, t = similarity_fit(ground_coords(yd, n3_hat), g_d)
    assert (s, delta) == pytest.approx((1.0, 0.0), abs=1e-13)
    np.testing.assert_allclose(t, 0.0, atol=1e-13)
    y = pixels(euler_to_R(0.0, 0.0, -0.2), START + np.array([0.0, 0.0, -6.0]))   # too high, yawed left
    s, delta, _ = similarity_fit(ground_coords(y, n3_hat), g_d)
    assert s < 1.0 and delta > 0.0


def test_similarity_fit_refuses_too_few_or_coincident_points():
    with pytest.raises(ValueError):
        similarity_fit(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError):
        similarity_fit(np.ones((3, 2)), np.ones((3, 2)))


def test_rates_have_the_right_signs_and_bounds():
    psi_rate, z_rate = image_yaw_height_rates(0.9, 0.2, 20.0, 0.5, 0.2, 0.05, 1.0)
    assert psi_rate == 0.05                    # bounded
    assert z_rate == pytest.approx(0.2 * 20.0 * math.log(1 / 0.9))   # too high (s < 1): descend
    assert z_rate > 0.0
    psi_rate, z_rate = image_yaw_height_rates(2.0, -0.01, 20.0, 0.5, 0.2, 0.05, 1.0)
    assert psi_rate == pytest.approx(-0.005) and z_rate == -1.0       # too low: climb, bounded
    assert image_yaw_height_rates(1.0, 0.0, 20.0, 0.5, 0.2, 0.05, 1.0) == (0.0, 0.0)


def _controller(kind="random", seed=1, goal=START + np.array([3.0, 3.0, 5.0]), psi_d=0.1):
    import dataclasses

    from controller import Targets, make_controller
    from controller.scenario_camera import initial_theta
    from run_core.scenario import load_scenario

    yd = pixels(euler_to_R(0.0, 0.0, psi_d), goal)
    cc = dataclasses.replace(load_scenario("robust").controller_cfg, variant="partitioned",
                             theta0=initial_theta(CAM, kind, 0.3, seed=seed),
                             targets=Targets(z_bar=START[2], psi_bar=0.0, y_d=yd.mean(0), points_d=yd))
    return make_controller(cc), yd


def test_partitioned_refuses_fewer_than_two_points():
    import dataclasses

    from controller import Targets, make_controller
    from run_core.scenario import load_scenario

    cc = load_scenario("robust").controller_cfg
    for pts in (None, [[300.0, 200.0]]):
        with pytest.raises(ValueError, match="at least 2 points"):
            make_controller(dataclasses.replace(cc, variant="partitioned",
                                                targets=Targets(points_d=pts)))


def test_partitioned_converges_in_closed_loop_from_a_30_percent_estimate():
    """The FMU flies; the four points are rendered by the closed-form pinhole above. From the
    paper's start to a goal 3 m forward, 3 m right, 5 m lower and 0.1 rad of yaw, known only
    through its image: < 1 px RMS, yaw within 1e-3 rad and height within 0.1 m by 40 s."""
    from controller.types import MEASUREMENT_LAYOUT
    from fmu_plant import Plant, ensure_fmu

    goal, psi_d = START + np.array([3.0, 3.0, 5.0]), 0.1
    ctrl, yd = _controller(goal=goal, psi_d=psi_d)
    h, z = 0.002, np.empty(len(MEASUREMENT_LAYOUT))
    with Plant(ensure_fmu(), {"x0": START[0], "y0": START[1], "z0": START[2]}) as p:
        idx = np.array([p.output_vector_names.index(n) for n in MEASUREMENT_LAYOUT])
        for k in range(int(40.0 / h) + 1):
            p.output_vector().take(idx, out=z)
            px = pixels(euler_to_R(z[6], z[7], z[8]), z[0:3])
            visible = np.all((px >= 0) & (px < (768, 576)), axis=1)
            cmd = ctrl.step_points(k * h, z, px, None, visible)
            p.set_inputs(cmd.u, *cmd.tau)
            p.do_step(h)
    rms = float(np.sqrt(np.mean(np.sum((px - yd) ** 2, axis=1))))
    assert rms < 1.0
    assert abs(z[8] - psi_d) < 1e-3 and abs(z[2] - goal[2]) < 0.1
    assert ctrl.psi_bar == pytest.approx(psi_d, abs=1e-3)      # the image moved the targets there
    assert ctrl.z_bar == pytest.approx(goal[2], abs=0.1)
