"""Names, the error type and small helpers shared by the stability modules.

Signal names (plant inputs, measurement, FMU and plant states), :class:`StabilityError`, the
named-StateSpace constructor and the attitude geometry (ZYX Euler angles, quaternion chart).
"""
from __future__ import annotations

import math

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
# named StateSpace

def _ss(A, B, C, D, dt, states, inputs, outputs, name):
    import control
    return control.ss(np.asarray(A, float), np.asarray(B, float), np.asarray(C, float),
                      np.asarray(D, float), dt, states=list(states), inputs=list(inputs),
                      outputs=list(outputs), name=name)
