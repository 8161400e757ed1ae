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
from .jit import njit
from .multipoint import ibvs_vehicle_command
from .paper import P_PSI_BAR, P_YD_U, P_YD_V, P_Z_BAR
from .robust import Q_EXTERNAL, R_EXT_E, R_EXT_N, RobustController
from .types import MEASUREMENT_LAYOUT, Command


@njit
def _dehom_map(pixels, M):
    """Rows dehom(M [y; 1]) of pixels (n, 2) through the 3x3 matrix M, and their third
    homogeneous coordinate (n,)."""
    n = pixels.shape[0]
    out = np.empty((n, 2))
    w = np.empty(n)
    for i in range(n):
        u, v = pixels[i, 0], pixels[i, 1]
        h0 = M[0, 0] * u + M[0, 1] * v + M[0, 2]
        h1 = M[1, 0] * u + M[1, 1] * v + M[1, 2]
        h2 = M[2, 0] * u + M[2, 1] * v + M[2, 2]
        out[i, 0], out[i, 1], w[i] = h0 / h2, h1 / h2, h2
    return out, w


@njit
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
    n3 = np.ascontiguousarray(N3)
    return _dehom_map(np.ascontiguousarray(pixels), n3 @ np.ascontiguousarray(R_tilt) @ np.linalg.inv(n3))[0]


@njit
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
    g, qz = _dehom_map(np.ascontiguousarray(pixels_level), np.linalg.inv(np.ascontiguousarray(N3)))
    for i in range(g.shape[0]):
        if not qz[i] > 0.0:
            g[i, 0] = g[i, 1] = np.nan
    return g


@njit
def _similarity(g, g_d):
    """(s, delta, t0, t1) of :func:`similarity_fit`; s = NaN when the desired points coincide."""
    n = g.shape[0]
    m0 = m1 = d0 = d1 = 0.0
    for i in range(n):
        m0 += g[i, 0]
        m1 += g[i, 1]
        d0 += g_d[i, 0]
        d1 += g_d[i, 1]
    m0, m1, d0, d1 = m0 / n, m1 / n, d0 / n, d1 / n
    re = im = den = 0.0
    for i in range(n):                          # sum conj(zd') z' and sum |zd'|^2
        a0, a1 = g_d[i, 0] - d0, g_d[i, 1] - d1
        b0, b1 = g[i, 0] - m0, g[i, 1] - m1
        re += a0 * b0 + a1 * b1
        im += a0 * b1 - a1 * b0
        den += a0 * a0 + a1 * a1
    if den == 0.0:
        return np.nan, 0.0, 0.0, 0.0
    re, im = re / den, im / den                 # a = s e^{i delta}
    return math.hypot(re, im), math.atan2(im, re), m0 - (re * d0 - im * d1), m1 - (re * d1 + im * d0)


def similarity_fit(g: np.ndarray, g_d: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares 2-D similarity g_i ~ s Rot(delta) g_d,i + t (eq. 2 of the module docstring;
    Umeyama's closed form, in complex numbers z = g_x + i g_y: a = sum conj(zd') z' / sum |zd'|^2
    over the centred sets, s = |a|, delta = arg a, t = mean(z) - a mean(zd)).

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
    g = np.ascontiguousarray(g, dtype=float)
    g_d = np.ascontiguousarray(g_d, dtype=float)
    if len(g) < 2 or g.shape != g_d.shape:
        raise ValueError(f"similarity_fit needs n >= 2 matching points, got {g.shape} and {g_d.shape}")
    s, delta, t0, t1 = _similarity(g, g_d)
    if math.isnan(s):
        raise ValueError("similarity_fit: the desired points coincide")
    return s, delta, np.array([t0, t1])


@njit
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


@njit
def outer_rates(pixels, points_d, n3, euler, height_hat_m, k_psi, k_z, yaw_rate_max, climb_rate_max):
    """The whole outer step: (ok, s, delta, t0, t1, psi_bar_rate, z_bar_rate) from the measured
    pixels (n, 2), the desired ones (n, 2), N3-hat (3, 3) and the Euler angles (3,) rad; ok is
    False (and the rates 0) when a ray does not meet the ground or the fit is degenerate."""
    r_tilt = euler_to_R(0.0, 0.0, euler[2]).T @ euler_to_R(euler[0], euler[1], euler[2])
    g = ground_coords(level_pixels(pixels, n3, r_tilt), n3)
    g_d = ground_coords(points_d, n3)
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(g_d))):
        return False, np.nan, np.nan, np.nan, np.nan, 0.0, 0.0
    s, delta, t0, t1 = _similarity(g, g_d)
    if math.isnan(s):
        return False, s, delta, t0, t1, 0.0, 0.0
    psi_rate, z_rate = image_yaw_height_rates(s, delta, height_hat_m, k_psi, k_z, yaw_rate_max,
                                              climb_rate_max)
    return True, s, delta, t0, t1, psi_rate, z_rate


class _PointsLaw:
    """What the several-point laws share: an inner chain (by default the robust variant, fed the
    centroid: :meth:`_inner_step`), the desired image, the moving height and yaw targets (the
    inner law's ``_prm[P_Z_BAR]``, ``_prm[P_PSI_BAR]``) and the step on n points (all points in
    view: :meth:`_outer` moves the targets, else :meth:`_hold`)."""

    #: the fewest points the law takes (the similarity of the outer step needs two)
    min_points = 2

    def __init__(self, cfg):
        pts = cfg.targets.points_d
        if pts is None or len(pts) < self.min_points:
            raise ValueError(f"variant {cfg.variant!r} needs targets.points_d with at least "
                             f"{self.min_points} points")
        self.cfg = cfg
        self.points_d = np.asarray(pts, float)
        self.inner = self._make_inner(cfg)
        self.reset()

    def _make_inner(self, cfg):
        """The inner chain: the robust variant."""
        return RobustController(cfg)

    def reset(self) -> None:
        """Back to t = 0: the inner law's state and the targets of the configuration (the
        height and yaw targets the image has moved go back to ``cfg.targets``)."""
        self.inner.reset()
        prm = self.inner._prm
        prm[P_Z_BAR], prm[P_PSI_BAR] = self.cfg.targets.z_bar, self.cfg.targets.psi_bar
        self.t_prev: float | None = None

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

    def step_points(self, t: float, z: np.ndarray, pixels: np.ndarray, depth: np.ndarray | None,
                    visible: np.ndarray) -> Command:
        """One control period.

        Parameters
        ----------
        t : float
            Time, s.
        z : ndarray, shape (15,)
            The packed measurement (controller.types.MEASUREMENT_LAYOUT); the inner law's input
            is built from it (:meth:`_inner_step`; not modified in place).
        pixels : ndarray, shape (n, 2)
            Every point's pixel, px, in the order of ``targets.points_d``.
        depth : ndarray, shape (n,), or None
            Their depths, m (the calibrated law needs them; the uncalibrated one does not).
        visible : ndarray of bool, shape (n,)
        """
        dt = 0.0 if self.t_prev is None else t - self.t_prev
        self.t_prev = t
        if bool(np.all(visible)):
            self._outer(dt, z, pixels, depth)
        else:
            self._hold()
        return self._inner_step(t, z, pixels, visible)

    def _inner_step(self, t: float, z: np.ndarray, pixels: np.ndarray, visible: np.ndarray) -> Command:
        """The inner law's step on the centroid of the points (no pixel while one is out of view)."""
        zc = np.array(z, float)
        if bool(np.all(visible)):
            zc[12:14] = np.mean(pixels, axis=0)
            zc[14] = 1.0
        else:
            zc[12] = zc[13] = math.nan
            zc[14] = 0.0
        return self.inner.step_packed(t, zc)

    def warm_up(self) -> None:
        """Step twice at rest on the desired image (every point in view, level at the height
        target), then :meth:`reset`: the compiled kernels of the inner law and of the outer step
        are loaded (or compiled) now, not in the first control period of a real-time link (the
        controller process calls this before it serves its first state)."""
        n = len(self.points_d)
        z = np.zeros(len(MEASUREMENT_LAYOUT))
        z[2] = self.cfg.targets.z_bar
        z[12:14], z[14] = self.points_d.mean(axis=0), 1.0
        depth, visible = np.full(n, abs(self.cfg.targets.z_bar)), np.ones(n, bool)
        for t in (0.0, 0.002):
            self.step_points(t, z, self.points_d, depth, visible)
        self.reset()

    def _move_targets(self, psi_rate: float, z_rate: float, dt: float) -> None:
        """Advance the yaw and height targets at psi_rate rad/s and z_rate m/s over dt s."""
        prm = self.inner._prm
        prm[P_PSI_BAR] += psi_rate * dt
        prm[P_Z_BAR] += z_rate * dt

    def _outer(self, dt: float, z: np.ndarray, pixels: np.ndarray, depth) -> None:
        raise NotImplementedError

    def _hold(self) -> None:
        """A point out of view: the targets stay where they are."""

    def trace(self):
        """The inner law's per-step diagnostics (theta_hat_norm, e_norm, e1_u, e1_v)."""
        return self.inner.trace()

    def diagnostics(self) -> dict:
        """The inner law's diagnostics plus the moving targets."""
        out = self.inner.diagnostics()
        out.update(z_bar=self.z_bar, psi_bar=self.psi_bar)
        return out


class PartitionedController(_PointsLaw):
    """Variant "partitioned": several ground points, yaw and height from the image.

    Parameters
    ----------
    cfg : controller.ControllerConfig
        ``targets.points_d`` (n, 2) px, n >= 2: the desired image of the points, in the FMU's
        point order; ``partitioned`` (PartitionedOptions) the outer loops' gains and bounds; the
        rest as for "robust" (``theta0``: the estimate, from which N3-hat comes).
    """

    def reset(self) -> None:
        """Back to t = 0; the inner law servoes the desired centroid."""
        super().reset()
        prm = self.inner._prm
        prm[P_YD_U], prm[P_YD_V] = self.points_d.mean(axis=0)
        self.fit: tuple[float, float, np.ndarray] | None = None   # the last (s, delta, t)

    def n3_hat(self) -> np.ndarray:
        """N3-hat (3, 3): the first three columns of the estimated projection matrix (the inner
        law's full theta-hat: theta39, or the stacked Theta of paper-points)."""
        return cm.n3_of(self.inner.theta)

    def _outer(self, dt, z, pixels, depth) -> None:
        """The similarity of the point sets moves the targets (depth not used: uncalibrated)."""
        op = self.cfg.partitioned
        ok, sc, delta, t0, t1, psi_rate, z_rate = outer_rates(
            np.ascontiguousarray(pixels, dtype=float), self.points_d, self.n3_hat(), z[6:9],
            op.height_hat_m, op.k_psi, op.k_z, op.yaw_rate_max, op.climb_rate_max)
        if ok:
            self.fit = (sc, delta, np.array([t0, t1]))
            self._move_targets(psi_rate, z_rate, dt)

    def diagnostics(self) -> dict:
        """The inner law's diagnostics plus the moving targets and the last fit."""
        out = super().diagnostics()
        if self.fit is not None:
            out.update(scale=self.fit[0], yaw_error=self.fit[1], translation=self.fit[2].copy())
        return out


class CalibratedPointsController(_PointsLaw):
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
        if cfg.true_camera is None:
            raise ValueError("variant 'ibvs-calibrated-points' needs the true camera")
        self.cam = cfg.true_camera
        super().__init__(cfg)

    def reset(self) -> None:
        """Back to t = 0; the inner chain takes its velocity reference from this law."""
        super().reset()
        self.inner._rprm[Q_EXTERNAL] = 1.0

    def _outer(self, dt, z, pixels, depth) -> None:
        op, cam = self.cfg.partitioned, self.cam
        R = euler_to_R(z[6], z[7], z[8])
        v, w = ibvs_vehicle_command(pixels, self.points_d, depth, cam.a_u, cam.a_v, cam.u0, cam.v0,
                                    cam.Rc, cam.tc, R, self.cfg.robust.k_img, dof=4)
        rs = self.inner._rs
        rs[R_EXT_N], rs[R_EXT_E] = v[0], v[1]
        self._move_targets(min(max(w[2], -op.yaw_rate_max), op.yaw_rate_max),
                           min(max(v[2], -op.climb_rate_max), op.climb_rate_max), dt)

    def _hold(self) -> None:
        """A point out of view: zero velocity reference, the targets stay."""
        rs = self.inner._rs
        rs[R_EXT_N] = rs[R_EXT_E] = 0.0
