"""Data exchanged between the plant side and the controller (no logic).

Frames: inertial NED (z down), body FRD; Euler angles ZYX (phi roll, theta pitch, psi yaw).
"""
from __future__ import annotations

import math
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


#: Layout of the packed measurement vector z (15,) the compiled controller reads:
#: pos_ned 0:3, vel_ned 3:6, euler 6:9, rates_body 9:12, pixel 12:14, visible 14 (1.0 / 0.0).
MEASUREMENT_LAYOUT = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r",
                      "img_u", "img_v", "visible")


def pack_measurement(meas: Measurement, z: np.ndarray) -> np.ndarray:
    """Write ``meas`` into z (15,) in MEASUREMENT_LAYOUT order (pixel NaN when not visible)."""
    z[0:3] = meas.pos_ned
    z[3:6] = meas.vel_ned
    z[6:9] = meas.euler
    z[9:12] = meas.rates_body
    if meas.pixel is None:
        z[12] = z[13] = math.nan
        z[14] = 0.0
    else:
        z[12:14] = meas.pixel
        z[14] = 1.0
    return z
