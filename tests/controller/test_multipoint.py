"""controller.multipoint (classical calibrated IBVS for N points) against closed forms and finite
differences of an independent projection (docs/model.md conventions: p_c = Rc^T (R^T (x - xi) - tc))."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from controller import camera_model as cm
from controller import multipoint as mp
from controller import scenario_camera as sc
from run_core.scenario import camera_from_params

CAM = camera_from_params()
K = (CAM.a_u, CAM.a_v, CAM.u0, CAM.v0)
RNG = np.random.default_rng(1818)


def sk(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def pixel_of_pc(pc: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3)."""
    return np.column_stack([CAM.a_u * pc[:, 0] / pc[:, 2] + CAM.u0, CAM.a_v * pc[:, 1] / pc[:, 2] + CAM.v0])


def camera_points(X: np.ndarray, R: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """NED points (N, 3) in camera axes for the vehicle pose (R, xi): eq. 5 of docs/model.md."""
    return ((X - xi) @ R - CAM.tc) @ CAM.Rc


def random_camera_points(n: int) -> np.ndarray:
    return np.column_stack([RNG.uniform(-3, 3, n), RNG.uniform(-3, 3, n), RNG.uniform(2.0, 60.0, n)])


def fd(f, h: float = 1e-6):
    return (f(h) - f(-h)) / (2 * h)


def test_point_interaction_matrix_is_the_derivative_of_the_projection() -> None:
    """One point: (x, y)' = L [v_c; w_c], against a central difference along the camera motion
    p_c(h) = expm(h sk(w_c))^T (p_c - h v_c) (the point fixed, the camera moving)."""
    for pc in random_camera_points(20):
        tw = RNG.normal(0, 1, 6)
        L = mp.point_interaction_matrix(pc[0] / pc[2], pc[1] / pc[2], pc[2])

        def xy(h: float, pc=pc, tw=tw) -> np.ndarray:
            q = expm(h * sk(tw[3:])).T @ (pc - h * tw[:3])
            return q[:2] / q[2]

        assert L @ tw == pytest.approx(fd(xy), rel=1e-7, abs=1e-9)
    # closed form at the principal point: pure translation along the optical axis does nothing
    L0 = mp.point_interaction_matrix(0.0, 0.0, 5.0)
    assert np.array_equal(L0, [[-0.2, 0, 0, 0, -1, 0], [0, -0.2, 0, 1, 0, 0]])
    with pytest.raises(ValueError):
        mp.point_interaction_matrix(0.1, 0.1, 0.0)


def test_stacked_pixel_interaction_matrix() -> None:
    """N points: shape (2N, 6), rows (u_k, v_k) = diag(a_u, a_v) L_k, and the pixel rate of every
    point (central differences of the pixel projection)."""
    pc = random_camera_points(5)
    pix = pixel_of_pc(pc)
    L = mp.interaction_matrix(pix, pc[:, 2], *K)
    assert L.shape == (10, 6)
    xy = mp.normalized_coordinates(pix, *K)
    assert xy == pytest.approx(pc[:, :2] / pc[:, 2:], rel=1e-12)
    for k in range(5):
        Lk = mp.point_interaction_matrix(xy[k, 0], xy[k, 1], pc[k, 2])
        assert np.array_equal(L[2 * k : 2 * k + 2], np.diag([CAM.a_u, CAM.a_v]) @ Lk)
    tw = RNG.normal(0, 1, 6)

    def s(h: float) -> np.ndarray:  # rows: p_c(h)^T = (p_c - h v_c)^T expm(h sk(w_c))
        return pixel_of_pc((pc - h * tw[:3]) @ expm(h * sk(tw[3:]))).reshape(-1)

    assert L @ tw == pytest.approx(fd(s), rel=1e-6, abs=1e-6)
    with pytest.raises(ValueError, match="depth"):
        mp.interaction_matrix(pix, -pc[:, 2], *K)
    with pytest.raises(ValueError, match="shape"):
        mp.interaction_matrix(pix, pc[:3, 2], *K)


def test_twist_transformation_of_the_camera_mount() -> None:
    V, Vi = mp.camera_to_body_twist(CAM.Rc, CAM.tc), mp.body_to_camera_twist(CAM.Rc, CAM.tc)
    assert V @ Vi == pytest.approx(np.eye(6), abs=1e-15)
    # the camera centre's velocity in body axes is v_b + w_b x tc; its axes turn with w_b
    vb, wb = RNG.normal(0, 1, 3), RNG.normal(0, 1, 3)
    tw_c = Vi @ np.r_[vb, wb]
    assert tw_c[:3] == pytest.approx(CAM.Rc.T @ (vb + np.cross(wb, CAM.tc)), rel=1e-14)
    assert tw_c[3:] == pytest.approx(CAM.Rc.T @ wb, rel=1e-14)


def _pose_and_points(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pose near the paper's start and n ground points around the paper's feature, in view."""
    from controller.backstepping import euler_to_R

    R = euler_to_R(0.05, -0.08, 0.3)
    xi = np.array([13.0, -55.0, -55.0]) + RNG.normal(0, 1, 3)
    X = CAM.feature + np.column_stack([RNG.uniform(-4, 4, n), RNG.uniform(-4, 4, n), np.zeros(n)])
    assert (camera_points(X, R, xi)[:, 2] > 0).all()
    return R, xi, X


def test_ned_interaction_matrix_against_the_plant_projection() -> None:
    """s' = J [v; w_n] for the vehicle moving in NED (xi(h) = xi + h v, R(h) = expm(h sk(w_n)) R),
    with the FMU's projection chain (docs/model.md eq. 5)."""
    R, xi, X = _pose_and_points(6)
    pc = camera_points(X, R, xi)
    L = mp.interaction_matrix(pixel_of_pc(pc), pc[:, 2], *K)
    J = mp.ned_interaction_matrix(L, R, CAM.Rc, CAM.tc)
    assert J.shape == (12, 6)
    tw = RNG.normal(0, 1, 6)

    def s(h: float) -> np.ndarray:
        return pixel_of_pc(camera_points(X, expm(h * sk(tw[3:])) @ R, xi + h * tw[:3])).reshape(-1)

    assert J @ tw == pytest.approx(fd(s), rel=1e-6, abs=1e-6)


def test_body_matrix_is_the_papers_eq6_over_depth() -> None:
    """Cross-check with controller.camera_model: for the paper's feature, L V^-1 (acting on
    [v_b; w_b]) equals eq. 6's depth-independent A divided by cz (true theta, n33 = 1)."""
    R, xi, _ = _pose_and_points(1)
    th39 = cm.to39(sc.theta_true(CAM))
    y, cz = cm.project(CAM.N(True), CAM.feature, R, xi)
    pc = camera_points(CAM.feature[None, :], R, xi)
    Lb = mp.interaction_matrix(pixel_of_pc(pc), pc[:, 2], *K) @ mp.body_to_camera_twist(CAM.Rc, CAM.tc)
    assert Lb == pytest.approx(cm.interaction_matrix(th39, R, xi, y) / cz, rel=1e-9, abs=1e-9)


def test_law_closed_forms() -> None:
    pc = random_camera_points(5)
    pix = pixel_of_pc(pc)
    des = pix + RNG.normal(0, 20, pix.shape)
    lam = 0.7
    # e = 0: no motion
    assert np.array_equal(mp.ibvs_camera_twist(pix, pix, pc[:, 2], *K, lam), np.zeros(6))
    # N = 3: L (6 x 6) invertible, so s' = L v = -lambda e exactly
    L3 = mp.interaction_matrix(pix[:3], pc[:3, 2], *K)
    v3 = mp.ibvs_camera_twist(pix[:3], des[:3], pc[:3, 2], *K, lam)
    assert L3 @ v3 == pytest.approx(-lam * mp.image_error(pix[:3], des[:3]), rel=1e-8, abs=1e-8)
    # N = 5: least squares, L^T (L v + lambda e) = 0
    L5 = mp.interaction_matrix(pix, pc[:, 2], *K)
    e5 = mp.image_error(pix, des)
    v5 = mp.ibvs_camera_twist(pix, des, pc[:, 2], *K, lam)
    assert v5 == pytest.approx(np.linalg.lstsq(L5, -lam * e5, rcond=None)[0], rel=1e-9, abs=1e-12)
    assert np.abs(L5.T @ (L5 @ v5 + lam * e5)).max() < 1e-6 * np.abs(L5.T @ e5).max()
    # N = 1: minimum-norm solution L^T (L L^T)^-1 (-lambda e)
    L1 = mp.interaction_matrix(pix[:1], pc[:1, 2], *K)
    e1 = mp.image_error(pix[:1], des[:1])
    v1 = mp.ibvs_camera_twist(pix[:1], des[:1], pc[:1, 2], *K, lam)
    assert v1 == pytest.approx(L1.T @ np.linalg.solve(L1 @ L1.T, -lam * e1), rel=1e-9, abs=1e-12)
    assert mp.image_error([[1.0, 2.0], [3.0, 4.0]], [[0.5, 0.0], [3.0, 5.0]]).tolist() == [0.5, 2.0, 0.0, -1.0]
    with pytest.raises(ValueError):
        mp.image_error(pix, des[:2])


def test_kinematic_closed_loop_converges() -> None:
    """4 coplanar points, the camera a free rigid body driven by v_c = -lambda L^+ e: from 1-2 m
    and ~10 deg off the goal the error decays like exp(-lambda t) to 1e-6 of its start."""
    X = CAM.feature + np.array([[2.0, 2.0, 0.0], [-2.0, 2.0, 0.0], [-2.0, -2.0, 0.0], [2.0, -2.0, 0.0]])
    Rg = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera looking down (NED +z)
    og = CAM.feature - np.array([0.0, 0.0, 10.0])

    def pix_depth(Rw: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pc = (X - o) @ Rw
        return pixel_of_pc(pc), pc[:, 2]

    des, _ = pix_depth(Rg, og)
    Rw, o = Rg @ expm(sk([0.1, -0.12, 0.15])), og + np.array([1.5, -1.0, 2.0])
    lam, dt = 1.0, 0.002
    e0 = np.linalg.norm(mp.image_error(pix_depth(Rw, o)[0], des))
    for k in range(7000):  # 14 s
        pix, Z = pix_depth(Rw, o)
        tw = mp.ibvs_camera_twist(pix, des, Z, *K, lam)
        o = o + dt * Rw @ tw[:3]
        Rw = Rw @ expm(dt * sk(tw[3:]))
        if k == 1000:  # t = 2 s: close to exp(-2) of the start already
            assert np.linalg.norm(mp.image_error(pix, des)) < 0.3 * e0
    e = np.linalg.norm(mp.image_error(pix_depth(Rw, o)[0], des))
    assert e0 > 50.0 and e < 1e-6 * e0
    assert o == pytest.approx(og, abs=1e-4) and Rw == pytest.approx(Rg, abs=1e-6)  # the goal pose


@pytest.mark.parametrize("n", [3, 5])
def test_vehicle_command(n: int) -> None:
    """dof 6: the camera twist mapped rigidly to the centre of mass and NED, so J [v; R w_b] =
    L v_c; dof 4: least squares on the (v_N, v_E, v_D, w_D) columns of J, no roll/pitch rate."""
    R, xi, X = _pose_and_points(n)
    pc = camera_points(X, R, xi)
    pix, Z = pixel_of_pc(pc), pc[:, 2]
    des = pix + RNG.normal(0, 15, pix.shape)
    lam = 0.5
    args = (pix, des, Z, *K, CAM.Rc, CAM.tc, R, lam)
    L = mp.interaction_matrix(pix, Z, *K)
    J = mp.ned_interaction_matrix(L, R, CAM.Rc, CAM.tc)
    e = mp.image_error(pix, des)
    v, wb = mp.ibvs_vehicle_command(*args, dof=6)
    vc = mp.ibvs_camera_twist(pix, des, Z, *K, lam)
    assert mp.body_to_camera_twist(CAM.Rc, CAM.tc) @ np.r_[R.T @ v, wb] == pytest.approx(vc, rel=1e-9, abs=1e-12)
    assert J @ np.r_[v, R @ wb] == pytest.approx(L @ vc, rel=1e-8, abs=1e-8)
    if n == 3:
        assert J @ np.r_[v, R @ wb] == pytest.approx(-lam * e, rel=1e-6, abs=1e-6)
    v4, w4 = mp.ibvs_vehicle_command(*args, dof=4)
    J4 = J[:, [0, 1, 2, 5]]
    c = np.r_[v4, w4[2]]
    assert w4[0] == 0.0 and w4[1] == 0.0
    assert np.abs(J4.T @ (J4 @ c + lam * e)).max() < 1e-8 * np.abs(J4.T @ e).max()
    assert J @ np.r_[v4, w4] == pytest.approx(J4 @ c, rel=1e-12, abs=1e-9)
    with pytest.raises(ValueError, match="dof"):
        mp.ibvs_vehicle_command(*args, dof=5)  # type: ignore[arg-type]
