"""Linearised stability checks of the visual-servo loop (python-control), ``helivs stability``.

What it computes (docs/stability.md has the method, the choices and the numbers):

1. The hover equilibrium of a scenario (:func:`find_equilibrium`): level, yaw and height held,
   the feature at the desired pixel y_d, trim inputs from the torque balance; closed form for the
   position, polished by Newton on the FMU and checked by residuals.
2. The plant linearisation from the FMU's Model Exchange interface (:func:`linearize_plant`):
   fmi2GetDirectionalDerivative gives the 13-state Jacobians (quaternion), which are reduced
   *exactly* to a minimal 12-state model through the local chart q = q* (x) exp(delta / 2) of the
   unit quaternion at the equilibrium (delta: body-axis attitude error, rad).  Cross-checked
   against a hand-derived analytic Jacobian of eqs. 1-5 in ZYX Euler coordinates
   (:func:`analytic_plant`); at a level equilibrium the two attitude coordinates coincide to
   first order, so the matrices must agree entry by entry.
3. The controller linearised at the same point with theta-hat frozen at a chosen estimate
   (:func:`linearize_controller`): finite differences of ``Controller.step`` on deep copies, as a
   continuous-time system (the dynamic extension u'' = F(meas, u, u'), evaluated with a zero
   integration interval) and as the discrete map of one control period (two calls of ``step``).
4. The closed loop (:func:`closed_loop`, python-control ``feedback``), its eigenvalues, damping and
   slowest mode, in continuous time and at the scenario period (plant ZOH, ``c2d``).
5. Loop margins with the loop broken at the plant input (:func:`loop_margins`): each channel with
   the others closed (gain/phase/delay margins and SISO disk margins), the multivariable
   return difference min sigma(I + L) and a D-scaled (mu upper bound) multiloop disk margin.
6. The delay margin (:func:`delay_margin`): continuous eigen-loci of L(jw) (uniform delay in all
   four input channels), confirmed with Pade approximants; for the sampled loop the eigen-loci
   of L(exp(jwh)), confirmed by the exact delayed loop at the bracketing whole periods
   (:func:`plant_discrete_delayed` also models fractional delays).
7. The gain margin of the image gain K1 (:func:`k1_gain_margin`): the factor by which K1 may grow
   (and shrink) before an eigenvalue crosses the stability boundary.
8. Plots (:func:`write_plots`) and nonlinear cross-checks in the FMU co-simulation
   (:func:`nonlinear_cross_check`).

All results are returned as python-control objects inside a :class:`StabilityReport`
(:func:`analyse`), so users can continue the analysis.

Conventions: SI units (m, s, rad, N), pixels for the image; NED inertial frame, FRD body frame.
Plant inputs ``u, tau_x, tau_y, tau_z`` (FMU names); the measurement (plant outputs, controller
inputs) is ``x y z vx vy vz phi theta psi p q r img_u img_v``.  The loop transfer L at the plant
input uses the negative-feedback convention L = -K P (closed loop stable iff det(I + L) has no
zeros in the right half plane / outside the unit circle).

Only the torque mode (the paper's chain to the end) is analysed: the rate mode needs a model of
the autopilot's rate loop.  The estimator of eq. 37 is not part of the linear model: theta-hat is
frozen (variant "paper" is analysed as "paper-noadapt" with theta0 = the chosen estimate).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Plant (FMU) inputs, also the controller outputs.
PLANT_INPUTS = ("u", "tau_x", "tau_y", "tau_z")
#: Measurement: plant outputs used by the controller, also the controller inputs.
MEAS_NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r",
              "img_u", "img_v")
#: States of the FMU (Model Exchange order).
FMU_STATES = ("x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "p", "q", "r")
#: States of the minimal 12-state plant model (att_*: body-axis attitude error of the chart).
PLANT_STATES = ("x", "y", "z", "vx", "vy", "vz", "att_x", "att_y", "att_z", "p", "q", "r")
#: Units of the measurement and inputs (for tables and plots).
UNITS = dict(x="m", y="m", z="m", vx="m/s", vy="m/s", vz="m/s", phi="rad", theta="rad",
             psi="rad", p="rad/s", q="rad/s", r="rad/s", img_u="px", img_v="px", u="N",
             tau_x="N", tau_y="N", tau_z="N")


class StabilityError(RuntimeError):
    """The analysis cannot be carried out (no equilibrium, unsupported controller mode, ...)."""


# ------------------------------------------------------------------------------------------
# small geometry helpers

def _skew(a) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _euler_to_R(phi: float, th: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi), body -> NED."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(th), math.sin(th),
                              math.cos(psi), math.sin(psi))
    return np.array([[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
                     [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
                     [-st, ct * sf, ct * cf]])


def _euler_to_quat(phi: float, th: float, psi: float) -> np.ndarray:
    """(qw, qx, qy, qz) of the ZYX Euler angles (same formula as the FMU's hv_euler_to_quat)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * th), math.sin(0.5 * th)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return np.array([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr])


def quaternion_chart(q0) -> tuple[np.ndarray, np.ndarray]:
    """Tangent map of the chart ``q(delta) = q0 (x) exp(delta / 2)`` at delta = 0.

    Parameters
    ----------
    q0 : array_like, shape (4,)
        Unit quaternion (qw, qx, qy, qz), body -> NED, of the equilibrium.

    Returns
    -------
    E : ndarray, shape (4, 3)
        dq/d delta = 0.5 q0 (x) (0, e_i): the columns are orthogonal to q0, E^T E = I / 4.
    Linv : ndarray, shape (3, 4)
        d delta/dq = 4 E^T, the derivative of the inverse chart delta = 2 vec(q0^* (x) q); it
        annihilates the radial (norm) direction q0 and Linv @ E = I.

    Notes
    -----
    delta (rad) is the attitude error in body axes, R = R0 exp(sk(delta)); at a level attitude
    it equals (phi, theta, psi - psi0) to first order, at any yaw.
    """
    q0 = np.asarray(q0, float)
    w, v = q0[0], q0[1:]
    E = 0.5 * np.vstack([-v[None, :], w * np.eye(3) + _skew(v)])
    return E, 4.0 * E.T


# ------------------------------------------------------------------------------------------
# the FMU (Model Exchange) as a function of (state, input)

class FMUModel:
    """The FMU's Model Exchange interface as f(x, u) and outputs(x, u) for linearisation.

    Parameters
    ----------
    params : dict
        FMU parameters (e.g. ``Scenario.plant_params``).
    fmu_path : path, optional
        Helicopter.fmu; default ``fmu_plant.ensure_fmu()``.

    Use as a context manager (it owns an FMU instance).  States in :data:`FMU_STATES` order,
    inputs in :data:`PLANT_INPUTS` order.
    """

    def __init__(self, params: dict, fmu_path=None):
        from fmu_plant import Plant, ensure_fmu
        self.params = dict(params)
        self._plant = Plant(fmu_path or ensure_fmu(), self.params, interface="me",
                            instance_name="stability")

    def __enter__(self) -> "FMUModel":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the FMU instance."""
        self._plant.close()

    def set(self, x, u) -> None:
        """Set the continuous state x (13,) and the inputs u (4,)."""
        self._plant.set_continuous_states(np.asarray(x, float))
        self._plant.set_inputs(*[float(v) for v in u])

    def derivatives(self, x, u) -> np.ndarray:
        """f(x, u), shape (13,), from fmi2GetDerivatives."""
        self.set(x, u)
        return self._plant.derivatives()

    def outputs(self, x, u) -> np.ndarray:
        """The measurement (14,) of :data:`MEAS_NAMES` at (x, u)."""
        self.set(x, u)
        y = self._plant.outputs()
        return np.array([y[n] for n in MEAS_NAMES])

    def jacobians(self, x, u):
        """(A13, B13, C13, D13) at (x, u) from fmi2GetDirectionalDerivative.

        Shapes (13, 13), (13, 4), (14, 13), (14, 4): d der(x) / d(x, u) and d meas / d(x, u).
        The FMU differentiates by central differences with the step cbrt(eps) max(1, |x_j|)
        (fmi2_glue.c), i.e. a relative error ~1e-10 on these smooth functions.
        """
        self.set(x, u)
        p = self._plant
        der = [f"der({s})" for s in FMU_STATES]
        A = p.jacobian(der, FMU_STATES)
        B = p.jacobian(der, PLANT_INPUTS)
        C = p.jacobian(MEAS_NAMES, FMU_STATES)
        D = p.jacobian(MEAS_NAMES, PLANT_INPUTS)
        return A, B, C, D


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
    p = params
    K = np.array([[p["a_u"], 0.0, p["u0"]], [0.0, p["a_v"], p["v0"]], [0.0, 0.0, 1.0]])
    Rc = np.array([[p[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    tc = np.array([p["tc_x"], p["tc_y"], p["tc_z"]])
    feat = np.array([p["feat_x"], p["feat_y"], p["feat_z"]])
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
    scenario : helivs.scenario.Scenario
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


# ------------------------------------------------------------------------------------------
# plant linearisation

def _ss(A, B, C, D, dt, states, inputs, outputs, name):
    import control
    return control.ss(np.asarray(A, float), np.asarray(B, float), np.asarray(C, float),
                      np.asarray(D, float), dt, states=list(states), inputs=list(inputs),
                      outputs=list(outputs), name=name)


def linearize_plant(scenario, eq: Equilibrium, fmu_path=None, full: bool = False):
    """The plant linearised at ``eq`` from the FMU's directional derivatives.

    Parameters
    ----------
    scenario : helivs.scenario.Scenario
    eq : Equilibrium
    fmu_path : path, optional
    full : bool
        Also return the 13-state (quaternion) model.

    Returns
    -------
    control.StateSpace
        Continuous time, 12 states :data:`PLANT_STATES`, inputs :data:`PLANT_INPUTS`, outputs
        :data:`MEAS_NAMES`.  ``(sys12, sys13)`` when ``full``.

    Notes
    -----
    Reduction (exact): with x13 = phi(x12) the chart of :func:`quaternion_chart`, T = d phi/d
    x12 = blockdiag(I6, E, I3) and Tinv = blockdiag(I6, 4 E^T, I3) (Tinv T = I),
    A12 = Tinv A13 T, B12 = Tinv B13, C12 = C13 T.  The term (d Tinv/dx) f(x*) that a chart adds
    vanishes because f(x*, u*) = 0.  The dropped direction is the quaternion norm: A13 q* = 0
    (the FMU builds R from q/|q| and q' = q (x) (0, w) / 2 = 0 at w = 0), so
    eig(A13) = eig(A12) + {0}.
    """
    with FMUModel(scenario.plant_params, fmu_path) as fmu:
        A13, B13, C13, D13 = fmu.jacobians(eq.x13, eq.u)
    E, Linv = quaternion_chart(eq.x13[6:10])
    T = np.zeros((13, 12))
    T[0:6, 0:6] = np.eye(6)
    T[6:10, 6:9] = E
    T[10:13, 9:12] = np.eye(3)
    Ti = np.zeros((12, 13))
    Ti[0:6, 0:6] = np.eye(6)
    Ti[6:9, 6:10] = Linv
    Ti[9:12, 10:13] = np.eye(3)
    sys12 = _ss(Ti @ A13 @ T, Ti @ B13, C13 @ T, D13, 0, PLANT_STATES, PLANT_INPUTS, MEAS_NAMES,
                "plant")
    if not full:
        return sys12
    sys13 = _ss(A13, B13, C13, D13, 0, FMU_STATES, PLANT_INPUTS, MEAS_NAMES, "plant13")
    return sys12, sys13


def analytic_plant(params: dict, eq: Equilibrium):
    """Hand-derived Jacobian of eqs. 1-5 at a level hover, ZYX Euler coordinates.

    Parameters
    ----------
    params : dict
        FMU parameters.
    eq : Equilibrium
        Must be level (phi = theta = 0) with w = 0; any yaw.

    Returns
    -------
    control.StateSpace
        States (x, y, z, vx, vy, vz, phi, theta, psi, p, q, r), inputs :data:`PLANT_INPUTS`,
        outputs :data:`MEAS_NAMES`.

    Notes
    -----
    At phi = theta = 0, w = 0, u = m g (psi = psi*)::

        d xi'/d v = I;   d v'/d u = -e3 / m;   d v'/d phi = -g (s_psi, -c_psi, 0),
        d v'/d theta = -g (c_psi, s_psi, 0)    (v' = -(u/m) R e3 + g e3, R = Rz Ry Rx)
        d eta'/d w = W^-1(0, 0) = I            (eta' = W^-1(eta) w; other terms vanish at w = 0)
        d w'/d u = -c1 / Izz e3;  d w'/d tau = I^-1 P;  d w'/d w = 0 (w x I w is quadratic)

    Pixel (eq. 5): p_b = R^T (x_f - xi), p_c = Rc^T (p_b - tc), img = (a_u pcx/pcz + u0,
    a_v pcy/pcz + v0); with J = d img / d p_c, d img/d xi = -J Rc^T R*^T and d img/d eta =
    J Rc^T sk(p_b*) (R = R* (I + sk(d eta)) at a level attitude).
    """
    p = params
    phi, th, psi = eq.euler
    if abs(phi) > 1e-9 or abs(th) > 1e-9 or np.max(np.abs(eq.x13[10:13])) > 1e-12:
        raise StabilityError("analytic_plant needs a level equilibrium at rest")
    m, g = p["m"], p["g"]
    I = np.diag([p["Ixx"], p["Iyy"], p["Izz"]])
    P = np.array([[p["l1"], 0.0, -p["l3"]], [0.0, p["l1"], 0.0], [0.0, 0.0, p["l2"]]])
    cps, sps = math.cos(psi), math.sin(psi)
    A = np.zeros((12, 12))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 6] = -g * np.array([sps, -cps, 0.0])
    A[3:6, 7] = -g * np.array([cps, sps, 0.0])
    A[6:9, 9:12] = np.eye(3)
    B = np.zeros((12, 4))
    B[5, 0] = -1.0 / m
    B[11, 0] = -p["c1"] / p["Izz"]
    B[9:12, 1:4] = np.linalg.solve(I, P)
    C = np.zeros((14, 12))
    C[0:12, 0:12] = np.eye(12)
    R = _euler_to_R(0.0, 0.0, psi)
    Rc = np.array([[p[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    tc = np.array([p["tc_x"], p["tc_y"], p["tc_z"]])
    feat = np.array([p["feat_x"], p["feat_y"], p["feat_z"]])
    pb = R.T @ (feat - eq.x13[:3])
    pc = Rc.T @ (pb - tc)
    J = np.array([[p["a_u"] / pc[2], 0.0, -p["a_u"] * pc[0] / pc[2] ** 2],
                  [0.0, p["a_v"] / pc[2], -p["a_v"] * pc[1] / pc[2] ** 2]])
    C[12:14, 0:3] = -J @ Rc.T @ R.T
    C[12:14, 6:9] = J @ Rc.T @ _skew(pb)
    D = np.zeros((14, 4))
    states = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
    return _ss(A, B, C, D, 0, states, PLANT_INPUTS, MEAS_NAMES, "plant_analytic")


def compare_plants(fmu_sys, ana_sys) -> dict:
    """Entry-wise agreement of two plant models: max |X1 - X2| / max(|X2|, 1e-300) per matrix.

    Returns
    -------
    dict
        ``{"A": rel, "B": rel, "C": rel, "D_abs": max|D1 - D2|, "max_rel": max of A, B, C}``.
    """
    out = {}
    for k in ("A", "B", "C"):
        X1, X2 = getattr(fmu_sys, k), getattr(ana_sys, k)
        out[k] = float(np.max(np.abs(X1 - X2)) / max(np.max(np.abs(X2)), 1e-300))
    out["D_abs"] = float(np.max(np.abs(fmu_sys.D - ana_sys.D)))
    out["max_rel"] = max(out["A"], out["B"], out["C"])
    return out


# ------------------------------------------------------------------------------------------
# controller linearisation

def estimate_theta(scenario, estimate="scenario") -> np.ndarray:
    """theta-hat at which the controller is frozen.

    Parameters
    ----------
    scenario : helivs.scenario.Scenario
    estimate : "scenario" | "true" | float | array_like
        "scenario": the scenario's initial estimate theta0; "true": the true parameters of the
        scenario's camera; a float s: s * theta_true component-wise (n33 stays 1 with 38
        parameters, as ``initial_theta(kind="uniform_*")``); an array: used as given.

    Returns
    -------
    ndarray, shape (38,) or (39,)
    """
    from controller.scenario_camera import theta_true
    cfg = scenario.controller_cfg
    n = cfg.estimator.n_params
    if isinstance(estimate, str):
        if estimate == "scenario":
            if cfg.theta0 is None:
                raise StabilityError("the scenario's controller has no theta0")
            return np.asarray(cfg.theta0, float).copy()
        if estimate == "true":
            return theta_true(scenario.camera, n)
        try:
            estimate = float(estimate)
        except ValueError:
            raise StabilityError(f"unknown estimate {estimate!r}: 'scenario', 'true' or a "
                                 "scale factor") from None
    if np.ndim(estimate) == 0:
        return theta_true(scenario.camera, n) * float(estimate)
    return np.asarray(estimate, float).copy()


def frozen_config(scenario, estimate="scenario", k1_scale: float = 1.0):
    """The controller configuration of the linear analysis (theta-hat frozen, K1 scaled).

    "paper" becomes "paper-noadapt" with theta0 = :func:`estimate_theta`; "paper-noadapt" gets
    that theta0 too; "robust" gets ``adapt=False`` and that theta0; "ibvs-calibrated" keeps the
    true camera (``estimate`` is ignored).  K1 (and K1_rate) are multiplied by ``k1_scale``;
    for "robust", whose law has no K1 term, its image gain ``k_img`` is scaled instead.
    Raises :class:`StabilityError` for the rate mode.
    """
    cfg = scenario.controller_cfg
    if cfg.mode != "torque":
        raise StabilityError("only the torque mode is analysed (the rate mode needs a model of "
                             "the autopilot's rate loop)")
    gains = dataclasses.replace(cfg.gains, K1=np.asarray(cfg.gains.K1, float) * k1_scale,
                                K1_rate=np.asarray(cfg.gains.K1_rate, float) * k1_scale)
    kw = dict(gains=gains)
    if cfg.variant in ("paper", "paper-noadapt"):
        kw.update(variant="paper-noadapt", theta0=estimate_theta(scenario, estimate))
    elif cfg.variant == "robust":
        # the robust law has no K1 term: its image gain is k_img (image -> velocity reference)
        kw.update(theta0=estimate_theta(scenario, estimate),
                  robust=dataclasses.replace(cfg.robust, adapt=False,
                                             k_img=cfg.robust.k_img * k1_scale))
    elif cfg.variant != "ibvs-calibrated":
        raise StabilityError(f"unknown controller variant {cfg.variant!r}")
    return dataclasses.replace(cfg, **kw)


class _Adapter:
    """Reads and writes the integrated states of a controller object (torque mode).

    PaperController: (u, u') = attributes ``u, du``; ``ddu`` (u'') is set by ``step``.
    RobustController: also the reference filter ``f = [r_f, r_f', r_f'']`` and ``f3`` (r_f''').
    These attributes are the controller's documented integration scheme (controller/paper.py,
    robust.py module docstrings); a public get/set-state API there would replace this class.
    """

    def __init__(self, ctrl):
        self.robust = hasattr(ctrl, "f") and hasattr(ctrl, "f3")
        for a in ("u", "du", "ddu", "t_prev"):
            if not hasattr(ctrl, a):
                raise StabilityError(f"controller {type(ctrl).__name__} has no attribute {a!r}")
        names = ["u", "du"]
        if self.robust:
            names += [f"{s}_{c}" for s in ("rf", "rf1", "rf2") for c in "xyz"]
        self.names = tuple(names)

    def get(self, ctrl) -> np.ndarray:
        x = [ctrl.u, ctrl.du]
        if self.robust:
            x = np.concatenate([x, *ctrl.f])
        return np.asarray(x, float)

    def set(self, ctrl, x) -> None:
        ctrl.u, ctrl.du = float(x[0]), float(x[1])
        if self.robust:
            ctrl.f = [np.array(x[2:5], float), np.array(x[5:8], float), np.array(x[8:11], float)]

    def rate(self, ctrl) -> np.ndarray:
        r = [ctrl.du, ctrl.ddu]
        if self.robust:
            r = np.concatenate([r, ctrl.f[1], ctrl.f[2], ctrl.f3])
        return np.asarray(r, float)


def _measurement(t: float, m):
    from controller.types import Measurement
    m = np.asarray(m, float)
    return Measurement(t=t, pos_ned=m[0:3].copy(), vel_ned=m[3:6].copy(), euler=m[6:9].copy(),
                       rates_body=m[9:12].copy(), pixel=m[12:14].copy())


def _cmd(c) -> np.ndarray:
    return np.array([c.u, c.tau[0], c.tau[1], c.tau[2]], float)


#: Central-difference steps: measurement (14,) and controller states (scale of each unit).
_FD_MEAS = np.array([1e-4] * 6 + [1e-6] * 6 + [1e-3] * 2)


def _fd_steps_state(names) -> np.ndarray:
    return np.array([1e-4 if n in ("u", "du") else 1e-6 for n in names])


@dataclass
class ControllerLinearisation:
    """The controller linearised at the equilibrium (theta-hat frozen).

    Attributes
    ----------
    continuous : control.StateSpace
        d x_c/dt = A x_c + B dmeas, dcmd = C x_c + D dmeas; states :attr:`state_names`
        (u N, du N/s, [robust: r_f m/s, r_f' m/s^2, r_f'' m/s^3 per axis]), inputs
        :data:`MEAS_NAMES`, outputs :data:`PLANT_INPUTS`.
    discrete : control.StateSpace or None
        The same controller as the map of one control period of ``step`` (dt = period): x_k is
        the integrated state at t_k (before the measurement m_k is used),
        x_{k+1} = A x_k + B m_k, cmd_k = C x_k + D m_k.
    x_eq : ndarray
        Controller state at the equilibrium.
    residuals : dict
        |u''| (N/s^2) and |tau - tau*| (N) of the controller at the plant equilibrium.
    cfg : ControllerConfig
        The frozen configuration that was linearised.
    """

    continuous: object
    discrete: object
    x_eq: np.ndarray
    residuals: dict
    cfg: object
    state_names: tuple


def linearize_controller(scenario, eq: Equilibrium, estimate="scenario", k1_scale: float = 1.0,
                         dt: float | None = None) -> ControllerLinearisation:
    """Linearise ``controller.make_controller`` at ``eq`` with theta-hat frozen.

    Parameters
    ----------
    scenario : helivs.scenario.Scenario
    eq : Equilibrium
    estimate : see :func:`estimate_theta`
    k1_scale : float
        Factor on K1 (image gain of eq. 31).
    dt : float, optional
        Period of the discrete map, s; default the scenario's period; 0 skips it.

    Returns
    -------
    ControllerLinearisation

    Notes
    -----
    Continuous time: the controller is the dynamic extension u'' = F(meas, u, u') (eq. 19) plus
    tau = G(meas, u, u') (eqs. 27-32), an analytic function of its arguments.  F and G are
    evaluated exactly by calling ``step(t0, meas)`` on a deep copy whose ``t_prev`` is t0 (a zero
    integration interval) after setting (u, u'); central differences give A, B, C, D.
    Discrete time: a deep copy set to x_k at t0 is stepped at t0 with m_k (the command) and at
    t0 + dt (its integration to t0 + dt gives x_{k+1}, before the second measurement is used).
    For the paper's controller this is the exact ZOH discretisation of the double integrator
    (x_{k+1} = Phi x_k + Gamma F), so (A_d - I)/dt -> A_c and B_d/dt -> B_c as dt -> 0: the
    continuous model is the limit of small periods (tested).
    """
    from controller import make_controller
    cfg = frozen_config(scenario, estimate, k1_scale)
    base = make_controller(cfg)
    t0 = 0.0
    c0 = base.step(t0, _measurement(t0, eq.meas))           # first call: u = m g, u' = 0
    ad = _Adapter(base)
    x_eq = ad.get(base)
    m_eq = np.asarray(eq.meas, float)
    res = {"controller_ddu": float(abs(base.ddu)),
           "controller_tau_minus_trim_N": float(np.max(np.abs(_cmd(c0)[1:] - eq.u[1:]))),
           "controller_u_minus_trim_N": float(abs(c0.u - eq.u[0]))}
    if ad.robust:
        res["controller_rf3"] = float(np.max(np.abs(base.f3)))

    def cont(x, m):
        c = copy.deepcopy(base)
        ad.set(c, x)
        cmd = c.step(t0, _measurement(t0, m))
        return ad.rate(c), _cmd(cmd)

    def disc(x, m, h):
        c = copy.deepcopy(base)
        ad.set(c, x)
        cmd = c.step(t0, _measurement(t0, m))
        c.step(t0 + h, _measurement(t0 + h, m_eq))
        return ad.get(c), _cmd(cmd)

    def jac(fun, nx, steps_x, *args):
        nm = len(MEAS_NAMES)
        f0, y0 = fun(x_eq, m_eq, *args)
        A = np.zeros((f0.size, nx))
        C = np.zeros((4, nx))
        B = np.zeros((f0.size, nm))
        D = np.zeros((4, nm))
        for j in range(nx):
            d = np.zeros(nx)
            d[j] = steps_x[j]
            fp, yp = fun(x_eq + d, m_eq, *args)
            fm, ym = fun(x_eq - d, m_eq, *args)
            A[:, j] = (fp - fm) / (2 * steps_x[j])
            C[:, j] = (yp - ym) / (2 * steps_x[j])
        for j in range(nm):
            d = np.zeros(nm)
            d[j] = _FD_MEAS[j]
            fp, yp = fun(x_eq, m_eq + d, *args)
            fm, ym = fun(x_eq, m_eq - d, *args)
            B[:, j] = (fp - fm) / (2 * _FD_MEAS[j])
            D[:, j] = (yp - ym) / (2 * _FD_MEAS[j])
        return f0, A, B, C, D

    nx = len(ad.names)
    hs = _fd_steps_state(ad.names)
    f0, A, B, C, D = jac(cont, nx, hs)
    res["controller_rate_at_eq"] = float(np.max(np.abs(f0)))
    csys = _ss(A, B, C, D, 0, ad.names, MEAS_NAMES, PLANT_INPUTS, "controller")
    h = scenario.period_s if dt is None else dt
    dsys = None
    if h:
        _, Ad, Bd, Cd, Dd = jac(disc, nx, hs, h)
        dsys = _ss(Ad, Bd, Cd, Dd, h, ad.names, MEAS_NAMES, PLANT_INPUTS, "controller_d")
    return ControllerLinearisation(csys, dsys, x_eq, res, cfg, ad.names)


# ------------------------------------------------------------------------------------------
# closed loop, modes

def discretize_plant(plant, h: float):
    """The plant sampled with a zero-order hold at period ``h`` (s): ``control.c2d(.., 'zoh')``."""
    import control
    return control.c2d(plant, h, "zoh")


def input_delay_discrete(n_steps: int, h: float, n_inputs: int = 4):
    """z^-n_steps I as a discrete StateSpace (a shift register of n_inputs * n_steps states)."""
    n = n_inputs * n_steps
    if n_steps == 0:
        return _ss(np.zeros((0, 0)), np.zeros((0, n_inputs)), np.zeros((n_inputs, 0)),
                   np.eye(n_inputs), h, [], [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS,
                   "delay")
    A = np.zeros((n, n))
    A[n_inputs:, :-n_inputs] = np.eye(n - n_inputs)
    B = np.zeros((n, n_inputs))
    B[:n_inputs] = np.eye(n_inputs)
    C = np.zeros((n_inputs, n))
    C[:, -n_inputs:] = np.eye(n_inputs)
    states = [f"dly{k}_{s}" for k in range(n_steps) for s in PLANT_INPUTS]
    return _ss(A, B, C, np.zeros((n_inputs, n_inputs)), h, states,
               [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS, "delay")


def closed_loop(plant, ctrl, delay=None):
    """The closed loop plant <- controller, with the controller's feedback sign built in.

    Parameters
    ----------
    plant : control.StateSpace
        Inputs :data:`PLANT_INPUTS`, outputs :data:`MEAS_NAMES` (continuous or discrete).
    ctrl : control.StateSpace
        Inputs :data:`MEAS_NAMES`, outputs :data:`PLANT_INPUTS`, same time base.
    delay : control.StateSpace, optional
        Inserted between controller and plant (e.g. :func:`input_delay_discrete`).

    Returns
    -------
    control.StateSpace
        ``control.feedback(plant, ctrl, sign=+1)``: inputs = additive disturbances at the plant
        input (``d_u, d_tau_x, ...``, N), outputs = the measurement, states = plant states then
        controller states (then delay states).
    """
    import control
    K = ctrl if delay is None else control.series(ctrl, _rename_inputs(delay))
    cl = control.feedback(plant, K, sign=1)
    states = list(plant.state_labels) + [f"ctrl_{s}" for s in ctrl.state_labels]
    if delay is not None:
        states += list(delay.state_labels)
    return _ss(cl.A, cl.B, cl.C, cl.D, cl.dt, states, [f"d_{s}" for s in PLANT_INPUTS],
               MEAS_NAMES, "closed_loop")


def _rename_inputs(delay):
    return _ss(delay.A, delay.B, delay.C, delay.D, delay.dt, delay.state_labels, PLANT_INPUTS,
               [f"plant_{s}" for s in PLANT_INPUTS], "delay")


def modes(sys) -> list[dict]:
    """Eigenvalues of ``sys.A`` with damping, natural frequency and time constant.

    For a discrete system the continuous equivalent s = ln(z) / dt is used for wn, zeta, tau.

    Returns
    -------
    list of dict
        Sorted slowest first (largest Re s): ``eig`` (complex; z for discrete), ``s`` (complex,
        1/s), ``wn_rad_s``, ``zeta``, ``time_constant_s`` (-1/Re s; inf if Re s >= 0),
        ``period_s`` (2 pi / |Im s|, None if real), ``stable``.
    """
    lam = np.linalg.eigvals(sys.A)
    dt = sys.dt
    out = []
    for z in lam:
        if dt:
            s = complex(np.log(complex(z))) / dt if z != 0 else complex(-np.inf, 0.0)
        else:
            s = complex(z)
        wn = abs(s)
        out.append(dict(eig=complex(z), s=s, wn_rad_s=wn,
                        zeta=(-s.real / wn) if wn > 0 and np.isfinite(wn) else 1.0,
                        time_constant_s=(-1.0 / s.real) if s.real < 0 else math.inf,
                        period_s=(2 * math.pi / abs(s.imag)) if abs(s.imag) > 1e-12 else None,
                        stable=bool(abs(z) < 1.0) if dt else bool(s.real < 0)))
    out.sort(key=lambda d: -d["s"].real)
    return out


def spectral_abscissa(sys) -> float:
    """max Re(eig A) (continuous) or max |eig A| - 1 (discrete): < 0 iff asymptotically stable."""
    lam = np.linalg.eigvals(sys.A) if not isinstance(sys, np.ndarray) else np.linalg.eigvals(sys)
    if getattr(sys, "dt", 0):
        return float(np.max(np.abs(lam)) - 1.0)
    return float(np.max(lam.real))


# ------------------------------------------------------------------------------------------
# loop broken at the plant input

def loop_at_plant_input(plant, ctrl):
    """L = -K P (4 x 4), the loop broken at the plant input, negative-feedback convention.

    Returns
    -------
    control.StateSpace
        Inputs: the plant inputs (N), outputs: the negated controller outputs (N), same names
        with prefixes ``in_`` / ``ret_``; I + L is the return difference.
    """
    import control
    L = -control.series(plant, ctrl)
    return _ss(L.A, L.B, L.C, L.D, L.dt, L.state_labels, [f"in_{s}" for s in PLANT_INPUTS],
               [f"ret_{s}" for s in PLANT_INPUTS], "L")


def loop_channel(plant, ctrl, i: int):
    """SISO loop L_i seen at plant input i with the other three channels closed.

    Parameters
    ----------
    plant, ctrl : control.StateSpace
        As for :func:`closed_loop` (same time base).
    i : int
        0..3, index into :data:`PLANT_INPUTS`.

    Returns
    -------
    control.StateSpace
        1 x 1, negative-feedback convention (the loop-at-a-time margins are those of L_i).
    """
    A, B, C = plant.A, plant.B, plant.C
    Ak, Bk, Ck, Dk = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    So = np.eye(4)
    So[i, i] = 0.0
    nk = Ak.shape[0]
    Acl = np.block([[A + B @ So @ Dk @ C, B @ So @ Ck], [Bk @ C, Ak]])
    Bcl = np.concatenate([B[:, i], np.zeros(nk)])[:, None]
    Ccl = -np.concatenate([Dk[i] @ C, Ck[i]])[None, :]
    return _ss(Acl, Bcl, Ccl, np.zeros((1, 1)), plant.dt,
               list(plant.state_labels) + [f"ctrl_{s}" for s in ctrl.state_labels],
               [f"in_{PLANT_INPUTS[i]}"], [f"ret_{PLANT_INPUTS[i]}"], f"L_{PLANT_INPUTS[i]}")


def default_omega(dt=None, n: int = 3000) -> np.ndarray:
    """Frequency grid, rad/s: 1e-3 .. 1e3 (continuous) or .. 0.999 pi / dt (discrete)."""
    hi = 3.0 if not dt else math.log10(0.999 * math.pi / dt)
    return np.logspace(-3, hi, n)


def freq_response(sys, omega) -> np.ndarray:
    """Complex frequency response, shape (len(omega), n_out, n_in): G(jw) or G(exp(jw dt))."""
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    pts = np.exp(1j * omega * sys.dt) if sys.dt else 1j * omega
    lam, V = np.linalg.eig(A)
    if np.linalg.cond(V) < 1e8:                        # diagonalisable: fast and accurate
        Cv, Bv = C @ V, np.linalg.solve(V, B)
        return np.einsum("ik,wk,kj->wij", Cv, 1.0 / (pts[:, None] - lam[None, :]), Bv) + D
    n = A.shape[0]
    return np.array([C @ np.linalg.solve(s * np.eye(n) - A, B) + D for s in pts])


def _crossings(x, f):
    """Refined roots of f on the grid x (sign changes, linear interpolation in log x)."""
    out = []
    s = np.sign(f)
    for k in np.nonzero(s[:-1] * s[1:] < 0)[0]:
        t = f[k] / (f[k] - f[k + 1])
        out.append((k, float(np.exp(np.log(x[k]) + t * (np.log(x[k + 1]) - np.log(x[k]))))))
    return out


def siso_margins(Lsys, omega=None) -> dict:
    """Classical and disk margins of a SISO loop (negative-feedback convention).

    Returns
    -------
    dict
        ``gain_margin`` (upper factor, inf if none), ``gain_margin_lower`` (factor < 1 below which
        it is unstable, 0 if none), ``phase_margin_deg``, ``crossover_rad_s``, ``delay_margin_s``
        (min over gain crossovers of PM / w), ``disk_margin`` alpha (skew 0) with its
        ``disk_gain_margin`` [low, high] and ``disk_phase_margin_deg``; ``peak_sensitivity``.
    """
    w = default_omega(Lsys.dt) if omega is None else omega

    def L_of(wv):
        return freq_response(Lsys, np.atleast_1d(wv))[:, 0, 0]

    Lw = L_of(w)
    pm, wc, dm = math.inf, None, math.inf
    for k, wk in _crossings(w, np.abs(Lw) - 1.0):
        wk = _refine(lambda v: abs(L_of(v)[0]) - 1.0, w[k], w[k + 1], wk)
        Lk = L_of(wk)[0]
        ph = math.degrees(math.atan2(Lk.imag, Lk.real))       # (-180, 180]
        pmk = (ph + 180.0) % 360.0                             # signed distance to -1
        if pmk > 180.0:
            pmk -= 360.0
        if abs(pmk) < abs(pm):
            pm, wc = pmk, wk
        delay = ((math.radians(ph) + math.pi) % (2 * math.pi)) / wk
        dm = min(dm, delay)
    gm_up, gm_lo = math.inf, 0.0
    for k, wk in _crossings(w, Lw.imag):
        wk = _refine(lambda v: L_of(v)[0].imag, w[k], w[k + 1], wk)
        Lk = L_of(wk)[0]
        if Lk.real < 0:
            g = -1.0 / Lk.real
            if g > 1:
                gm_up = min(gm_up, g)
            else:
                gm_lo = max(gm_lo, g)
    S = 1.0 / (1.0 + Lw)
    alpha = 1.0 / np.max(np.abs(S - 0.5))
    return dict(gain_margin=gm_up, gain_margin_lower=gm_lo, phase_margin_deg=pm,
                crossover_rad_s=wc, delay_margin_s=dm, disk_margin=float(alpha),
                disk_gain_margin=list(_disk_gain(alpha)),
                disk_phase_margin_deg=_disk_phase(alpha),
                peak_sensitivity=float(np.max(np.abs(S))))


def _refine(fun, a, b, guess):
    from scipy.optimize import brentq
    try:
        return float(brentq(fun, a, b, xtol=1e-12 * max(a, 1e-9), rtol=1e-12))
    except ValueError:
        return guess


def _disk_gain(alpha: float):
    """Gain interval guaranteed by a balanced (skew 0) disk margin alpha."""
    if alpha >= 2.0:
        return (0.0, math.inf)
    return ((2 - alpha) / (2 + alpha), (2 + alpha) / (2 - alpha))


def _disk_phase(alpha: float) -> float:
    """Phase (deg) guaranteed by a balanced disk margin alpha: 2 atan(alpha / 2)."""
    return math.degrees(2.0 * math.atan(alpha / 2.0))


def _sigma_scaled(M: np.ndarray, ld: np.ndarray) -> float:
    d = np.exp(np.concatenate([[0.0], ld]))
    return float(np.linalg.norm((d[:, None] * M) / d[None, :], 2))


def _perron_logd(M: np.ndarray) -> np.ndarray:
    """log D of the Perron scaling of |M| (d_i = sqrt(y_i / x_i)), relative to d_0."""
    A = np.abs(M) + 1e-300
    lr, Vr = np.linalg.eig(A)
    ll, Vl = np.linalg.eig(A.T)
    x = np.abs(Vr[:, np.argmax(lr.real)]) + 1e-300
    y = np.abs(Vl[:, np.argmax(ll.real)]) + 1e-300
    ld = 0.5 * (np.log(y) - np.log(x))
    return ld[1:] - ld[0]


def _mu_upper(M: np.ndarray, d0=None):
    """Upper bound of mu (diagonal complex scalar structure): min_D sigma_max(D M D^-1).

    Every D gives an upper bound; the Perron scaling starts a Nelder-Mead search over log D.
    Returns (bound, log D).
    """
    from scipy.optimize import minimize
    starts = [_perron_logd(M), np.zeros(M.shape[0] - 1)] + ([] if d0 is None else [d0])
    best = min(((_sigma_scaled(M, x0), x0) for x0 in starts), key=lambda t: t[0])
    r = minimize(lambda ld: _sigma_scaled(M, ld), best[1], method="Nelder-Mead",
                 options=dict(xatol=1e-7, fatol=1e-12, maxiter=4000))
    return (r.fun, r.x) if r.fun < best[0] else best


def mimo_margins(Lsys, omega=None) -> dict:
    """Multivariable margins of L at the plant input.

    Returns
    -------
    dict
        ``return_difference_min`` = min_w sigma_min(I + L) (and its frequency): simultaneous
        gain factors in [1/(1+s), 1/(1-s)] and phases +-2 asin(s/2) in all channels keep the
        loop stable; ``disk_margin_unstructured`` = 1 / max sigma_max(S - I/2) (full complex
        perturbation); ``disk_margin_multiloop`` = 1 / max_w mu_ub(S - I/2) (independent
        perturbations in each channel; mu_ub by diagonal D-scaling, a valid upper bound at every
        grid frequency, so this is a guaranteed lower bound on the true multiloop disk margin,
        which the loop-at-a-time disk margins bound from above) with the gain and phase it
        guarantees.
    """
    w = default_omega(Lsys.dt, 1500) if omega is None else omega
    Lw = freq_response(Lsys, w)
    I = np.eye(Lw.shape[1])
    rd = np.array([np.linalg.svd(I + X, compute_uv=False)[-1] for X in Lw])
    M = np.array([np.linalg.inv(I + X) for X in Lw]) - 0.5 * I
    sv = np.array([np.linalg.norm(X, 2) for X in M])
    # a valid bound everywhere (Perron scaling), optimised where it is largest
    mu = np.array([_sigma_scaled(X, _perron_logd(X)) for X in M])
    mu = np.minimum(mu, sv)
    for k in np.argsort(mu)[-30:]:
        mu[k] = min(mu[k], _mu_upper(M[k])[0])
    jw = int(np.argmax(mu))
    a_mu = 1.0 / mu[jw]
    a_un = 1.0 / np.max(sv)
    s = float(np.min(rd))
    return dict(return_difference_min=s, return_difference_w_rad_s=float(w[np.argmin(rd)]),
                return_difference_gain=[1 / (1 + s), (1 / (1 - s)) if s < 1 else math.inf],
                return_difference_phase_deg=math.degrees(2 * math.asin(min(1.0, s / 2))),
                disk_margin_unstructured=float(a_un),
                disk_margin_multiloop=float(a_mu), disk_margin_multiloop_w_rad_s=float(w[jw]),
                disk_gain_margin_multiloop=list(_disk_gain(a_mu)),
                disk_phase_margin_deg_multiloop=_disk_phase(a_mu))


def loop_margins(plant, ctrl, omega=None) -> dict:
    """Per-channel (loop at a time) and multivariable margins at the plant input.

    Returns
    -------
    dict
        ``channels``: {input name: :func:`siso_margins`}, ``mimo``: :func:`mimo_margins`.
    """
    ch = {PLANT_INPUTS[i]: siso_margins(loop_channel(plant, ctrl, i), omega) for i in range(4)}
    return dict(channels=ch, mimo=mimo_margins(loop_at_plant_input(plant, ctrl), omega))


# ------------------------------------------------------------------------------------------
# delay margin

def delay_margin_continuous(Lsys, omega=None) -> dict:
    """Delay margin of a uniform pure delay in all plant-input channels (continuous L).

    With the delay, the characteristic equation is det(I + exp(-s tau) L(s)) = 0; a root on the
    imaginary axis s = jw needs an eigenvalue lambda(jw) of L(jw) with |lambda| = 1 and
    w tau = arg(lambda) + pi (mod 2 pi).  The moduli of the eigenvalues, sorted, are continuous in
    w; each crossing of 1 is refined by bisection and gives tau = ((arg lambda + pi) mod 2 pi)/w;
    the delay margin is the smallest (the nominal loop must be stable).

    Returns
    -------
    dict
        ``delay_margin_s``, ``frequency_rad_s`` (of the critical crossing, the oscillation that
        appears at the margin), ``crossings`` (list of [w, tau]).
    """
    w = np.logspace(-4, 3, 7000) if omega is None else omega

    def moduli(wv):
        ev = np.linalg.eigvals(freq_response(Lsys, np.atleast_1d(wv)))
        idx = np.argsort(np.abs(ev), axis=1)
        return np.take_along_axis(np.abs(ev), idx, 1), np.take_along_axis(ev, idx, 1)

    mods, _ = moduli(w)
    best, crossings = (math.inf, None), []
    for j in range(mods.shape[1]):
        for k, wk in _crossings(w, mods[:, j] - 1.0):
            wk = _refine(lambda v: moduli(v)[0][0, j] - 1.0, w[k], w[k + 1], wk)
            lam = moduli(wk)[1][0, j]
            tau = (math.atan2(lam.imag, lam.real) + math.pi) % (2 * math.pi) / wk
            crossings.append([wk, tau])
            if tau < best[0]:
                best = (tau, wk)
    return dict(delay_margin_s=best[0], frequency_rad_s=best[1], crossings=crossings)


def pade_delay(tau: float, order: int = 6, n_inputs: int = 4):
    """Pade approximant of exp(-s tau) I (n_inputs channels) as a continuous StateSpace."""
    import control
    num, den = control.pade(tau, order)
    one = control.tf2ss(control.tf(num, den))
    blocks = [one] * n_inputs
    A = _blkdiag([b.A for b in blocks])
    B = _blkdiag([b.B for b in blocks])
    C = _blkdiag([b.C for b in blocks])
    D = _blkdiag([b.D for b in blocks])
    states = [f"pade{i}_{k}" for i in range(n_inputs) for k in range(one.A.shape[0])]
    return _ss(A, B, C, D, 0, states, [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS, "pade")


def _blkdiag(mats):
    from scipy.linalg import block_diag
    return block_diag(*mats)


def plant_discrete_delayed(plant, h: float, tau: float):
    """The ZOH-sampled plant with a pure input delay tau >= 0 (any, not only whole periods).

    With tau = (d + e) h, 0 <= e < 1, the input applied on [t_k, t_k + e h) is u_{k-d-1} and on
    [t_k + e h, t_{k+1}) it is u_{k-d}:  x_{k+1} = Phi x_k + G1 u_{k-d-1} + G0 u_{k-d},
    Phi = exp(A h), G0 = int_0^{(1-e) h} exp(A s) ds B, G1 = exp(A (1-e) h) int_0^{e h} exp(A s)
    ds B.  State: [x_k, u_{k-1}, ..., u_{k-d-1}] (4 (d + 1) extra states).

    Returns
    -------
    control.StateSpace
        dt = h, inputs :data:`PLANT_INPUTS` (the controller's command at t_k), outputs
        :data:`MEAS_NAMES`.
    """
    from scipy.linalg import expm
    A, B, C = plant.A, plant.B, plant.C
    n, m = B.shape
    d = int(math.floor(tau / h + 1e-9))
    e = max(0.0, tau / h - d)
    if e < 1e-9:
        e = 0.0

    def phi_gamma(t):
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A * t, B * t
        X = expm(M)
        return X[:n, :n], X[:n, n:]

    Phi, _ = phi_gamma(h)
    P1, G0 = phi_gamma((1.0 - e) * h)
    _, S1 = phi_gamma(e * h)
    G1 = P1 @ S1
    nb = d + 1                                              # blocks u_{k-1} .. u_{k-d-1}
    N = n + m * nb
    Ad = np.zeros((N, N))
    Bd = np.zeros((N, m))
    Ad[:n, :n] = Phi
    Ad[:n, n + m * (nb - 1):] += G1                         # u_{k-d-1}
    if d == 0:
        Bd[:n] += G0
    else:
        Ad[:n, n + m * (d - 1):n + m * d] += G0              # u_{k-d}
    Bd[n:n + m] = np.eye(m)                                 # new u_{k-1} <- u_k
    if nb > 1:
        Ad[n + m:, n:n + m * (nb - 1)] = np.eye(m * (nb - 1))
    Cd = np.zeros((C.shape[0], N))
    Cd[:, :n] = C
    states = list(plant.state_labels) + [f"uprev{k + 1}_{s}" for k in range(nb)
                                         for s in PLANT_INPUTS]
    return _ss(Ad, Bd, Cd, np.zeros((C.shape[0], m)), h, states, PLANT_INPUTS, MEAS_NAMES,
               "plant_d_delayed")


def _rho_delayed(plant, ctrl_d, h, tau) -> float:
    return spectral_abscissa(closed_loop(plant_discrete_delayed(plant, h, tau), ctrl_d))


def delay_margin(plant, ctrl, ctrl_d=None, h: float | None = None, pade_order: int = 6,
                 verify: bool = True) -> dict:
    """Delay margin: continuous eigen-loci, Pade confirmation, sampled-loop margin.

    Parameters
    ----------
    plant : control.StateSpace
        Continuous plant.
    ctrl : control.StateSpace
        Continuous controller.
    ctrl_d : control.StateSpace, optional
        Discrete controller at period ``h``; with it the sampled loop's margin is computed.
    h : float, optional
        Control period, s.
    pade_order : int
        Order of the Pade check.
    verify : bool
        Check the sampled margin with the exact delayed discrete loop (eigenvalues at the two
        whole-period delays that bracket it).

    Returns
    -------
    dict
        ``continuous_s`` and ``continuous_frequency_rad_s`` (:func:`delay_margin_continuous`),
        ``pade_check`` (closed loop with a Pade delay of 0.98 and 1.02 times the margin), and
        with ``ctrl_d``: ``sampled_s`` (eigen-loci of the sampled loop L(exp(jwh)), whose phase
        a delay of n whole periods shifts by n w h, so n h < sampled_s is stable and the
        first n with n h > sampled_s is not), ``sampled_frequency_rad_s``,
        ``sampled_whole_periods`` (largest stable n) and ``sampled_check`` (spectral radius of
        the exact delayed loop at that n and at n + 1).
    """
    import control
    L = loop_at_plant_input(plant, ctrl)
    dc = delay_margin_continuous(L)
    out = dict(continuous_s=dc["delay_margin_s"], continuous_frequency_rad_s=dc["frequency_rad_s"],
               continuous_crossings=dc["crossings"])
    tc = dc["delay_margin_s"]
    if math.isfinite(tc):
        chk = {}
        for f in (0.98, 1.02):
            K = control.series(ctrl, _rename_inputs_c(pade_delay(f * tc, pade_order)))
            chk[f] = spectral_abscissa(control.feedback(plant, K, sign=1))
        out["pade_check"] = dict(order=pade_order, abscissa_at_0_98=chk[0.98],
                                 abscissa_at_1_02=chk[1.02],
                                 confirms=bool(chk[0.98] < 0 < chk[1.02]))
    if ctrl_d is not None and h:
        Pd = discretize_plant(plant, h)
        Ld = loop_at_plant_input(Pd, ctrl_d)
        dd = delay_margin_continuous(Ld, np.logspace(-4, math.log10(0.999 * math.pi / h), 7000))
        ts = dd["delay_margin_s"]
        n = int(math.ceil(ts / h - 1e-9)) - 1 if math.isfinite(ts) else None
        out.update(sampled_s=ts, sampled_frequency_rad_s=dd["frequency_rad_s"],
                   sampled_whole_periods=n)
        if verify and n is not None:
            r0 = _rho_delayed(plant, ctrl_d, h, n * h)
            r1 = _rho_delayed(plant, ctrl_d, h, (n + 1) * h)
            out["sampled_check"] = dict(periods=[n, n + 1], spectral_radius_minus_1=[r0, r1],
                                        confirms=bool(r0 < 0 <= r1))
    return out


def _rename_inputs_c(sys):
    return _ss(sys.A, sys.B, sys.C, sys.D, sys.dt, sys.state_labels, PLANT_INPUTS,
               [f"plant_{s}" for s in PLANT_INPUTS], sys.name)


# ------------------------------------------------------------------------------------------
# K1 gain margin

def k1_gain_margin(scenario, eq: Equilibrium, plant, estimate="scenario", k_max: float = 100.0,
                   lin0: ControllerLinearisation | None = None,
                   lin1: ControllerLinearisation | None = None) -> dict:
    """The factor by which K1 may grow (and shrink) before the loop loses stability.

    (For the robust variant the image gain scaled is k_img; see :func:`frozen_config`.)

    The closed-loop matrix is affine in K1 (the image term R A1^T K1 Dy of eq. 31 is linear in
    K1 and Dy = 0 at the equilibrium), so A_cl(k) = A_cl(0) + k (A_cl(1) - A_cl(0)) exactly;
    the boundary k* solves max Re eig = 0 (continuous) / max |eig| = 1 (sampled loop), found by a
    log-spaced scan and bisection.

    Parameters
    ----------
    scenario, eq, plant : as for :func:`analyse`
    estimate : see :func:`estimate_theta`
    k_max : float
        Largest factor searched.
    lin0, lin1 : ControllerLinearisation, optional
        Linearisations at K1 = 0 and at the nominal K1 (computed if not given).

    Returns
    -------
    dict
        ``continuous`` and ``sampled``: {``upper`` (factor, inf if none below k_max),
        ``lower`` (factor < 1 below which it is unstable; 0 if stable down to K1 -> 0),
        ``frequency_rad_s`` of the critical mode at ``upper`` (0 for a real one)}.
    """
    from scipy.optimize import brentq
    lin0 = lin0 or linearize_controller(scenario, eq, estimate, k1_scale=0.0)
    lin1 = lin1 or linearize_controller(scenario, eq, estimate, k1_scale=1.0)
    out = {}
    h = scenario.period_s
    for key, P, K0, K1s in (("continuous", plant, lin0.continuous, lin1.continuous),
                            ("sampled", discretize_plant(plant, h), lin0.discrete,
                             lin1.discrete)):
        if K0 is None:
            continue
        A0 = closed_loop(P, K0).A
        dA = closed_loop(P, K1s).A - A0
        disc = bool(P.dt)

        def ab(k):
            lam = np.linalg.eigvals(A0 + k * dA)
            return float(np.max(np.abs(lam)) - 1.0) if disc else float(np.max(lam.real))

        up = math.inf
        ks = np.concatenate([np.linspace(1.0, 2.0, 41)[1:], np.logspace(math.log10(2.0),
                                                                      math.log10(k_max), 60)[1:]])
        prev = (1.0, ab(1.0))
        for k in ks:
            a = ab(k)
            if a >= 0 > prev[1]:
                up = brentq(ab, prev[0], k, xtol=1e-10)
                break
            prev = (k, a)
        lo = 0.0
        kl = np.logspace(0, -4, 80)[1:]
        prev = (1.0, ab(1.0))
        for k in kl:
            a = ab(k)
            if a >= 0 > prev[1]:
                lo = brentq(ab, k, prev[0], xtol=1e-12)
                break
            prev = (k, a)
        freq = None
        if math.isfinite(up):
            lam = np.linalg.eigvals(A0 + up * dA)
            crit = lam[np.argmax(np.abs(lam))] if disc else lam[np.argmax(lam.real)]
            s = np.log(complex(crit)) / h if disc else complex(crit)
            freq = abs(s.imag)
        out[key] = dict(upper=float(up), lower=float(lo), frequency_rad_s=freq)
    return out


# ------------------------------------------------------------------------------------------
# effect of the control period

def period_sweep(scenario, eq: Equilibrium, plant, estimate="scenario",
                 periods=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1)) -> list[dict]:
    """The sampled loop at other control periods (plant ZOH, controller's own discretisation).

    Returns
    -------
    list of dict
        Per period h (s): ``stable``, ``slowest_s`` (continuous equivalent, 1/s),
        ``slowest_time_constant_s``, ``delay_margin_s`` (sampled, eigen-loci) and
        ``k1_gain_margin`` (sampled).
    """
    out = []
    for h in periods:
        lin = linearize_controller(scenario, eq, estimate, dt=h)
        lin0 = linearize_controller(scenario, eq, estimate, k1_scale=0.0, dt=h)
        Pd = discretize_plant(plant, h)
        mo = modes(closed_loop(Pd, lin.discrete))
        row = dict(period_s=h, stable=all(m["stable"] for m in mo), slowest_s=mo[0]["s"],
                   slowest_time_constant_s=mo[0]["time_constant_s"])
        if row["stable"]:
            Ld = loop_at_plant_input(Pd, lin.discrete)
            dd = delay_margin_continuous(Ld, np.logspace(-4, math.log10(0.999 * math.pi / h),
                                                         5000))
            row["delay_margin_s"] = dd["delay_margin_s"]
            sc_h = dataclasses.replace(scenario, period_s=h)
            row["k1_gain_margin"] = k1_gain_margin(sc_h, eq, plant, estimate, lin0=lin0,
                                                   lin1=lin)["sampled"]["upper"]
        else:
            row["delay_margin_s"] = 0.0
            row["k1_gain_margin"] = None
        out.append(row)
    return out


# ------------------------------------------------------------------------------------------
# the whole analysis

#: Configurations PAPER-NOTES.md reports on ("Warnings worth checking honestly"): (label,
#: estimate, K1 factor, what the prototype saw in the nonlinear loop).
PAPER_NOTES_CONFIGS = (
    ("true parameters, paper gains", "true", 1.0, "converged slowly (0.29 px at 60 s)"),
    ("true parameters, K1 x 1.15", "true", 1.15, "oscillated"),
    ("true parameters, K1 x 1.3", "true", 1.3, "diverged"),
    ("estimates uniformly 30 % low", 0.7, 1.0, "converged (~1.2 px at 60 s)"),
    ("estimates uniformly 30 % high", 1.3, 1.0, "diverged"),
)
#: Damping ratio below which a stable oscillatory mode is reported as "oscillates".
OSCILLATION_ZETA = 0.02


def verdict(mode: dict) -> str:
    """"diverges" | "oscillates" (stable, zeta < OSCILLATION_ZETA) | "converges" for the
    slowest mode of a closed loop (see :func:`modes`)."""
    if not mode["stable"]:
        return "diverges"
    if mode["period_s"] is not None and mode["zeta"] < OSCILLATION_ZETA:
        return "oscillates"
    return "converges"


@dataclass
class StabilityReport:
    """Everything :func:`analyse` computes (python-control objects and numbers).

    Attributes
    ----------
    scenario : helivs.scenario.Scenario
    estimate : the theta-hat choice (see :func:`estimate_theta`)
    equilibrium : Equilibrium
    plant, plant13, plant_analytic : control.StateSpace
        12-state FMU model, 13-state (quaternion) FMU model, analytic Euler model.
    plant_sampled : control.StateSpace
        ZOH at the scenario period.
    controller : ControllerLinearisation
        ``.continuous`` and ``.discrete`` StateSpace.
    controller_k1_zero : ControllerLinearisation
        The same with K1 = 0 (the K1 margin and locus use A(k) = A(0) + k (A(1) - A(0))).
    closed_loop, closed_loop_sampled : control.StateSpace
        From :func:`closed_loop`; inputs are disturbances at the plant input.
    loop, loop_sampled : control.StateSpace
        L = -K P broken at the plant input.
    modes, modes_sampled : list of dict
        :func:`modes` of the closed loops (slowest first).
    margins, margins_sampled : dict
        :func:`loop_margins`.
    delay : dict
        :func:`delay_margin`.
    k1 : dict
        :func:`k1_gain_margin`.
    plant_check : dict
        FMU vs analytic agreement (:func:`compare_plants`) and the chart check.
    paper_notes : list of dict
        The PAPER-NOTES configurations and what the linear analysis says about each.
    periods : list of dict
        :func:`period_sweep` (effect of the control period).
    timings_s : dict
        Wall time of each part of the analysis, s.
    cross_check : dict
        Filled by :func:`nonlinear_cross_check` (empty until then).
    """

    scenario: object
    estimate: object
    equilibrium: Equilibrium
    plant: object
    plant13: object
    plant_analytic: object
    plant_sampled: object
    controller: ControllerLinearisation
    controller_k1_zero: ControllerLinearisation
    closed_loop: object
    closed_loop_sampled: object
    loop: object
    loop_sampled: object
    modes: list
    modes_sampled: list
    margins: dict
    margins_sampled: dict
    delay: dict
    k1: dict
    plant_check: dict
    paper_notes: list
    periods: list
    timings_s: dict
    cross_check: dict = field(default_factory=dict)

    @property
    def stable(self) -> bool:
        """Continuous and sampled closed loops both asymptotically stable."""
        return all(m["stable"] for m in self.modes) and all(m["stable"] for m in
                                                            self.modes_sampled)

    @property
    def slowest(self) -> dict:
        """Slowest mode of the sampled loop (the implemented one), see :func:`modes`."""
        return self.modes_sampled[0]

    def to_json(self) -> dict:
        """The JSON document of ``helivs stability --json`` (see docs/stability.md)."""
        return _report_json(self)


def _estimate_label(est) -> str:
    return est if isinstance(est, str) else (f"{float(est):g} x true" if np.ndim(est) == 0
                                             else "array")


def analyse(scenario, estimate="scenario", fmu_path=None, verify_delay: bool = True,
            paper_notes: bool = True,
            periods=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1)) -> StabilityReport:
    """Run the linear analysis of ``scenario`` (everything but the nonlinear cross-checks).

    Parameters
    ----------
    scenario : helivs.scenario.Scenario or str
        A Scenario or a scenario name / TOML path.
    estimate : see :func:`estimate_theta`
    fmu_path : path, optional
    verify_delay : bool
        Confirm the sampled delay margin with the exact delayed loop (two eigenvalue problems
        of ~4 margin/period states: a few seconds).
    paper_notes : bool
        Evaluate :data:`PAPER_NOTES_CONFIGS`.
    periods : sequence of float or None
        Control periods (s) of :func:`period_sweep` (the scenario's is added); None skips it.

    Returns
    -------
    StabilityReport
    """
    if isinstance(scenario, (str, Path)):
        from helivs.scenario import load_scenario
        scenario = load_scenario(scenario)
    tm = {}
    t0 = time.perf_counter()
    eq = find_equilibrium(scenario, fmu_path)
    P, P13 = linearize_plant(scenario, eq, fmu_path, full=True)
    Pa = analytic_plant(scenario.plant_params, eq)
    chk = compare_plants(P, Pa)
    ev12 = np.linalg.eigvals(P.A)
    ev13 = np.linalg.eigvals(P13.A)
    chk["norm_mode_eigenvalue"] = float(np.min(np.abs(ev13)))
    chk["eig13_minus_eig12_max"] = float(np.max(np.sort(np.abs(ev13))[1:] - np.sort(np.abs(ev12))))
    tm["plant"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    h = scenario.period_s
    lin = linearize_controller(scenario, eq, estimate)
    lin0 = linearize_controller(scenario, eq, estimate, k1_scale=0.0)
    eq.residuals.update({k: v for k, v in lin.residuals.items()})
    tm["controller"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    Pd = discretize_plant(P, h)
    cl = closed_loop(P, lin.continuous)
    cld = closed_loop(Pd, lin.discrete)
    L = loop_at_plant_input(P, lin.continuous)
    Ld = loop_at_plant_input(Pd, lin.discrete)
    mc, md = modes(cl), modes(cld)
    mar = loop_margins(P, lin.continuous)
    mard = loop_margins(Pd, lin.discrete)
    tm["loop_and_margins"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    dly = delay_margin(P, lin.continuous, lin.discrete, h, verify=verify_delay)
    tm["delay_margin"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    k1 = k1_gain_margin(scenario, eq, P, estimate, lin0=lin0, lin1=lin)
    tm["k1_margin"] = time.perf_counter() - t0
    notes = []
    if paper_notes:
        t0 = time.perf_counter()
        for label, est, k1f, seen in PAPER_NOTES_CONFIGS:
            li = linearize_controller(scenario, eq, est, k1_scale=k1f)
            mo = modes(closed_loop(Pd, li.discrete))[0]
            notes.append(dict(configuration=label, estimate=_estimate_label(est), k1_factor=k1f,
                              prototype_saw=seen, verdict=verdict(mo), slowest_s=mo["s"],
                              zeta=mo["zeta"], period_s=mo["period_s"],
                              time_constant_s=mo["time_constant_s"]))
        tm["paper_notes"] = time.perf_counter() - t0
    sweep = []
    if periods:
        t0 = time.perf_counter()
        ps = sorted(set([h, *periods]))
        sweep = period_sweep(scenario, eq, P, estimate, ps)
        tm["period_sweep"] = time.perf_counter() - t0
    return StabilityReport(scenario=scenario, estimate=estimate, equilibrium=eq, plant=P,
                           plant13=P13, plant_analytic=Pa, plant_sampled=Pd, controller=lin,
                           controller_k1_zero=lin0, closed_loop=cl, closed_loop_sampled=cld,
                           loop=L, loop_sampled=Ld, modes=mc, modes_sampled=md, margins=mar,
                           margins_sampled=mard, delay=dly, k1=k1, plant_check=chk,
                           paper_notes=notes, periods=sweep, timings_s=tm)


# ------------------------------------------------------------------------------------------
# nonlinear cross-checks (FMU co-simulation, helivs.cosim.run_direct)

#: Default initial perturbation from the equilibrium: NED position m, yaw rad (~8.6 px).
DEFAULT_PERTURBATION = {"x": 0.4, "y": -0.3, "z": 0.2, "psi": 0.02}


def nonlinear_run(report: StabilityReport, duration_s: float = 30.0, k1_scale: float = 1.0,
                  delay_s: float = 0.0, perturbation: dict | None = None, out_dir=None,
                  estimate=None) -> dict:
    """Fly the nonlinear FMU loop from the equilibrium plus a perturbation.

    The controller is the one analysed (theta-hat frozen at the report's estimate, K1 x
    ``k1_scale``); ``delay_s`` is the scenario's input delay (whole periods, helivs.cosim).

    Parameters
    ----------
    report : StabilityReport
    duration_s : float
        Simulated time, s.
    k1_scale : float
    delay_s : float
        Input delay, s (rounded to whole control periods by the co-simulation).
    perturbation : dict, optional
        Offsets of the initial state: keys x, y, z (m), vx, vy, vz (m/s), phi, theta, psi
        (rad), p, q, r (rad/s).  Default :data:`DEFAULT_PERTURBATION`.
    out_dir : path, optional
        Where run_direct writes; default a temporary folder (removed).
    estimate : optional
        theta-hat of the run (:func:`estimate_theta`); default the report's.

    Returns
    -------
    dict
        ``summary`` (run_direct's), ``t`` (n,), ``dev`` (n, 14) deviation of the closed-loop
        state (plant states with att = Euler angles - equilibrium, first order equal; u - u*,
        u' from central differences of the applied thrust, valid without delay), ``pixel_err``
        (n, 2) px, ``image_error_px`` (n,).
    """
    import tempfile
    import shutil
    from helivs.cosim import run_direct
    sc, eq = report.scenario, report.equilibrium
    pert = dict(DEFAULT_PERTURBATION if perturbation is None else perturbation)
    names = {"x": "x0", "y": "y0", "z": "z0", "vx": "vx0", "vy": "vy0", "vz": "vz0",
             "phi": "phi0", "theta": "theta0", "psi": "psi0", "p": "p0", "q": "q0", "r": "r0"}
    base = {"x0": eq.x13[0], "y0": eq.x13[1], "z0": eq.x13[2], "vx0": 0.0, "vy0": 0.0,
            "vz0": 0.0, "phi0": eq.euler[0], "theta0": eq.euler[1], "psi0": eq.euler[2],
            "p0": 0.0, "q0": 0.0, "r0": 0.0}
    for k, v in pert.items():
        if k not in names:
            raise ValueError(f"unknown perturbation {k!r}; known: {sorted(names)}")
        base[names[k]] += float(v)
    pp = dict(sc.plant_params)
    pp.update(base)
    cfg = frozen_config(sc, report.estimate if estimate is None else estimate, k1_scale)
    run_sc = dataclasses.replace(sc, plant_params=pp, controller_cfg=cfg, duration_s=duration_s,
                                 input_delay_s=delay_s)
    tmp = None
    if out_dir is None:
        tmp = out_dir = tempfile.mkdtemp(prefix="helivs_stability_")
    try:
        summary = run_direct(run_sc, out_dir)
        tr = np.genfromtxt(Path(out_dir) / "trajectory.csv", delimiter=",", names=True)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    tr = np.atleast_1d(tr)
    ok = np.isfinite(tr["u"])
    tr = tr[ok]
    h = sc.period_s
    dev = np.column_stack([tr["x"] - eq.x13[0], tr["y"] - eq.x13[1], tr["z"] - eq.x13[2],
                           tr["vx"], tr["vy"], tr["vz"], tr["phi"] - eq.euler[0],
                           tr["theta"] - eq.euler[1], tr["psi"] - eq.euler[2], tr["p"],
                           tr["q"], tr["r"], tr["u"] - eq.u[0],
                           np.gradient(tr["u"], h) if len(tr) > 2 else np.zeros(len(tr))])
    perr = np.column_stack([tr["img_u"] - eq.pixel[0], tr["img_v"] - eq.pixel[1]])
    return dict(summary=summary, t=tr["t"], dev=dev, pixel_err=perr,
                image_error_px=np.hypot(perr[:, 0], perr[:, 1]), k1_scale=k1_scale,
                delay_s=summary.get("input_delay_s", delay_s), perturbation=pert)


def modal_decay(report: StabilityReport, run: dict, t_start: float = 3.0) -> dict:
    """Decay rate of the slowest mode measured in a nonlinear run, vs the prediction.

    The modal coordinate eta = w^H dev (w: left eigenvector of the sampled closed loop's slowest
    mode) evolves as exp(s t) in the linear model whatever the other modes do, so the slope of
    log|eta(t)| over [t_start, end] measures Re s and the slope of its phase Im s.  Only valid
    for a run without input delay and with the report's K1 (``run["k1_scale"]``).

    Returns
    -------
    dict
        ``predicted_rate_1_s`` (Re s), ``measured_rate_1_s``, ``predicted_frequency_rad_s``,
        ``measured_frequency_rad_s``, ``rel_error`` |measured - predicted| / |predicted|, and
        ``linear_vs_nonlinear_px`` (max over the run of |pixel error of the nonlinear run -
        that of the linear sampled loop from the same initial state|) with the
        ``initial_image_error_px``.
    """
    sc, eq = report.scenario, report.equilibrium
    if run["delay_s"]:
        raise ValueError("modal_decay needs a run without input delay")
    if run["k1_scale"] == 1.0:
        cl = report.closed_loop_sampled
    else:
        lin = linearize_controller(sc, eq, report.estimate, k1_scale=run["k1_scale"])
        cl = closed_loop(report.plant_sampled, lin.discrete)
    lam, V = np.linalg.eig(cl.A)
    W = np.linalg.inv(V)
    s = np.log(lam.astype(complex)) / sc.period_s
    i = int(np.argmax(s.real))
    t, dev = run["t"][1:-1], run["dev"][1:-1]
    eta = dev @ W[i]
    m = t >= t_start
    rate = float(np.polyfit(t[m], np.log(np.abs(eta[m])), 1)[0])
    freq = float(abs(np.polyfit(t[m], np.unwrap(np.angle(eta[m])), 1)[0]))
    # the linear sampled loop from the same initial state (controller at its equilibrium)
    x = np.zeros(cl.A.shape[0])
    x[:12] = run["dev"][0, :12]
    ylin = np.empty((len(run["t"]), 2))
    for k in range(len(run["t"])):
        ylin[k] = cl.C[12:14] @ x
        x = cl.A @ x
    diff = float(np.max(np.abs(ylin - run["pixel_err"])))
    return dict(predicted_rate_1_s=float(s[i].real), measured_rate_1_s=rate,
                predicted_frequency_rad_s=float(abs(s[i].imag)), measured_frequency_rad_s=freq,
                rel_error=abs(rate - s[i].real) / abs(s[i].real),
                linear_vs_nonlinear_px=diff,
                initial_image_error_px=float(run["image_error_px"][0]), t_start_s=t_start)


def convergence(run: dict, window_s: float = 5.0) -> dict:
    """Did a nonlinear run converge?  Compares the image error in the first and last windows.

    Returns
    -------
    dict
        ``first_max_px`` (max |Dy| over the first ``window_s``), ``last_max_px`` (over the last),
        ``diverged`` / ``reason`` (run_direct's), ``verdict``: "converges" (not diverged and
        last < first / 2), "diverges" (diverged or last > first) or "inconclusive".
    """
    t, e = run["t"], run["image_error_px"]
    first = float(np.nanmax(e[t <= t[0] + window_s]))
    last = float(np.nanmax(e[t >= t[-1] - window_s]))
    dv = bool(run["summary"]["diverged"])
    if not dv and last < 0.5 * first:
        v = "converges"
    elif dv or last > first:
        v = "diverges"
    else:
        v = "inconclusive"
    return dict(first_max_px=first, last_max_px=last, diverged=dv,
                reason=run["summary"]["reason"], sim_time_s=float(t[-1]), verdict=v)


def predicted_with_delay(report: StabilityReport, delay_s: float, pade_order: int = 6) -> dict:
    """Slowest (or most unstable) mode of the continuous loop with a Pade input delay."""
    import control
    K = control.series(report.controller.continuous,
                       _rename_inputs_c(pade_delay(delay_s, pade_order)))
    mo = modes(control.feedback(report.plant, K, sign=1))[0]
    return dict(s=mo["s"], stable=mo["stable"], verdict=verdict(mo))


def nonlinear_cross_check(report: StabilityReport, duration_s: float = 30.0,
                          delay_factors=(0.7, 1.5), k1_factors=(0.9, 1.1),
                          decay_k1=(1.0,), out_dir=None) -> dict:
    """The nonlinear cross-checks of the issue, in the FMU co-simulation.

    1. ``decay``: from :data:`DEFAULT_PERTURBATION`, the slowest mode decays at the predicted
       rate (:func:`modal_decay`; for each K1 factor in ``decay_k1``).
    2. ``delay``: input delays of ``delay_factors`` x the sampled delay margin (rounded to whole
       periods): converge below, not above (:func:`convergence`).
    3. ``k1``: K1 x ``k1_factors`` x the K1 gain margin: converge below, not above.

    Returns
    -------
    dict
        ``decay`` (list), ``delay`` (list), ``k1`` (list), each entry with the predicted and the
        nonlinear outcome and ``agrees``; ``all_agree``; ``wall_time_s``.
    """
    t0 = time.perf_counter()
    out = dict(duration_s=duration_s, perturbation=dict(DEFAULT_PERTURBATION), decay=[],
               delay=[], k1=[])
    sub = (lambda name: None) if out_dir is None else (lambda name: Path(out_dir) / name)
    for kf in decay_k1:
        run = nonlinear_run(report, duration_s, k1_scale=kf, out_dir=sub(f"decay_k1x{kf:g}"))
        md = modal_decay(report, run)
        md["agrees"] = bool(abs(md["measured_rate_1_s"] - md["predicted_rate_1_s"])
                            <= 0.05 * abs(md["predicted_rate_1_s"]) + 0.002)
        out["decay"].append(dict(k1_factor=kf, **md))
    h = report.scenario.period_s
    dm = report.delay.get("sampled_s", report.delay["continuous_s"])
    for f in delay_factors:
        n = int(round(f * dm / h))
        run = nonlinear_run(report, duration_s, delay_s=n * h, out_dir=sub(f"delay_x{f:g}"))
        c = convergence(run)
        pred = "converges" if n * h < dm else "diverges"
        out["delay"].append(dict(factor=f, delay_s=n * h, periods=n, predicted=pred,
                                 predicted_mode_pade=_jsonable(predicted_with_delay(report,
                                                                                    n * h)),
                                 nonlinear=c, agrees=c["verdict"] == pred))
    km = report.k1["sampled"]["upper"]
    for f in k1_factors:
        if not math.isfinite(km):
            break
        run = nonlinear_run(report, duration_s, k1_scale=f * km, out_dir=sub(f"k1_x{f:g}"))
        c = convergence(run)
        pred = "converges" if f < 1 else "diverges"
        lin = linearize_controller(report.scenario, report.equilibrium, report.estimate,
                                   k1_scale=f * km)
        mo = modes(closed_loop(report.plant_sampled, lin.discrete))[0]
        out["k1"].append(dict(factor=f, k1_scale=f * km, predicted=pred,
                              predicted_mode=_jsonable(dict(s=mo["s"], verdict=verdict(mo))),
                              nonlinear=c, agrees=c["verdict"] == pred))
    out["all_agree"] = all(e["agrees"] for k in ("decay", "delay", "k1") for e in out[k])
    out["wall_time_s"] = time.perf_counter() - t0
    report.cross_check = out
    return out


# ------------------------------------------------------------------------------------------
# JSON, plots, command line

def _jsonable(x):
    """Recursively: complex -> [re, im], numpy -> python, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (complex, np.complexfloating)):
        return [_jsonable(float(x.real)), _jsonable(float(x.imag))]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _mode_row(m: dict) -> dict:
    return dict(s=m["s"], eig=m["eig"], wn_rad_s=m["wn_rad_s"], zeta=m["zeta"],
                time_constant_s=m["time_constant_s"], period_s=m["period_s"])


def _report_json(r: StabilityReport) -> dict:
    sl_c, sl_d = r.modes[0], r.modes_sampled[0]
    doc = {
        "scenario": r.scenario.name,
        "source": r.scenario.source,
        "controller_variant": r.scenario.controller_cfg.variant,
        "analysed_as": r.controller.cfg.variant,
        "estimate": _estimate_label(r.estimate),
        "period_s": r.scenario.period_s,
        "equilibrium": r.equilibrium.to_dict(),
        "eigenvalues": [[m["s"].real, m["s"].imag] for m in r.modes],
        "eigenvalues_sampled_z": [[m["eig"].real, m["eig"].imag] for m in r.modes_sampled],
        "eigenvalues_sampled_s": [[m["s"].real, m["s"].imag] for m in r.modes_sampled],
        "stable": r.stable,
        "stable_continuous": all(m["stable"] for m in r.modes),
        "stable_sampled": all(m["stable"] for m in r.modes_sampled),
        "slowest_time_constant_s": sl_d["time_constant_s"],
        "slowest_time_constant_continuous_s": sl_c["time_constant_s"],
        "slowest_mode": _mode_row(sl_d),
        "modes_continuous": [_mode_row(m) for m in r.modes],
        "modes_sampled": [_mode_row(m) for m in r.modes_sampled],
        "delay_margin_s": r.delay.get("sampled_s", r.delay["continuous_s"]),
        "delay_margin": {k: v for k, v in r.delay.items() if k != "continuous_crossings"},
        "k1_gain_margin": r.k1["sampled"]["upper"],
        "k1_gain_margin_detail": r.k1,
        "margins_continuous": r.margins,
        "margins_sampled": r.margins_sampled,
        "plant_cross_check": r.plant_check,
        "paper_notes": r.paper_notes,
        "period_sweep": r.periods,
        "cross_check": r.cross_check or {"ran": False},
        "timings_s": r.timings_s,
        "states": {"plant": list(r.plant.state_labels),
                   "controller": list(r.controller.state_names)},
    }
    return _jsonable(doc)


def write_plots(report: StabilityReport, out_dir) -> list[Path]:
    """PNG figures: eigenvalue maps, K1 root locus, singular values and per-channel Bode of L.

    Returns
    -------
    list of Path
        ``eigenvalues.png`` (s-plane: continuous and sampled-equivalent closed-loop eigenvalues,
        full and zoomed; z-plane with the unit circle), ``k1_locus.png`` (closed-loop eigenvalues
        as K1 grows to 1.5 x its margin), ``singular_values.png`` (sigma of L, S and T,
        continuous and sampled) and ``bode_channels.png`` (loop-at-a-time L_i, with the margins).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    sc = report.scenario
    sc_c = np.array([m["s"] for m in report.modes])
    sc_d = np.array([m["s"] for m in report.modes_sampled])
    zd = np.array([m["eig"] for m in report.modes_sampled])

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.8))
    for a, lim in ((ax[0], None), (ax[1], 0.5)):
        a.axvline(0, color="k", lw=0.8)
        a.axhline(0, color="k", lw=0.5)
        a.plot(sc_c.real, sc_c.imag, "o", mfc="none", ms=8, label="continuous")
        a.plot(sc_d.real, sc_d.imag, "x", ms=7, label=f"sampled, ln(z)/h (h = {sc.period_s} s)")
        a.set_xlabel("Re s (1/s)")
        a.set_ylabel("Im s (rad/s)")
        a.grid(alpha=0.3)
        if lim:
            a.set_xlim(-lim, 0.1)
            a.set_ylim(-2.0, 2.0)
            a.set_title("zoom: slow modes")
        else:
            a.set_title(f"closed-loop eigenvalues ({sc.name}, estimate "
                        f"{_estimate_label(report.estimate)})")
        a.legend(fontsize=8)
    th = np.linspace(0, 2 * np.pi, 400)
    ax[2].plot(np.cos(th), np.sin(th), "k", lw=0.8)
    ax[2].plot(zd.real, zd.imag, "x")
    ax[2].set_xlim(0.98, 1.002)
    ax[2].set_ylim(-0.01, 0.01)
    ax[2].set_title("z-plane (near z = 1)")
    ax[2].set_xlabel("Re z")
    ax[2].set_ylabel("Im z")
    ax[2].grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "eigenvalues.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    km = report.k1["continuous"]["upper"]
    kmax = 1.5 * km if math.isfinite(km) else 3.0
    A0 = closed_loop(report.plant, report.controller_k1_zero.continuous).A
    dA = report.closed_loop.A - A0
    ks = np.linspace(0.05, kmax, 120)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    pts = np.array([np.linalg.eigvals(A0 + k * dA) for k in ks])
    for j in range(pts.shape[1]):
        sca = ax.scatter(pts[:, j].real, pts[:, j].imag, c=ks, s=6, cmap="viridis")
    ax.plot(sc_c.real, sc_c.imag, "ro", mfc="none", ms=9, label="K1 x 1 (nominal)")
    if math.isfinite(km):
        lm = np.linalg.eigvals(A0 + km * dA)
        ax.plot(lm.real, lm.imag, "k+", ms=10, label=f"K1 x {km:.3f} (margin)")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlim(-1.5, 0.4)
    ax.set_ylim(-2.5, 2.5)
    ax.set_xlabel("Re s (1/s)")
    ax.set_ylabel("Im s (rad/s)")
    ax.set_title("closed-loop eigenvalues vs K1 factor")
    fig.colorbar(sca, label="K1 factor")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "k1_locus.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    for a, Ls, title in ((ax[0], report.loop, "continuous"),
                         (ax[1], report.loop_sampled, f"sampled (h = {sc.period_s} s)")):
        w = default_omega(Ls.dt, 800)
        Lw = freq_response(Ls, w)
        I = np.eye(4)
        sv = np.array([np.linalg.svd(X, compute_uv=False) for X in Lw])
        Sw = np.array([np.linalg.svd(np.linalg.inv(I + X), compute_uv=False) for X in Lw])
        Tw = np.array([np.linalg.svd(X @ np.linalg.inv(I + X), compute_uv=False) for X in Lw])
        a.loglog(w, sv, "C0", lw=1)
        a.loglog(w, Sw[:, 0], "C3", lw=1.5, label="sigma_max(S)")
        a.loglog(w, Tw[:, 0], "C2", lw=1.5, label="sigma_max(T)")
        a.plot([], [], "C0", label="sigma_i(L)")
        a.axhline(1, color="k", lw=0.6)
        a.set_xlabel("w (rad/s)")
        a.set_title(f"L = -K P at the plant input, {title}")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    ax[0].set_ylabel("singular value")
    fig.tight_layout()
    files.append(out / "singular_values.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(2, 4, figsize=(16, 6.5), sharex=True)
    w = default_omega(None, 800)
    for i, name in enumerate(PLANT_INPUTS):
        Li = freq_response(loop_channel(report.plant, report.controller.continuous, i), w)[:, 0, 0]
        mg = report.margins["channels"][name]
        ax[0, i].loglog(w, np.abs(Li))
        ax[0, i].axhline(1, color="k", lw=0.6)
        ax[0, i].set_title(f"L_{name} (others closed)\nPM {mg['phase_margin_deg']:.1f} deg, "
                           f"GM {mg['gain_margin']:.3g}, disk {mg['disk_margin']:.2f}",
                           fontsize=9)
        ph = np.degrees(np.unwrap(np.angle(Li)))
        ph -= 360.0 * math.ceil(ph[-1] / 360.0)          # high-frequency end in (-360, 0]
        ax[1, i].semilogx(w, ph)
        ax[1, i].set_xlabel("w (rad/s)")
        ax[0, i].grid(alpha=0.3, which="both")
        ax[1, i].grid(alpha=0.3, which="both")
    ax[0, 0].set_ylabel("|L_i|")
    ax[1, 0].set_ylabel("phase (deg)")
    fig.tight_layout()
    files.append(out / "bode_channels.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def _parse_estimate(text: str):
    if text in ("scenario", "true"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("estimate must be 'scenario', 'true' or a factor "
                                         "(e.g. 0.7 = 30 %% low)") from None


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``helivs stability``."""
    import textwrap
    desc = textwrap.fill(
        "Linearised stability analysis of a scenario's visual-servo loop (python-control). "
        "Finds the hover equilibrium (feature at y_d, height and yaw held), linearises the "
        "plant from the FMU's Model Exchange interface (checked against an analytic Jacobian) "
        "and the controller with theta-hat frozen, and reports the closed-loop eigenvalues "
        "(continuous and sampled at the scenario period), loop margins at the plant input, the "
        "delay margin and the K1 gain margin.  Then, unless --no-cross-check, flies the "
        "nonlinear FMU loop to check the predictions (slowest-mode decay rate; input delay and "
        "K1 below/above their margins).", 90)
    p = argparse.ArgumentParser(
        prog="helivs stability",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=desc,
        epilog="examples:\n"
               "  helivs stability                         # paper scenario, its estimate\n"
               "  helivs stability paper-true --json s.json --plots figs/\n"
               "  helivs stability paper --estimate 1.3 --no-cross-check\n\n"
               "Exit status: 0 if the sampled closed loop is stable and every cross-check\n"
               "agrees, 1 otherwise, 2 on errors.  See docs/stability.md.")
    p.add_argument("scenario", nargs="?", default="paper",
                   help="scenario TOML file or name in scenarios/ (default: paper)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures to DIR")
    p.add_argument("--estimate", type=_parse_estimate, default="scenario", metavar="EST",
                   help="theta-hat the controller is frozen at: 'scenario' (its initial "
                        "estimate, default), 'true', or a factor on the true parameters "
                        "(e.g. 0.7)")
    p.add_argument("--no-cross-check", action="store_true",
                   help="skip the nonlinear co-simulation checks (about 5 runs)")
    p.add_argument("--cross-check-duration", type=float, default=30.0, metavar="S",
                   help="simulated time of each cross-check run, s (default 30)")
    p.add_argument("--runs-dir", metavar="DIR",
                   help="keep the cross-check runs (trajectory.csv, summary.json) in DIR")
    p.add_argument("--no-verify-delay", action="store_true",
                   help="skip the confirmation of the sampled delay margin by the exact "
                        "delayed loop (saves a few seconds)")
    return p


def _print_summary(r: StabilityReport, file=None) -> None:
    file = sys.stdout if file is None else file
    eq = r.equilibrium
    pr = lambda *a: print(*a, file=file)  # noqa: E731
    pr(f"scenario {r.scenario.name}: {r.scenario.controller_cfg.variant} analysed as "
       f"{r.controller.cfg.variant}, estimate {_estimate_label(r.estimate)}, "
       f"period {r.scenario.period_s} s")
    pr(f"equilibrium: position {np.round(eq.position, 4).tolist()} m, u = {eq.u[0]:.4f} N, "
       f"tau = {np.round(eq.u[1:], 5).tolist()}, depth {eq.depth:.3f} m; residuals "
       f"|f| = {eq.residuals['max_abs_state_derivative']:.1e}, "
       f"|dy| = {eq.residuals['pixel_error_px']:.1e} px")
    pc = r.plant_check
    pr(f"plant: FMU directional derivatives vs analytic Jacobian: max rel. difference "
       f"{pc['max_rel']:.1e}; quaternion norm mode eigenvalue {pc['norm_mode_eigenvalue']:.1e}")
    pr("closed-loop modes (sampled loop, continuous equivalent), slowest first:")
    for m in r.modes_sampled:
        s = m["s"]
        pr(f"  s = {s.real:9.5f} {s.imag:+9.5f}j  zeta {m['zeta']:6.3f}  wn {m['wn_rad_s']:7.4f}"
           f" rad/s  tau {m['time_constant_s']:8.3f} s")
    pr(f"stable: {r.stable}; slowest time constant {r.slowest['time_constant_s']:.3f} s")
    d = r.delay
    pr(f"delay margin: sampled {d.get('sampled_s', float('nan')):.4f} s "
       f"({d.get('sampled_whole_periods')} whole periods), continuous {d['continuous_s']:.4f} s "
       f"at {d['continuous_frequency_rad_s']:.3f} rad/s")
    k = r.k1["sampled"]
    pr(f"K1 gain margin: x {k['upper']:.4f} (lower x {k['lower']:.4g}); critical mode "
       f"{k['frequency_rad_s'] or 0:.3f} rad/s")
    mm = r.margins_sampled["mimo"]
    pr(f"multiloop disk margin {mm['disk_margin_multiloop']:.3f} (gain "
       f"{mm['disk_gain_margin_multiloop'][0]:.3f}..{mm['disk_gain_margin_multiloop'][1]:.3f}, "
       f"phase +-{mm['disk_phase_margin_deg_multiloop']:.1f} deg); min sigma(I+L) "
       f"{mm['return_difference_min']:.3f}")
    for name, c in r.margins_sampled["channels"].items():
        pr(f"  {name:6s} PM {c['phase_margin_deg']:6.1f} deg at {c['crossover_rad_s'] or 0:6.3f}"
           f" rad/s, GM [{c['gain_margin_lower']:.3g}, {c['gain_margin']:.3g}], delay "
           f"{c['delay_margin_s']:.3f} s, disk {c['disk_margin']:.3f}")
    if r.periods:
        pr("effect of the control period (sampled loop):")
        for row in r.periods:
            pr(f"  h = {row['period_s']:6.3f} s: stable {row['stable']!s:5}, slowest "
               f"{row['slowest_s'].real:8.4f} {row['slowest_s'].imag:+.4f}j 1/s, delay margin "
               f"{row['delay_margin_s']:.4f} s, K1 margin x {row['k1_gain_margin'] or 0:.4f}")
    for n in r.paper_notes:
        pr(f"  PAPER-NOTES '{n['configuration']}' (prototype: {n['prototype_saw']}): "
           f"{n['verdict']}, slowest s = {n['slowest_s'].real:.4f} {n['slowest_s'].imag:+.4f}j")
    cc = r.cross_check
    if cc:
        for e in cc["decay"]:
            pr(f"  nonlinear decay (K1 x {e['k1_factor']:g}): measured "
               f"{e['measured_rate_1_s']:.5f} 1/s vs predicted {e['predicted_rate_1_s']:.5f} "
               f"({'agrees' if e['agrees'] else 'DISAGREES'})")
        for key, lab in (("delay", "delay"), ("k1", "K1")):
            for e in cc[key]:
                pr(f"  nonlinear {lab} x {e['factor']:g} of its margin: predicted "
                   f"{e['predicted']}, nonlinear {e['nonlinear']['verdict']} "
                   f"({'agrees' if e['agrees'] else 'DISAGREES'})")


def main(argv: list[str] | None = None) -> int:
    """``helivs stability [SCENARIO] [--json FILE] [--plots DIR] ...`` (see :func:`build_parser`).

    Returns 0 if the sampled loop is stable and every cross-check agrees, 1 otherwise, 2 on
    errors.
    """
    args = build_parser().parse_args(argv)
    try:
        from helivs.scenario import load_scenario
        scenario = load_scenario(args.scenario)
        rep = analyse(scenario, args.estimate, verify_delay=not args.no_verify_delay)
        if not args.no_cross_check:
            if rep.stable:
                nonlinear_cross_check(rep, args.cross_check_duration, out_dir=args.runs_dir)
            else:
                rep.cross_check = {"ran": False, "why": "the linearised loop is unstable: the "
                                   "margins are not defined"}
        files = write_plots(rep, args.plots) if args.plots else []
    except Exception as exc:  # noqa: BLE001 - report and exit 2
        print(f"helivs stability: error: {exc}", file=sys.stderr)
        return 2
    _print_summary(rep)
    doc = rep.to_json()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        print(f"JSON written to {args.json}")
    for f in files:
        print(f"figure {f}")
    ok = rep.stable and rep.cross_check.get("all_agree", True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
