"""Several ground points: yaw and height read from the image (a partitioned law, issue 18).

The single-point laws servo one pixel and hold yaw and height with DGPS/IMU targets. With n >= 2
coplanar ground points the image itself fixes yaw and height. This module holds the math of the
partitioned decomposition (as in Corke & Hutchinson's partitioned IBVS, here on the ground
plane): the translation is left to a single-point law servoing the points' centroid, and yaw
and height come from the similarity that maps the desired point set onto the current one.

Ground coordinates. For a pixel y of the *virtual level camera* (the image de-rotated to zero
roll and pitch, as the robust variant does: y_v = dehom(N3 R_tilt N3^-1 [y; 1])), the ray in the
yaw frame (x forward, y right, z down; the level body axes) is q = N3^-1 [y_v; 1] (N3 = N[:, :3]
= K Rc^T up to scale), and the point where it meets the ground is, relative to the camera,

    g = (q_x / q_z, q_y / q_z) = Rz(psi)^T (X - X_c)[:2] / H                         (1)

with X the point's NED position, X_c the camera's, H the camera's height above the (horizontal)
plane of the points. g is dimensionless (m per m of height) and needs no depth: the unknown
scale of N cancels in the ratio. Written for the desired image too (g_d, the same N3 and no
tilt: the goal is level), the current and desired sets are related by

    g_i = s Rot(delta) g_d,i + t,   s = H_d / H,  delta = psi_d - psi,
    t = Rz(psi)^T (X_d - X_c)[:2] / H                                                (2)

exactly when N3 is the true one. :func:`similarity_fit` recovers (s, delta, t) by least squares
(Umeyama's closed form in complex numbers). With an estimated N3 the two sets are distorted by
the same projective map, so g = g_d still holds exactly at the goal (s = 1, delta = 0, t = 0
whatever the estimate); only the loop gains change away from it.

Commands (:func:`image_yaw_height_rates`): psi_bar' = k_psi delta, z_bar' = k_z H_hat ln(1/s)
(NED z down: too high, s < 1, descends), each bounded; the chain of the single-point law tracks
the moving targets. Units: rad, m, s; shapes stated per function. Pure math, no I/O.

:class:`PartitionedController` (variant "partitioned") puts it together around the robust
variant: the robust law servoes the centroid of the points (its feature pixel is the centroid,
its y_d the desired centroid), and its height and yaw targets move at the rates above. While any
point is out of view the robust law gets no pixel (it holds, as for one lost feature) and the
targets stay where they are.
"""
from __future__ import annotations

import math

import numpy as np

from . import camera_model as cm
from .backstepping import euler_to_R
from .multipoint import ibvs_vehicle_command
from .paper import P_PSI_BAR, P_YD_U, P_YD_V, P_Z_BAR
from .robust import Q_EXTERNAL, R_EXT_E, R_EXT_N, RobustController
from .types import Command


def level_pixels(pixels: np.ndarray, N3: np.ndarray, R_tilt: np.ndarray) -> np.ndarray:
    """Pixels of the virtual level camera: y_v = dehom(N3 R_tilt N3^-1 [y; 1]).

    Parameters
    ----------
    pixels : ndarray, shape (n, 2)
        Measured pixels (u, v), px.
    N3 : ndarray, shape (3, 3)
        The first three columns of the (estimated) projection matrix N (any scale).
    R_tilt : ndarray, shape (3, 3)
        Body -> yaw-frame rotation, Rz(psi)^T R (roll and pitch only), dimensionless.

    Returns
    -------
    ndarray, shape (n, 2)
        De-rotated pixels, px.
    """
    y = np.asarray(pixels, float)
    H = N3 @ R_tilt @ np.linalg.inv(N3)
    h = np.column_stack([y, np.ones(len(y))]) @ H.T
    return h[:, :2] / h[:, 2:3]


def ground_coords(pixels_level: np.ndarray, N3: np.ndarray) -> np.ndarray:
    """Ground coordinates g (eq. 1 of the module docstring) of level-camera pixels.

    Parameters
    ----------
    pixels_level : ndarray, shape (n, 2)
        Pixels of the virtual level camera, px.
    N3 : ndarray, shape (3, 3)
        First three columns of the (estimated) projection matrix, any scale.

    Returns
    -------
    ndarray, shape (n, 2)
        (forward, right) offset of each point from the camera in the yaw frame per metre of the
        camera's height above the points' plane, m/m. Rays that do not point down (q_z <= 0)
        give NaN.
    """
    y = np.asarray(pixels_level, float)
    q = np.column_stack([y, np.ones(len(y))]) @ np.linalg.inv(N3).T
    qz = np.where(q[:, 2] > 0.0, q[:, 2], np.nan)
    return q[:, :2] / qz[:, None]


def similarity_fit(g: np.ndarray, g_d: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares 2-D similarity g_i ~ s Rot(delta) g_d,i + t (eq. 2 of the module docstring).

    Parameters
    ----------
    g, g_d : ndarray, shape (n, 2), n >= 2
        Current and desired ground coordinates (the same points in the same order), m/m.

    Returns
    -------
    s : float
        Scale, H_d / H (dimensionless).
    delta : float
        Rotation, rad (psi_d - psi for the exact camera), in (-pi, pi].
    t : ndarray, shape (2,)
        Translation, m/m.

    Raises
    ------
    ValueError
        Fewer than two points, or the desired points all coincide.
    """
    g = np.asarray(g, float)
    g_d = np.asarray(g_d, float)
    if len(g) < 2 or g.shape != g_d.shape:
        raise ValueError(f"similarity_fit needs n >= 2 matching points, got {g.shape} and {g_d.shape}")
    z = g[:, 0] + 1j * g[:, 1]
    zd = g_d[:, 0] + 1j * g_d[:, 1]
    zc, zdc = z - z.mean(), zd - zd.mean()
    den = float(np.vdot(zdc, zdc).real)
    if den == 0.0:
        raise ValueError("similarity_fit: the desired points coincide")
    a = np.vdot(zdc, zc) / den                 # sum conj(zd') z' / sum |zd'|^2 = s e^{i delta}
    t = z.mean() - a * zd.mean()
    return float(abs(a)), float(np.angle(a)), np.array([t.real, t.imag])


def image_yaw_height_rates(s: float, delta: float, height_hat_m: float, k_psi: float, k_z: float,
                           yaw_rate_max: float, climb_rate_max: float) -> tuple[float, float]:
    """Rates of the yaw and height targets from the similarity of the point sets.

    Parameters
    ----------
    s, delta : float
        Scale H_d / H and rotation, rad, from :func:`similarity_fit`.
    height_hat_m : float
        An estimate of the camera's height above the points, m (only scales the height loop's
        gain: the fixed point s = 1 does not depend on it).
    k_psi, k_z : float
        Loop gains, 1/s.
    yaw_rate_max, climb_rate_max : float
        Bounds of |psi_bar'|, rad/s, and |z_bar'|, m/s.

    Returns
    -------
    (psi_bar_rate, z_bar_rate) : (float, float)
        rad/s and m/s (NED z: positive descends).
    """
    psi_rate = min(max(k_psi * delta, -yaw_rate_max), yaw_rate_max)
    z_rate = k_z * height_hat_m * math.log(1.0 / s) if s > 0.0 else climb_rate_max
    return psi_rate, min(max(z_rate, -climb_rate_max), climb_rate_max)


class PartitionedController:
    """Variant "partitioned": several ground points, yaw and height from the image.

    Parameters
    ----------
    cfg : controller.ControllerConfig
        ``targets.points_d`` (n, 2) px, n >= 2: the desired image of the points, in the FMU's
        point order; ``partitioned`` (PartitionedOptions) the outer loops' gains and bounds; the
        rest as for "robust" (``theta0``: the estimate, from which N3-hat comes).
    """

    def __init__(self, cfg):
        pts = cfg.targets.points_d
        if pts is None or len(pts) < 2:
            raise ValueError("variant 'partitioned' needs targets.points_d with at least 2 points")
        self.cfg = cfg
        self.points_d = np.asarray(pts, float)
        self.inner = RobustController(cfg)
        self.reset()

    def reset(self) -> None:
        """Back to t = 0: the inner law's state and the targets of the configuration."""
        self.inner.reset()
        prm = self.inner._prm
        prm[P_YD_U], prm[P_YD_V] = self.points_d.mean(axis=0)
        self.t_prev: float | None = None
        self.fit: tuple[float, float, np.ndarray] | None = None   # the last (s, delta, t)

    @property
    def theta(self) -> np.ndarray:
        """The inner law's estimate theta-hat (39,)."""
        return self.inner.theta

    @property
    def z_bar(self) -> float:
        """The height target the image has moved to, m (NED)."""
        return float(self.inner._prm[P_Z_BAR])

    @property
    def psi_bar(self) -> float:
        """The yaw target the image has moved to, rad."""
        return float(self.inner._prm[P_PSI_BAR])

    def n3_hat(self) -> np.ndarray:
        """N3-hat (3, 3): the first three columns of the estimated projection matrix."""
        return cm.split(cm.to39(self.inner.theta))[1][:, :3]

    def step_points(self, t: float, z: np.ndarray, pixels: np.ndarray, depth: np.ndarray,
                    visible: np.ndarray) -> Command:
        """One control period.

        Parameters
        ----------
        t : float
            Time, s.
        z : ndarray, shape (15,)
            The packed measurement (controller.types.MEASUREMENT_LAYOUT); its pixel entries are
            replaced by the centroid (not modified in place).
        pixels : ndarray, shape (n, 2)
            Every point's pixel, px, in the order of ``targets.points_d``.
        depth : ndarray, shape (n,)
            Their depths, m: not used (uncalibrated), taken for the common interface.
        visible : ndarray of bool, shape (n,)
        """
        op = self.cfg.partitioned
        zc = np.array(z, float)
        dt = 0.0 if self.t_prev is None else t - self.t_prev
        self.t_prev = t
        if bool(np.all(visible)):
            zc[12:14] = np.mean(pixels, axis=0)
            zc[14] = 1.0
            n3 = self.n3_hat()
            r_tilt = euler_to_R(0.0, 0.0, z[8]).T @ euler_to_R(z[6], z[7], z[8])
            g = ground_coords(level_pixels(pixels, n3, r_tilt), n3)
            g_d = ground_coords(self.points_d, n3)
            if np.all(np.isfinite(g)):
                self.fit = similarity_fit(g, g_d)
                psi_rate, z_rate = image_yaw_height_rates(
                    self.fit[0], self.fit[1], op.height_hat_m, op.k_psi, op.k_z, op.yaw_rate_max,
                    op.climb_rate_max)
                prm = self.inner._prm
                prm[P_PSI_BAR] += psi_rate * dt
                prm[P_Z_BAR] += z_rate * dt
        else:
            zc[12] = zc[13] = math.nan
            zc[14] = 0.0
        return self.inner.step_packed(t, zc)

    def trace(self):
        """The inner law's per-step diagnostics (theta_hat_norm, e_norm, e1_u, e1_v)."""
        return self.inner.trace()

    def diagnostics(self) -> dict:
        """The inner law's diagnostics plus the moving targets and the last fit."""
        out = self.inner.diagnostics()
        out.update(z_bar=self.z_bar, psi_bar=self.psi_bar)
        if self.fit is not None:
            out.update(scale=self.fit[0], yaw_error=self.fit[1], translation=self.fit[2].copy())
        return out


class CalibratedPointsController:
    """Variant "ibvs-calibrated-points": the classical calibrated IBVS baseline for several points.

    The stacked interaction matrix with the true intrinsics, mount and each point's true depth
    (controller/multipoint.py, 4 degrees of freedom): (v_NED, psi') = -lambda J4^+ (s - s*).
    The robust variant's chain tracks it: its horizontal velocity reference is v_N, v_E (bounded
    by v_max, through its third-order filter), its height and yaw targets move at v_D and psi'
    (bounded by the PartitionedOptions rate bounds). While a point is out of view it holds.

    Parameters
    ----------
    cfg : controller.ControllerConfig
        ``true_camera`` (scenario_camera.Camera, required), ``targets.points_d`` (n, 2) px,
        ``robust.k_img`` (lambda, 1/s), ``partitioned`` (the rate bounds).
    """

    def __init__(self, cfg):
        pts = cfg.targets.points_d
        if pts is None or len(pts) < 2:
            raise ValueError("variant 'ibvs-calibrated-points' needs targets.points_d with at least 2 points")
        if cfg.true_camera is None:
            raise ValueError("variant 'ibvs-calibrated-points' needs the true camera")
        self.cfg = cfg
        self.points_d = np.asarray(pts, float)
        self.cam = cfg.true_camera
        self.inner = RobustController(cfg)
        self.reset()

    def reset(self) -> None:
        """Back to t = 0."""
        self.inner.reset()
        self.inner._rprm[Q_EXTERNAL] = 1.0
        self.t_prev: float | None = None

    theta = PartitionedController.theta
    z_bar = PartitionedController.z_bar
    psi_bar = PartitionedController.psi_bar
    trace = PartitionedController.trace

    def step_points(self, t: float, z: np.ndarray, pixels: np.ndarray, depth: np.ndarray,
                    visible: np.ndarray) -> Command:
        """One control period (arguments as PartitionedController.step_points; ``depth`` (n,) m
        is used: the calibrated law needs each point's depth)."""
        op, cam = self.cfg.partitioned, self.cam
        dt = 0.0 if self.t_prev is None else t - self.t_prev
        self.t_prev = t
        zc = np.array(z, float)
        rs, prm = self.inner._rs, self.inner._prm
        if bool(np.all(visible)):
            R = euler_to_R(z[6], z[7], z[8])
            v, w = ibvs_vehicle_command(pixels, self.points_d, depth, cam.a_u, cam.a_v, cam.u0, cam.v0,
                                        cam.Rc, cam.tc, R, self.cfg.robust.k_img, dof=4)
            rs[R_EXT_N], rs[R_EXT_E] = v[0], v[1]
            prm[P_Z_BAR] += min(max(v[2], -op.climb_rate_max), op.climb_rate_max) * dt
            prm[P_PSI_BAR] += min(max(w[2], -op.yaw_rate_max), op.yaw_rate_max) * dt
            zc[12:14] = np.mean(pixels, axis=0)
            zc[14] = 1.0
        else:
            rs[R_EXT_N] = rs[R_EXT_E] = 0.0
            zc[12] = zc[13] = math.nan
            zc[14] = 0.0
        return self.inner.step_packed(t, zc)

    def diagnostics(self) -> dict:
        """The inner chain's diagnostics plus the moving targets."""
        out = self.inner.diagnostics()
        out.update(z_bar=self.z_bar, psi_bar=self.psi_bar)
        return out
