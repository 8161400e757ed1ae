"""Classical *calibrated* image-based visual servoing (IBVS) for N feature points: the baseline
for the several-point work of issue #18. Pure math (numpy only): no I/O, no clocks, not wired into
any run loop.

Conventions (those of docs/model.md and of the plant FMU):

- ``R`` (3, 3) maps body -> NED; ``xi`` (3,) is the NED position of the centre of mass, m.
- The camera is rigidly mounted: ``Rc`` (3, 3) holds the camera axes (columns) in body axes and
  ``tc`` (3,) the camera centre in body axes, m. A NED point ``x`` is, in camera axes,
  ``p_c = Rc^T (R^T (x - xi) - tc)``; its depth is ``Z = p_c[2]`` (m) and its pixel
  ``(u, v) = (a_u p_c[0] / Z + u0, a_v p_c[1] / Z + v0)`` (px), eq. 5.
- Normalised image coordinates ``(x, y) = ((u - u0) / a_u, (v - v0) / a_v)`` (dimensionless).
- Twists are stacked ``[linear; angular]``, shape (6,), in m/s and rad/s:
  the camera twist ``[v_c; w_c]`` (velocity of the camera centre and angular velocity, both in
  camera axes), the body twist ``[v_b; w_b]`` (centre-of-mass velocity and body rates, both in
  body axes), the NED twist ``[v; w_n]`` (centre-of-mass velocity and angular velocity, both in
  NED axes).
- Stacked image vectors, shape (2 N,), are ``(u_1, v_1, u_2, v_2, ...)``; interaction matrices
  have the matching rows, shape (2 N, 6).

The law (Chaumette & Hutchinson, "Visual servo control, Part I", IEEE RAM 2006, eqs. 3-5, 11):
``e = s - s*``, ``L_s`` the stacked interaction matrix with the true intrinsics and each point's
depth, and the camera twist ``v_c = -lambda L_s^+ e``, so that ``e' = -lambda L_s L_s^+ e``
(exponential decrease of e when L_s has full row rank, and of its projection on the range of
L_s otherwise). The twist is then mapped to the vehicle (:func:`ibvs_vehicle_command`): the full
6-DOF body / NED twist, or the 4 degrees of freedom a helicopter's inner loops track (NED
velocity and the yaw rate), with the least-squares law on the corresponding 4 columns.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = [
    "normalized_coordinates",
    "point_interaction_matrix",
    "interaction_matrix",
    "camera_to_body_twist",
    "body_to_camera_twist",
    "ned_interaction_matrix",
    "image_error",
    "ibvs_camera_twist",
    "ibvs_vehicle_command",
]


def _skew(a: np.ndarray) -> np.ndarray:
    """sk(a), shape (3, 3), with ``sk(a) b = a x b``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _pixels(pixels: np.ndarray) -> np.ndarray:
    p = np.asarray(pixels, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"pixels must have shape (N, 2) with N >= 1, not {p.shape}")
    return p


def _depths(depths: np.ndarray, n: int) -> np.ndarray:
    Z = np.asarray(depths, dtype=float).reshape(-1)
    if Z.shape != (n,):
        raise ValueError(f"depths must have shape ({n},), not {np.shape(depths)}")
    if not np.all(Z > 0.0):
        raise ValueError("every depth must be > 0 (a point in front of the camera)")
    return Z


def normalized_coordinates(pixels: np.ndarray, a_u: float, a_v: float, u0: float, v0: float) -> np.ndarray:
    """Normalised image coordinates of pixels.

    Parameters
    ----------
    pixels : array_like, shape (N, 2), px
        ``(u, v)`` per point.
    a_u, a_v : float, px
        Focal lengths in pixels.
    u0, v0 : float, px
        Principal point.

    Returns
    -------
    numpy.ndarray, shape (N, 2), dimensionless
        ``((u - u0) / a_u, (v - v0) / a_v)`` per point.
    """
    p = _pixels(pixels)
    return np.column_stack([(p[:, 0] - u0) / a_u, (p[:, 1] - v0) / a_v])


def point_interaction_matrix(x: float, y: float, Z: float) -> np.ndarray:
    """Interaction matrix of one point in normalised coordinates.

    Parameters
    ----------
    x, y : float, dimensionless
        Normalised image coordinates of the point.
    Z : float, m
        Its depth (> 0).

    Returns
    -------
    numpy.ndarray, shape (2, 6)
        ``L`` with ``(x', y') = L [v_c; w_c]`` for a point fixed in the world and the camera
        moving with the twist ``[v_c; w_c]`` (m/s, rad/s, camera axes)::

            L = [[-1/Z,    0, x/Z,     x y, -(1 + x^2),  y],
                 [   0, -1/Z, y/Z, 1 + y^2,       -x y, -x]]

        Units of the columns: 1/m for the linear part, 1/rad (dimensionless) for the angular.
    """
    if not Z > 0.0:
        raise ValueError(f"depth Z = {Z} must be > 0")
    return np.array(
        [
            [-1.0 / Z, 0.0, x / Z, x * y, -(1.0 + x * x), y],
            [0.0, -1.0 / Z, y / Z, 1.0 + y * y, -x * y, -x],
        ]
    )


def interaction_matrix(
    pixels: np.ndarray, depths: np.ndarray, a_u: float, a_v: float, u0: float, v0: float
) -> np.ndarray:
    """Stacked pixel interaction matrix of N points (true intrinsics, each point's own depth).

    Parameters
    ----------
    pixels : array_like, shape (N, 2), px
        Current ``(u, v)`` of each point.
    depths : array_like, shape (N,), m
        Depth of each point along the optical axis (> 0), e.g. the FMU's ``depth``, ``depth_k``.
    a_u, a_v, u0, v0 : float, px
        True intrinsics.

    Returns
    -------
    numpy.ndarray, shape (2 N, 6), px/m (linear columns) and px/rad (angular columns)
        ``L_s`` with ``s' = L_s [v_c; w_c]``, ``s = (u_1, v_1, ..., u_N, v_N)``: point k's rows
        ``2k, 2k+1`` are ``diag(a_u, a_v) point_interaction_matrix(x_k, y_k, Z_k)``.
    """
    p = _pixels(pixels)
    Z = _depths(depths, p.shape[0])
    xy = normalized_coordinates(p, a_u, a_v, u0, v0)
    scale = np.array([[a_u], [a_v]])
    return np.vstack([scale * point_interaction_matrix(x, y, z) for (x, y), z in zip(xy, Z)])


def camera_to_body_twist(Rc: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Twist transformation from the camera to the body.

    Parameters
    ----------
    Rc : array_like, shape (3, 3)
        Camera axes (columns) in body axes (a proper rotation).
    tc : array_like, shape (3,), m
        Camera centre in body axes.

    Returns
    -------
    numpy.ndarray, shape (6, 6)
        ``V`` with ``[v_b; w_b] = V [v_c; w_c]`` for the rigid camera mount:
        ``w_b = Rc w_c`` and ``v_b = Rc v_c - w_b x tc``, i.e.
        ``V = [[Rc, sk(tc) Rc], [0, Rc]]``.
    """
    Rc = np.asarray(Rc, dtype=float)
    tc = np.asarray(tc, dtype=float)
    V = np.zeros((6, 6))
    V[:3, :3] = Rc
    V[:3, 3:] = _skew(tc) @ Rc
    V[3:, 3:] = Rc
    return V


def body_to_camera_twist(Rc: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Inverse of :func:`camera_to_body_twist`.

    Parameters
    ----------
    Rc : array_like, shape (3, 3)
        Camera axes (columns) in body axes.
    tc : array_like, shape (3,), m
        Camera centre in body axes.

    Returns
    -------
    numpy.ndarray, shape (6, 6)
        ``V^-1`` with ``[v_c; w_c] = V^-1 [v_b; w_b]``: ``v_c = Rc^T (v_b + w_b x tc)``,
        ``w_c = Rc^T w_b``, i.e. ``V^-1 = [[Rc^T, -Rc^T sk(tc)], [0, Rc^T]]``.
    """
    Rc = np.asarray(Rc, dtype=float)
    tc = np.asarray(tc, dtype=float)
    Vi = np.zeros((6, 6))
    Vi[:3, :3] = Rc.T
    Vi[:3, 3:] = -Rc.T @ _skew(tc)
    Vi[3:, 3:] = Rc.T
    return Vi


def ned_interaction_matrix(L: np.ndarray, R: np.ndarray, Rc: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """The interaction matrix acting on the vehicle's NED twist.

    Parameters
    ----------
    L : array_like, shape (2 N, 6)
        Interaction matrix on the camera twist (:func:`interaction_matrix`), px/m and px/rad.
    R : array_like, shape (3, 3)
        Attitude, body -> NED.
    Rc : array_like, shape (3, 3)
        Camera axes in body axes.
    tc : array_like, shape (3,), m
        Camera centre in body axes.

    Returns
    -------
    numpy.ndarray, shape (2 N, 6)
        ``J`` with ``s' = J [v; w_n]``, where ``v`` (m/s) is the NED velocity of the centre of
        mass and ``w_n`` (rad/s) the angular velocity in NED axes:
        ``J = L V^-1 blockdiag(R^T, R^T)`` (``[v_b; w_b] = [R^T v; R^T w_n]``).
    """
    R = np.asarray(R, dtype=float)
    T = np.zeros((6, 6))
    T[:3, :3] = R.T
    T[3:, 3:] = R.T
    return np.asarray(L, dtype=float) @ body_to_camera_twist(Rc, tc) @ T


def image_error(pixels: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Stacked image error.

    Parameters
    ----------
    pixels, desired : array_like, shape (N, 2), px
        Current and desired ``(u, v)`` of each point (same point order).

    Returns
    -------
    numpy.ndarray, shape (2 N,), px
        ``e = s - s* = (u_1 - u*_1, v_1 - v*_1, ...)``.
    """
    p, d = _pixels(pixels), _pixels(desired)
    if p.shape != d.shape:
        raise ValueError(f"pixels {p.shape} and desired {d.shape} differ in shape")
    return (p - d).reshape(-1)


def ibvs_camera_twist(
    pixels: np.ndarray,
    desired: np.ndarray,
    depths: np.ndarray,
    a_u: float,
    a_v: float,
    u0: float,
    v0: float,
    gain: float,
) -> np.ndarray:
    """The classical calibrated IBVS law, ``v_c = -lambda L_s^+ e``.

    Parameters
    ----------
    pixels, desired : array_like, shape (N, 2), px
        Current and desired pixels of the N points.
    depths : array_like, shape (N,), m
        Current depth of each point (> 0): true depths (calibrated baseline).
    a_u, a_v, u0, v0 : float, px
        True intrinsics.
    gain : float, 1/s
        ``lambda`` (> 0).

    Returns
    -------
    numpy.ndarray, shape (6,)
        Camera twist ``[v_c; w_c]`` in camera axes, m/s and rad/s. ``L_s^+`` is the
        Moore-Penrose pseudo-inverse (least squares for N > 3, minimum norm for N < 3).
    """
    L = interaction_matrix(pixels, depths, a_u, a_v, u0, v0)
    return -float(gain) * (np.linalg.pinv(L) @ image_error(pixels, desired))


def ibvs_vehicle_command(
    pixels: np.ndarray,
    desired: np.ndarray,
    depths: np.ndarray,
    a_u: float,
    a_v: float,
    u0: float,
    v0: float,
    Rc: np.ndarray,
    tc: np.ndarray,
    R: np.ndarray,
    gain: float,
    dof: Literal[6, 4] = 6,
) -> tuple[np.ndarray, np.ndarray]:
    """The IBVS law mapped to the vehicle.

    Parameters
    ----------
    pixels, desired : array_like, shape (N, 2), px
        Current and desired pixels of the N points.
    depths : array_like, shape (N,), m
        Current depth of each point (> 0).
    a_u, a_v, u0, v0 : float, px
        True intrinsics.
    Rc : array_like, shape (3, 3)
        Camera axes in body axes.
    tc : array_like, shape (3,), m
        Camera centre in body axes.
    R : array_like, shape (3, 3)
        Current attitude, body -> NED.
    gain : float, 1/s
        ``lambda`` (> 0).
    dof : {6, 4}
        6: the full law, ``[v_c; w_c] = -lambda L_s^+ e`` mapped rigidly to the centre of mass
        (:func:`camera_to_body_twist`) and to NED axes. 4: the degrees of freedom the
        helicopter's inner loops track: ``(v, w_nz) = -lambda J4^+ e`` with ``J4`` the columns
        (v_N, v_E, v_D, w_n,D) of :func:`ned_interaction_matrix` (roll and pitch rates taken as
        0: they are what the inner loop uses to produce the velocity).

    Returns
    -------
    v : numpy.ndarray, shape (3,), m/s
        Commanded NED velocity of the centre of mass.
    w : numpy.ndarray, shape (3,), rad/s
        dof = 6: the commanded body rates ``w_b`` (body axes). dof = 4: ``(0, 0, r)``, the
        commanded angular velocity in NED axes, r about NED down (= psi' when roll and pitch
        rates are 0).
    """
    R = np.asarray(R, dtype=float)
    if dof == 6:
        vb_wb = camera_to_body_twist(Rc, tc) @ ibvs_camera_twist(pixels, desired, depths, a_u, a_v, u0, v0, gain)
        return R @ vb_wb[:3], vb_wb[3:]
    if dof == 4:
        L = interaction_matrix(pixels, depths, a_u, a_v, u0, v0)
        J4 = ned_interaction_matrix(L, R, Rc, tc)[:, [0, 1, 2, 5]]
        c = -float(gain) * (np.linalg.pinv(J4) @ image_error(pixels, desired))
        return c[:3], np.array([0.0, 0.0, c[3]])
    raise ValueError(f"dof must be 6 or 4, not {dof!r}")
