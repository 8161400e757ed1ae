"""Camera model identities (paper eqs. 5-7, 33, 35), potentials U1/U2 (eq. 36), theta0 builder."""
import math

import numpy as np

from run_core.scenario import camera_from_params
import pytest
from scipy.linalg import expm

from controller import camera_model as cm
from controller import estimator as est
from controller import scenario_camera as sc
from controller.backstepping import euler_to_R

CAM = camera_from_params()
TH39 = cm.to39(sc.theta_true(CAM))


def pinhole(cam, R, xi):
    """Independent projection: camera frame from Rc, tc directly (no N, no theta)."""
    pb = R.T @ (cam.feature - xi)
    pc = cam.Rc.T @ (pb - cam.tc)
    return np.array([cam.a_u * pc[0] / pc[2] + cam.u0, cam.a_v * pc[1] / pc[2] + cam.v0])


STATES = [(np.array([13.0, -55.0, -55.0]), (0.0, 0.0, 0.0)),
          (np.array([8.0, -52.0, -54.0]), (0.1, -0.15, 0.3)),
          (np.array([4.8, -50.0, -55.0]), (-0.05, 0.08, -0.2))]


def test_paper_numbers():
    """docs/model.md: start pixel ~ (469.7, 203.4) at 57.6 m depth, |theta_true| ~ 1.3e5."""
    y = pinhole(CAM, np.eye(3), STATES[0][0])
    assert np.allclose(y, [469.74, 203.38], atol=0.01)
    assert abs(np.linalg.det(CAM.Rc) - 1.0) < 1e-12
    _, cz = cm.project(CAM.N(False), CAM.feature, np.eye(3), STATES[0][0])
    assert abs(cz - 57.56) < 0.01
    assert 1.2e5 < np.linalg.norm(TH39) < 1.4e5
    yeq = pinhole(CAM, np.eye(3), np.array([4.8, -50.0, -55.0]))
    assert np.allclose(yeq, [382.0, 280.0], atol=1e-9)


def test_theta_layout():
    N = CAM.N(True)
    assert N[2, 2] == 1.0
    for k in range(3):
        for j in range(3):
            for l in range(3):
                assert TH39[9 * k + 3 * j + l] == pytest.approx(N[k, j] * CAM.feature[l])
    assert np.allclose(TH39[27:], N.ravel())
    th38 = sc.theta_true(CAM, 38)
    assert th38.size == 38 and np.allclose(cm.to39(th38), TH39)
    assert np.allclose(th38[27:], [*N[0], *N[1], N[2, 0], N[2, 1], N[2, 3]])


@pytest.mark.parametrize("xi,eul", STATES)
def test_interaction_matrix_eq6_finite_difference(xi, eul):
    """A [v_body; w] / cz equals the pixel rate of an independent pinhole projection."""
    R = euler_to_R(*eul)
    rng = np.random.default_rng(3)
    vb, w = rng.normal(size=3), 0.3 * rng.normal(size=3)
    y = pinhole(CAM, R, xi)
    A = cm.interaction_matrix(TH39, R, xi, y)
    cz = cm.depth(TH39, R, xi)
    h = 1e-5

    def pose(s):                                      # body velocity vb, body rates w
        return R @ expm(cm.skew(w) * s), xi + R @ (vb * s) + 0.0
    # exact constant-twist pose to O(h^2) in position (second-order term cancels in central FD)
    (Rp, xp), (Rm, xm) = pose(h), pose(-h)
    ydot = (pinhole(CAM, Rp, xp) - pinhole(CAM, Rm, xm)) / (2 * h)
    pred = A @ np.concatenate([vb, w]) / cz
    assert np.allclose(pred, ydot, rtol=1e-6, atol=1e-6 * np.abs(ydot).max()), (pred, ydot)


def _rand_theta_products(rng):
    N = rng.normal(size=(3, 4)) * 300.0
    x = rng.normal(size=3) * 40.0
    return N, x, cm.theta_from_N(N, x)


@pytest.mark.parametrize("xi,eul", STATES)
def test_eq33_linear_parameterisation_with_offset(xi, eul):
    R = euler_to_R(*eul)
    y = pinhole(CAM, R, xi)
    dy = y - np.array([382.0, 280.0]) + np.array([3.0, -2.0])
    K1, K2 = np.diag([2e-6, 3e-6]), 2e-8 * np.eye(2)
    g1, g2 = K1 @ dy, K2 @ dy
    A = cm.interaction_matrix(TH39, R, xi, y)
    A1, A2 = np.column_stack([A[:, 4], -A[:, 3], A[:, 2]]), A[:, 5]
    Y1, Y2 = cm.Y1_matrix(R, xi, y, g1), cm.Y2_row(R, xi, y, g2)
    assert np.allclose(Y1 @ TH39, A1.T @ g1, rtol=1e-10)
    assert np.allclose(Y2 @ TH39, A2 @ g2, rtol=1e-10)
    # 38 parameters (n33 = 1): affine, the offset column is not zero
    th38 = sc.theta_true(CAM, 38)
    assert np.allclose(Y1[:, cm.FREE38] @ th38 + Y1[:, cm.I_N33], A1.T @ g1, rtol=1e-10)
    assert np.abs(Y1[:, cm.I_N33]).max() > 1e-3 * np.abs(A1.T @ g1).max()
    # linear in every theta39, not only the true one
    rng = np.random.default_rng(7)
    for _ in range(3):
        t = rng.normal(size=39)
        At = cm.interaction_matrix(t, R, xi, y)
        assert np.allclose(cm.Y1_matrix(R, xi, y, g1) @ t,
                           np.column_stack([At[:, 4], -At[:, 3], At[:, 2]]).T @ g1)
        Om = rng.normal(size=(2, 6))
        assert np.isclose(np.sum(Om * At), cm.functional_A(Om, R, xi, y) @ t)


def test_eq35_e_j_and_scale():
    rng = np.random.default_rng(5)
    for xi, eul in STATES:
        R = euler_to_R(*eul)
        y = pinhole(CAM, R, xi)
        W = cm.W_matrix(R, xi, y)
        assert np.abs(W @ TH39).max() < 1e-9 * np.abs(W).max() * np.abs(TH39).max()
        # eq. 35 as written, for an arbitrary (N_hat, x_hat)
        N, x, th = _rand_theta_products(rng)
        h = N @ np.append(R.T @ (x - xi), 1.0)
        e_direct = h[2] * y - h[:2]
        assert np.allclose(W @ th, e_direct, rtol=1e-9, atol=1e-9 * np.abs(e_direct).max())
        # 39 parameters: e_j(c theta) = c e_j(theta); 38 (n33 = 1 fixed): not scale-invariant
        assert np.allclose(W @ (2.5 * th), 2.5 * (W @ th))
        th38 = sc.theta_true(CAM, 38)
        e38 = W[:, cm.FREE38] @ (0.7 * th38) + W[:, cm.I_N33]
        assert np.abs(e38).max() > 1.0


def test_U1_underflows_for_paper_theta_and_gradient_small():
    U1, g, tg = est.U1_and_grad(sc.theta_true(CAM), 1.0, 1e-4)
    assert U1 == 0.0 and g is None and tg == 0.0          # exp(-1.8e10): exact underflow
    th = np.array([0.3, -0.2, 0.5])
    U1, g, tg = est.U1_and_grad(th, 1.0, 1e-4)
    f = lambda t: 1.0 / (math.exp(t @ t) - 1.0 + 1e-4)
    fd = np.array([(f(th + 1e-6 * e) - f(th - 1e-6 * e)) / 2e-6 for e in np.eye(3)])
    assert np.isclose(U1, f(th)) and np.allclose(g, fd, rtol=1e-6)
    assert np.isclose(tg, th @ g)


def test_U2_det_barrier_gradient():
    xi, eul = STATES[1]
    R = euler_to_R(*eul)
    y = pinhole(CAM, R, xi)
    rng = np.random.default_rng(2)
    th = TH39 * (1 + 0.3 * rng.choice([-1, 1], 39))
    U2, g, D = est.det_barrier(th, R, xi, y, 1e-4, 1.0)
    for i in rng.choice(39, 8, replace=False):
        e = np.zeros(39)
        e[i] = 1e-4 * max(1.0, abs(th[i]))
        fd = (est.det_barrier(th + e, R, xi, y, 1e-4, 1.0)[0]
              - est.det_barrier(th - e, R, xi, y, 1e-4, 1.0)[0]) / (2 * e[i])
        assert np.isclose(g[i], fd, rtol=1e-4, atol=1e-6 * np.abs(g).max())


def test_initial_theta_kinds():
    t = sc.theta_true(CAM)
    assert np.allclose(sc.initial_theta(CAM, "uniform_low"), 0.7 * t)
    assert np.allclose(sc.initial_theta(CAM, "uniform_high"), 1.3 * t)
    r = sc.initial_theta(CAM, "random", seed=4)
    nz = t != 0
    assert np.allclose(np.abs(r[nz] / t[nz] - 1.0), 0.3)
    assert not np.allclose(r, sc.initial_theta(CAM, "random", seed=5))
    assert np.allclose(r, sc.initial_theta(CAM, "random", seed=4))
    assert sc.initial_theta(CAM, "random", seed=1, n_params=39).size == 39
