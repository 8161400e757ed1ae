"""The hover equilibrium of a scenario (:func:`find_equilibrium`)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.camera_model import intrinsics_matrix
from run_core.scenario import camera_from_params

from .common import StabilityError, _euler_to_quat, _euler_to_R
from .fmu_model import FMUModel

# ------------------------------------------------------------------------------------------
# equilibrium

@dataclass
class Equilibrium:
    """The hover equilibrium of a scenario.

    Attributes
    ----------
    x13 : ndarray, shape (13,)
        FMU state (:data:`FMU_STATES`): position m, velocity m/s, quaternion, rates rad/s.
    u : ndarray, shape (4,)
        Trim inputs (u N, tau_x, tau_y, tau_z N).
    meas : ndarray, shape (14,)
        The measurement at the equilibrium (:data:`MEAS_NAMES`), from the FMU outputs.
    euler : ndarray, shape (3,)
        (phi, theta, psi), rad.
    pixel : ndarray, shape (2,)
        Feature pixel at the equilibrium, px (= y_d up to the residual).
    depth : float
        Feature depth along the optical axis, m.
    residuals : dict
        max |f(x*, u*)| (state derivatives), |pixel - y_d| px, closed-form vs Newton position
        difference m, and the controller's residuals |u''| N/s^2 and |tau_ctrl - tau*| N at the
        equilibrium (filled by :func:`linearize_controller`).
    """

    x13: np.ndarray
    u: np.ndarray
    meas: np.ndarray
    euler: np.ndarray
    pixel: np.ndarray
    depth: float
    residuals: dict = field(default_factory=dict)

    @property
    def position(self) -> np.ndarray:
        """NED position, m, shape (3,)."""
        return self.x13[:3].copy()

    def to_dict(self) -> dict:
        """JSON-friendly dict: state (position, velocity, euler, rates, quaternion) and input."""
        return {
            "state": {"position_ned_m": self.x13[0:3].tolist(),
                      "velocity_ned_m_s": self.x13[3:6].tolist(),
                      "euler_rad": self.euler.tolist(),
                      "rates_body_rad_s": self.x13[10:13].tolist(),
                      "quaternion": self.x13[6:10].tolist()},
            "input": {"u_N": float(self.u[0]), "tau": self.u[1:].tolist()},
            "pixel_px": self.pixel.tolist(),
            "depth_m": float(self.depth),
            "residuals": {k: float(v) for k, v in self.residuals.items()},
        }


def _closed_form_position(params: dict, y_d, z_bar: float, psi_bar: float) -> np.ndarray:
    """Position (3,) where a level camera at yaw psi_bar and height z_bar sees the feature at y_d."""
    cam = camera_from_params(params)
    K = intrinsics_matrix(cam.a_u, cam.a_v, cam.u0, cam.v0)
    Rc, tc, feat = cam.Rc, cam.tc, cam.feature
    R = _euler_to_R(0.0, 0.0, psi_bar)
    ray_b = Rc @ np.linalg.solve(K, np.array([y_d[0], y_d[1], 1.0]))   # body axes, depth 1
    # feat - xi = R (tc + s ray_b), z component fixes the depth s
    a, b = (R @ tc)[2], (R @ ray_b)[2]
    if abs(b) < 1e-12:
        raise StabilityError("the ray of y_d is horizontal at a level attitude: no hover point")
    s = (feat[2] - z_bar - a) / b
    if not s > 0:
        raise StabilityError(f"the feature would be behind the camera (depth {s:.3g} m)")
    xi = feat - R @ (tc + s * ray_b)
    xi[2] = z_bar
    return xi


def find_equilibrium(scenario, fmu_path=None, tol_px: float = 1e-9) -> Equilibrium:
    """Hover equilibrium of ``scenario``: level, yaw psi_bar, height z_bar, feature at y_d.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
    fmu_path : path, optional
    tol_px : float
        Newton stops when |pixel - y_d| < tol_px (px).

    Returns
    -------
    Equilibrium

    Notes
    -----
    The position follows in closed form from the pinhole model (the ray of y_d through the
    camera centre meets the plane z = feat_z at the feature); the trim inputs from eqs. 2 and 4
    at w = 0: u = m g, P tau = (c1 u + c2) e3.  Newton on the FMU's own pixel output (its
    directional derivatives) then polishes (x, y); the difference to the closed form is reported
    as ``residuals["closed_form_vs_newton_m"]``.  Raises :class:`StabilityError` if the
    residuals are not at rounding level.
    """
    p = scenario.plant_params
    tg = scenario.controller_cfg.targets
    y_d = np.asarray(tg.y_d, float)
    psi = float(tg.psi_bar)
    xi0 = _closed_form_position(p, y_d, float(tg.z_bar), psi)
    m, g = p["m"], p["g"]
    P = np.array([[p["l1"], 0.0, -p["l3"]], [0.0, p["l1"], 0.0], [0.0, 0.0, p["l2"]]])
    u0 = m * g
    tau = np.linalg.solve(P, np.array([0.0, 0.0, p["c1"] * u0 + p["c2"]]))
    u = np.concatenate([[u0], tau])
    q = _euler_to_quat(0.0, 0.0, psi)
    x = np.concatenate([xi0, np.zeros(3), q, np.zeros(3)])
    with FMUModel(p, fmu_path) as fmu:
        for _ in range(20):
            y = fmu.outputs(x, u)
            r = y[12:14] - y_d
            if np.max(np.abs(r)) < tol_px:
                break
            _, _, C, _ = fmu.jacobians(x, u)
            x[0:2] -= np.linalg.solve(C[12:14, 0:2], r)
        y = fmu.outputs(x, u)
        f = fmu.derivatives(x, u)
        depth = float(fmu._plant.get("depth"))
        visible = fmu._plant.get("visible") > 0.5
    res = {"max_abs_state_derivative": float(np.max(np.abs(f))),
           "pixel_error_px": float(np.linalg.norm(y[12:14] - y_d)),
           "closed_form_vs_newton_m": float(np.linalg.norm(x[:3] - xi0))}
    if not visible:
        raise StabilityError("the feature is not visible at the hover equilibrium")
    if res["max_abs_state_derivative"] > 1e-9 or res["pixel_error_px"] > 1e-6:
        raise StabilityError(f"no hover equilibrium found: residuals {res}")
    return Equilibrium(x13=x, u=u, meas=y, euler=y[6:9].copy(), pixel=y[12:14].copy(),
                       depth=depth, residuals=res)
