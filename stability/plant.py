"""Plant linearisation: FMU directional derivatives reduced exactly through the quaternion chart
(:func:`linearize_plant`), the hand-derived analytic Jacobian (:func:`analytic_plant`) and their
comparison (:func:`compare_plants`)."""
from __future__ import annotations

import math

import numpy as np

from run_core.scenario import camera_from_params

from .common import (
    FMU_STATES,
    MEAS_NAMES,
    PLANT_INPUTS,
    PLANT_STATES,
    StabilityError,
    _euler_to_R,
    _skew,
    _ss,
    quaternion_chart,
)
from .equilibrium import Equilibrium
from .fmu_model import FMUModel

# ------------------------------------------------------------------------------------------
# plant linearisation

def linearize_plant(scenario, eq: Equilibrium, fmu_path=None, full: bool = False):
    """The plant linearised at ``eq`` from the FMU's directional derivatives.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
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
    cam = camera_from_params(p)
    Rc, tc, feat = cam.Rc, cam.tc, cam.feature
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
