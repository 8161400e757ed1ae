"""The backstepping chain of the paper (eqs. 8-32), exact derivatives, torque and rate laws.

Notation: R body -> NED, e3 = (0, 0, 1), sk(a) b = a x b, NED (z down, so the thrust acts along
-R e3).  Plant (eqs. 1-4): xi' = v, m v' = -u R e3 + m g e3, R' = R sk(w),
I w' = -w x I w - (c1 u + c2) e3 + P tau.  Dynamic extension (eq. 19): u, u' are controller
states, u'' is the input of the torque law.

Resolutions of the garbled / terse parts (each checked by the finite-difference tests in
tests/test_controller_backstepping.py):

* eq. 8: delta1 = m (z - z_bar); eq. 10: m v_dz = -delta1.
* eq. 12: delta2 = m v - m v_bar, m v_bar = (0, 0, -delta1) (+ m r for the robust variant's
  horizontal velocity reference r, zero in the paper).
* eq. 14/15: X_d = m g e3 - m v_bar' + delta2 + e3 delta1
  = (m vx, m vy, m g + 2 m vz + 2 delta1) in the paper.
* X_d', X_d'', Y_d' are analytic (issue: no numerical differencing): with
  a = v' = (-u R e3 + m g e3)/m and j = a' = (-u' R e3 - u R sk(w) e3)/m (model, u, u' known),
  X_d' = (m ax, m ay, 2 m az + 2 m vz), X_d'' = (m jx, m jy, 2 m jz + 2 m az).
* eq. 26/29/31: the term R sk(w)(sk(w) e3) needs a factor u, and "u' R e3" inside the bracket
  is u'' R e3 (typos).  Eq. 31 is solved as
  b := u'' R e3 - u R sk(e3) tau~
     = Y_d' - 2 u' R sk(w) e3 - u R sk(w) sk(w) e3 + delta3 + delta4 + R A1^T K1 Dy + kappa delta4
  and R^T b = (u tau~_y, -u tau~_x, u''), giving delta4' = -delta3 - delta4 - R A1^T K1 Dy
  - kappa delta4.
* eq. 22: uses the desired yaw rate psi_bar' - eps3 (typo "psi'").
* eqs. 28 and 32 are equations for psi'' (not psi'), and the sign of e3^T d/dt(W^-1) w in
  eq. 28 is + : psi'' = e3^T d/dt(W^-1) w + sin(phi) sec(theta) tau~_y + cos(phi) sec(theta) tau~_z.
  eq. 32: psi'' = psi_d'' - eps3 - eps4 - cos(phi) sec(theta) A2^T K2 Dy - kappa eps4, with
  psi_d'' = psi_bar'' - eps3' , so eps4' = -eps3 - eps4 - cos(phi)sec(theta) A2^T K2 Dy - kappa eps4.
* eq. 27: tau = P^-1 (I tau~ + w x I w + (c1 u + c2) e3).

Image feedback: in the paper it enters ONLY at the torque stage (eqs. 31, 32).  The rate-mode
law (body-rate set point for an autopilot with its own rate loop, eqs. 21-22) stops one stage
earlier, so there the image term is added one stage earlier too (our choice, documented):
  Y_d,rate = X_d' + delta2 + delta3 + R A1^T K1_rate Dy,
  psi_d',rate = psi_bar' - eps3 - cos(phi) sec(theta) A2^T K2_rate Dy,
which gives delta3' = -delta2 - delta3 - R A1^T K1_rate Dy when the rate loop tracks w_d.
"""
from __future__ import annotations

import collections
import math

import numpy as np

from .jit import njit

E3 = np.array([0.0, 0.0, 1.0])


@njit
def euler_to_R(phi: float, th: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) (ZYX), body -> NED, shape (3, 3)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(th), math.sin(th)
    cp, sp = math.cos(psi), math.sin(psi)
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
    R[1, 0], R[1, 1], R[1, 2] = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
    R[2, 0], R[2, 1], R[2, 2] = -st, ct * sf, ct * cf
    return R


def R_to_euler(R: np.ndarray):
    """(phi, theta, psi) of a ZYX rotation matrix."""
    return (math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))),
            math.atan2(R[1, 0], R[0, 0]))


@njit
def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit
def _mv(R, x):
    """R @ x for R (3, 3) and x a 3-sequence, as a 3-tuple."""
    return (R[0, 0] * x[0] + R[0, 1] * x[1] + R[0, 2] * x[2],
            R[1, 0] * x[0] + R[1, 1] * x[1] + R[1, 2] * x[2],
            R[2, 0] * x[0] + R[2, 1] * x[1] + R[2, 2] * x[2])


@njit
def _mtv(R, x):
    """R^T @ x, as a 3-tuple."""
    return (R[0, 0] * x[0] + R[1, 0] * x[1] + R[2, 0] * x[2],
            R[0, 1] * x[0] + R[1, 1] * x[1] + R[2, 1] * x[2],
            R[0, 2] * x[0] + R[1, 2] * x[1] + R[2, 2] * x[2])


#: No horizontal velocity reference (the paper): the (4, 3) ``ref`` of ``chain``, all zero.
NO_REF = np.zeros((4, 3))

#: Errors and virtual controls of eqs. 8-24 at one instant (see ``chain``); 3-vectors are tuples.
Chain = collections.namedtuple("Chain", (
    "d1", "d2", "d3", "d4", "e3", "e4", "Yd", "Yd1", "Re3", "Rsw", "Rsww", "u", "du", "R", "w",
    "cf", "sf", "ct", "st", "tt", "psidot", "phidot", "thdot"))


@njit
def chain(xi, v, R, w, euler, u, du, m, g, z_bar, psi_bar, ref) -> Chain:
    """Errors and virtual controls of eqs. 8-24 at one instant (SI units).

    Parameters
    ----------
    xi, v : (3,) NED position m and velocity m/s.  R : (3, 3) body -> NED.
    w : (3,) body rates rad/s.  euler : (phi, theta, psi) rad.
    u : N, du : N/s (dynamic extension states).  m, g : vehicle.  z_bar : m, psi_bar : rad.
    ref : (4, 3) rows = the horizontal velocity reference r and its first three time
        derivatives, NED, m/s ... m/s^4 (the robust variant's; ``NO_REF`` in the paper).

    Returns
    -------
    Chain
        d1 .. d4 = delta1 .. delta4, e3, e4 = eps3, eps4, Yd, Yd' and the pieces the torque and
        rate laws reuse.
    """
    phi, th, psi = euler[0], euler[1], euler[2]
    vx, vy, vz = v[0], v[1], v[2]
    w = (w[0], w[1], w[2])
    Re3 = (R[0, 2], R[1, 2], R[2, 2])
    we3 = (w[1], -w[0], 0.0)                           # sk(w) e3 = w x e3
    Rsw = _mv(R, we3)                                  # R sk(w) e3
    Rsww = _mv(R, _cross(w, we3))                      # R sk(w) sk(w) e3
    # eq. 2: a = (-u R e3 + m g e3)/m ; d/dt eq. 2 (exact, eq. 3): j = (-u' R e3 - u R sk(w) e3)/m
    ax, ay, az = -u * Re3[0] / m, -u * Re3[1] / m, -u * Re3[2] / m + g
    jx, jy, jz = ((-du * Re3[0] - u * Rsw[0]) / m, (-du * Re3[1] - u * Rsw[1]) / m,
                  (-du * Re3[2] - u * Rsw[2]) / m)
    r0, r1, r2, r3 = ref[0], ref[1], ref[2], ref[3]
    d1 = m * (xi[2] - z_bar)                           # eq. 8
    # eq. 12, m v_dz = -delta1 (eq. 10)
    d2 = (m * (vx - r0[0]), m * (vy - r0[1]), m * (vz - r0[2]) + d1)
    # eq. 14 with the choice after eq. 15: X_d = m g e3 - m v_bar' + delta2 + e3 delta1
    Xd = (d2[0] - m * r1[0], d2[1] - m * r1[1], d2[2] - m * r1[2] + m * g + m * vz + d1)
    # X_d' and X_d'' exact (analytic, no differencing)
    Xd1 = (m * (ax - r1[0] - r2[0]), m * (ay - r1[1] - r2[1]),
           m * (az - r1[2] - r2[2]) + m * az + 2.0 * m * vz)
    Xd2 = (m * (jx - r2[0] - r3[0]), m * (jy - r2[1] - r3[1]),
           m * (jz - r2[2] - r3[2]) + m * jz + 2.0 * m * az)
    d3 = (Xd[0] - u * Re3[0], Xd[1] - u * Re3[1], Xd[2] - u * Re3[2])   # eq. 16
    T1 = (du * Re3[0] + u * Rsw[0], du * Re3[1] + u * Rsw[1], du * Re3[2] + u * Rsw[2])
    # eq. 18: delta3' = X_d' - (u' R e3 + u R sk(w) e3)
    d3dot = (Xd1[0] - T1[0], Xd1[1] - T1[1], Xd1[2] - T1[2])
    Yd = (Xd1[0] + d2[0] + d3[0], Xd1[1] + d2[1] + d3[1], Xd1[2] + d2[2] + d3[2])  # eq. 20
    d2dot = (m * (ax - r1[0]), m * (ay - r1[1]), m * (az - r1[2]) + m * vz)
    Yd1 = (Xd2[0] + d2dot[0] + d3dot[0], Xd2[1] + d2dot[1] + d3dot[1],
           Xd2[2] + d2dot[2] + d3dot[2])               # Y_d' = X_d'' + delta2' + delta3'
    d4 = (Yd[0] - T1[0], Yd[1] - T1[1], Yd[2] - T1[2])   # eq. 24
    # yaw (eqs. 16, 22, 24), W^-1 of the ZYX Euler kinematics
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
    tt = st / ct
    phidot = w[0] + sf * tt * w[1] + cf * tt * w[2]
    thdot = cf * w[1] - sf * w[2]
    psidot = (sf * w[1] + cf * w[2]) / ct
    e3 = wrap(psi - psi_bar)                           # eq. 16 (psi_bar' = 0)
    e4 = psidot + e3                                   # eq. 24: psi' - psi_d', psi_d' = -eps3
    return Chain(d1, d2, d3, d4, e3, e4, Yd, Yd1, Re3, Rsw, Rsww, u, du, R, w,
                 cf, sf, ct, st, tt, psidot, phidot, thdot)


@njit
def torque_law(ch: Chain, img3, img_yaw: float, kappa: float, I, P_inv, c1, c2):
    """u'' (N/s^2), tau~ (3,) rad/s^2 and tau (3,) of eqs. 27, 28, 31, 32, as tuples.

    img3 : (3,) NED, R A1^T K1 Dy (eq. 33).  img_yaw : cos(phi) sec(theta) A2^T K2 Dy.
    kappa : k3 |theta^T dU1| + k4 |dU2| (eqs. 31, 32).  I, P_inv : (3, 3).
    """
    u, du, w = ch.u, ch.du, ch.w
    k1 = 1.0 + kappa
    Yd1, Rsw, Rsww, d3, d4 = ch.Yd1, ch.Rsw, ch.Rsww, ch.d3, ch.d4
    b = (Yd1[0] - 2.0 * du * Rsw[0] - u * Rsww[0] + d3[0] + k1 * d4[0] + img3[0],
         Yd1[1] - 2.0 * du * Rsw[1] - u * Rsww[1] + d3[1] + k1 * d4[1] + img3[1],
         Yd1[2] - 2.0 * du * Rsw[2] - u * Rsww[2] + d3[2] + k1 * d4[2] + img3[2])  # eq. 31
    c = _mtv(ch.R, b)                                      # = (u tau~_y, -u tau~_x, u'')
    tty = c[0] / u
    ttx = -c[1] / u
    ddu = c[2]
    # eq. 32 (psi''), with psi_d'' = -eps3' = -psidot (psi_bar' = psi_bar'' = 0)
    psidd = -ch.psidot - ch.e3 - k1 * ch.e4 - img_yaw
    cf, sf, ct, st = ch.cf, ch.sf, ch.ct, ch.st
    # eq. 28 (sign +): e3^T d/dt(W^-1) w
    dW = ((cf * ch.phidot * ct + sf * st * ch.thdot) * w[1]
          + (-sf * ch.phidot * ct + cf * st * ch.thdot) * w[2]) / (ct * ct)
    ttz = (psidd - dW - sf / ct * tty) * ct / cf
    tt_vec = (ttx, tty, ttz)
    Iw = _mv(I, w)
    wIw = _cross(w, Iw)
    Itt = _mv(I, tt_vec)
    rhs = (Itt[0] + wIw[0], Itt[1] + wIw[1], Itt[2] + wIw[2] + c1 * u + c2)
    tau = _mv(P_inv, rhs)                                  # eq. 27
    return ddu, tt_vec, tau


@njit
def rate_law(ch: Chain, img3_rate, img_yaw_rate: float):
    """Body-rate set point w_d (3-tuple) rad/s and u'_d N/s of eqs. 21, 22 (+ image term, see doc)."""
    Yd = ch.Yd
    c = _mtv(ch.R, (Yd[0] + img3_rate[0], Yd[1] + img3_rate[1], Yd[2] + img3_rate[2]))  # eq. 21
    u = ch.u
    wdx = -c[1] / u
    wdy = c[0] / u
    psid_dot = -ch.e3 - img_yaw_rate                       # psi_bar' - eps3 (eq. 22 corrected)
    wdz = (ch.ct / ch.cf) * (psid_dot - ch.sf / ch.ct * wdy)  # eq. 22
    return (wdx, wdy, wdz), c[2]
