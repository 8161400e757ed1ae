"""The TRUE camera and feature of a scenario, and how theta0 is built from it.

This module is the scenario's side: it knows the truth to *build* theta_true and theta0.  The
controllers only ever receive theta0 (ControllerConfig.theta0), except "ibvs-calibrated".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import camera_model as cm


@dataclass(frozen=True)
class Camera:
    """Pinhole camera rigidly mounted on the body, and the feature point.

    a_u, a_v, u0, v0 : px.  Rc : (3, 3) body -> camera rotation, columns = camera axes in body
    axes (the paper's T_c rotation; symmetric here).  tc : (3,) camera centre in body axes, m.
    feature : (3,) NED, m.  No defaults here: the values live in the FMU's variable table
    (fmu_plant/variables.py); ``run_core.scenario.camera_from_params`` builds a Camera from it.
    """

    a_u: float
    a_v: float
    u0: float
    v0: float
    Rc: np.ndarray
    tc: np.ndarray
    feature: np.ndarray

    def N(self, normalize: bool = True) -> np.ndarray:
        """Projection matrix (3, 4), n33 = 1 when ``normalize``."""
        return cm.projection_matrix(self.a_u, self.a_v, self.u0, self.v0, self.Rc, self.tc,
                                    normalize)


def theta_true(cam: Camera, n_params: int = 38) -> np.ndarray:
    """True theta_p: (38,) with n33 = 1 (eq. 7) or (39,) (same normalisation, n33 = 1 kept)."""
    th39 = cm.theta_from_N(cam.N(True), cam.feature)
    return cm.reduce(th39, n_params)


def initial_theta(cam: Camera, kind: str = "uniform_low", frac: float = 0.3,
                  seed: int | None = None, n_params: int = 38) -> np.ndarray:
    """Initial estimate theta0 = theta_true * (1 + d), per component of the n_params-vector.

    kind : "true" (d = 0) | "uniform_low" (d = -frac) | "uniform_high" (d = +frac) |
        "random" (d = +-frac, independent random signs, ``numpy.random.default_rng(seed)``) |
        "random_uniform" (d ~ U(-frac, frac)).
    With 38 parameters n33 stays 1, so "uniform" errors are NOT a pure rescaling of theta_true.
    Entries that are zero in theta_true (n12, n32 and their products here) stay zero.
    """
    th = theta_true(cam, n_params)
    rng = np.random.default_rng(seed) if kind in ("random", "random_uniform") else None
    return th * (1.0 + _relative_errors(kind, frac, rng, th.size))


def _relative_errors(kind: str, frac: float, rng, size: int) -> np.ndarray:
    """d (size,) of :func:`initial_theta`'s kinds, the random ones drawn from ``rng``."""
    if kind == "true":
        return np.zeros(size)
    if kind == "uniform_low":
        return np.full(size, -frac)
    if kind == "uniform_high":
        return np.full(size, frac)
    if kind == "random":
        return frac * rng.choice([-1.0, 1.0], size=size)
    if kind == "random_uniform":
        return rng.uniform(-frac, frac, size=size)
    raise ValueError(f"unknown initial estimate kind {kind!r}")


def initial_theta_points(cam: Camera, points: np.ndarray, kind: str = "uniform_low", frac: float = 0.3,
                         seed: int | None = None, n_params: int = 38) -> np.ndarray:
    """The stacked initial estimate Theta0 (27 n + 11,) or (27 n + 12,) of n points sharing the
    camera (camera_model, "Several points"): Theta_true * (1 + d), per estimated component.

    The first point's theta (products of point 1 and N) draws its d exactly as
    :func:`initial_theta` does with the same seed (so its N-hat is the single-point scenario's),
    the products of points 2 .. n draw theirs next from the same generator.

    points : (n, 3) NED, m (``cam.feature`` is not used); kind, frac, seed, n_params as for
    :func:`initial_theta`.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    n = len(points)
    N = cam.N(True)
    th1 = cm.reduce(cm.theta_from_N(N, points[0]), n_params)           # (38,) or (39,)
    rest = cm.theta_points_from_N(N, points[1:])[:27 * (n - 1)]          # products of points 2..n
    rng = np.random.default_rng(seed) if kind in ("random", "random_uniform") else None
    d1, d2 = (_relative_errors(kind, frac, rng, m) for m in (th1.size, rest.size))
    th1, rest = th1 * (1.0 + d1), rest * (1.0 + d2)
    th1_39 = cm.to39(th1) if n_params == 38 else th1
    full = np.concatenate([th1_39[:27], rest, th1_39[27:]])
    return full if n_params == 39 else np.delete(full, cm.points_n33(n))
