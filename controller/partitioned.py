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
"""
from __future__ import annotations

import math

import numpy as np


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
