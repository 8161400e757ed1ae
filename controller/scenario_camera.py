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
    if kind == "true":
        d = np.zeros_like(th)
    elif kind == "uniform_low":
        d = np.full_like(th, -frac)
    elif kind == "uniform_high":
        d = np.full_like(th, frac)
    elif kind == "random":
        d = frac * np.random.default_rng(seed).choice([-1.0, 1.0], size=th.size)
    elif kind == "random_uniform":
        d = np.random.default_rng(seed).uniform(-frac, frac, size=th.size)
    else:
        raise ValueError(f"unknown initial estimate kind {kind!r}")
    return th * (1.0 + d)
