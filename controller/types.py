"""Data exchanged between the plant side and the controller (no logic).

Frames: inertial NED (z down), body FRD; Euler angles ZYX (phi roll, theta pitch, psi yaw).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """What the vehicle really measures at time ``t``.

    Attributes
    ----------
    t : float
        Time stamp, s.
    pos_ned : ndarray, shape (3,)
        Position in NED, m (DGPS).
    vel_ned : ndarray, shape (3,)
        Inertial velocity in NED, m/s.
    euler : ndarray, shape (3,)
        (phi, theta, psi) ZYX Euler angles, rad (IMU).
    rates_body : ndarray, shape (3,)
        (p, q, r) body rates in FRD, rad/s (IMU).
    pixel : ndarray, shape (2,) or None
        Feature pixel coordinates (u, v), px; None when the feature is not visible.
    """

    t: float
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    euler: np.ndarray
    rates_body: np.ndarray
    pixel: np.ndarray | None


@dataclass(frozen=True)
class Command:
    """Controller output for one control period.

    Attributes
    ----------
    u : float
        Main-rotor thrust, N.
    tau : ndarray, shape (3,)
        The tau of paper eq. 4 (torque mode).
    rates_sp : ndarray, shape (3,)
        Body-rate setpoint (p, q, r), rad/s, of the backstepping (rate mode).
    """

    u: float
    tau: np.ndarray
    rates_sp: np.ndarray
