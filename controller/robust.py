"""Robust variant: image error -> horizontal velocity reference -> the paper's exact chain.

Law (per control period)::

    R_tilt = Rz(psi)^T R                                 (body -> yaw-only frame)
    y_v    = dehom(H [y; 1]),  H = N3_hat R_tilt N3_hat^-1  (virtual level camera, N3 = N[:, :3])
    A_t    = -(N_hat[:2, :3] - y_v N_hat[2, :3])         (translational part of eq. 6, level)
    r_yaw  = -k cz_hat A_t[:, :2]^-1 (y_v - y_d),  |r| <= v_max,  r = Rz(psi) [r_yaw; 0]
    r_f''' = w^3 (r - r_f) - 3 w^2 r_f' - 3 w r_f''     (third-order filter, exact derivatives)

and (r_f, r_f', r_f'', r_f''') enter the backstepping chain of eqs. 12-31 as the horizontal
velocity reference (m v_bar = m r_f + (0, 0, -delta1)); the image term at the torque stage and the
yaw image term are switched off (eq. 31 with K1 = 0, eq. 32 with K2 = 0); height and yaw are held
by delta1 and eps3 exactly as in the paper.

Why it works (and the paper's law does not, see the numbers in controller/README.md):

1. Time-scale separation.  The paper feeds the image error into the 4th (torque) stage, so the
   image loop closes through the whole 4-integrator chain with a gain that depends on the unknown
   scale of theta-hat: too low and it stalls, too high (estimates +30 %) and it goes oscillatory
   and diverges.  Here the image loop is a first-order kinematic loop y_v' ~ -k (y_v - y_d)
   (bandwidth k = 0.15 1/s) wrapped around a velocity loop that the backstepping chain closes at
   ~1 rad/s, i.e. ~7x faster: the chain behaves like a unit gain, and the filter gives it smooth,
   exactly differentiable references (no numerical differencing).
2. De-rotation.  Tilting to accelerate rotates the camera (~15 px per degree here); in the paper's
   loop this attitude-induced pixel motion is fed back as if it were a position error.  The
   virtual level camera removes it (exactly for a camera at the centre of mass, to ~0.3 px per 3
   deg of tilt for tc = 0.45 m), so only the translation is servoed.  H is identity at level
   flight, so the fixed point stays y = y_d whatever the estimate.
3. Scale invariance.  cz_hat A_t,hat^-1 is homogeneous of degree 0 in theta-hat: the unknown
   scale of the estimate cancels.  With estimation errors the image loop becomes
   y_v' = -k G (y_v - y_d), G = (A_t / cz)(cz_hat A_t,hat^-1) (true times estimated), so +-30 %
   errors only change the loop gain; convergence needs the eigenvalues of G in the right half
   plane.  Over the 22 estimates of controller/README.md they are real and within [0.56, 1.69],
   at the start and at the goal.  The equilibrium y = y_d does not depend on the estimate.
4. Height and yaw use only DGPS/IMU quantities and the known plant model, so they are unaffected
   by camera errors.

The estimator of eq. 37 is off by default (theta-hat = theta0): from near-level, height-holding
flight the stored W_j are nearly rank-deficient and the paper's estimator does not improve the
estimate (controller/README.md).  ``RobustOptions.adapt = True`` runs only its projection-error term
theta' = -Lambda^-1 sum W_j^T K5 e_j with the per-parameter Lambda (no Y_p^T o term: there is no
image term at the torque stage to cancel).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from . import estimator as est
from .backstepping import _mtv, _mv, chain, euler_to_R, rate_law, torque_law
from .jit import njit
from .paper import (N_OUT, O_TAU_X, O_TAU_Y, O_TAU_Z, O_U, O_WD_P, O_WD_Q, O_WD_R, P_ADAPT, P_C1,
                    P_C2, P_G, P_M, P_N38, P_PSI_BAR, P_RATE_MODE, P_YD_U, P_YD_V, P_Z_BAR, S_DDU,
                    S_DU, S_HAVE_RHS, S_LOST, S_N_IMAGES, S_T_PREV, S_U, PaperController, advance, report)

# Scalar state of the variant, ``RobustController._rs``: the PI integral (px s), the last virtual
# image error (px) and whether it may integrate, the last measured tilt and the reference tilt
# the de-rotation is relative to (rad; NaN when it does not track).
R_IE_U, R_IE_V, R_E_U, R_E_V, R_E_INTEGRATES, R_TILT_PHI, R_TILT_THETA, R_REF_PHI, R_REF_THETA = range(9)
# ... and the learned image Jacobian (learn_jacobian): the RLS parameters [B | C] (2x4 row-major:
# B px/m per yaw-frame displacement, C px/rad per roll/pitch change; B[0, 0] NaN = not yet
# initialised from theta-hat), their covariance P (4x4), the current window (elapsed s, y_v at
# its start px, the integral of the yaw-frame velocity m, roll/pitch at its start rad) and the
# number of updates.
R_J = 9                       # rs[R_J:R_J + 8] = [B | C]
R_P = R_J + 8                 # rs[R_P:R_P + 16] = P
R_W_T, R_W_Y0, R_W_Y1, R_W_PHI0, R_W_PHI1, R_W_TILT0, R_W_TILT1, R_N_UPDATES = range(R_P + 16, R_P + 24)
R_B00, R_B01, R_B10, R_B11 = R_J, R_J + 1, R_J + 4, R_J + 5
# ... and an external horizontal velocity reference (NED north, east; m/s) used instead of the
# image law's when Q_EXTERNAL is set (the several-point laws of controller/partitioned.py).
R_EXT_N, R_EXT_E = R_N_UPDATES + 1, R_N_UPDATES + 2
N_RS = R_EXT_E + 1
# Its parameters, ``RobustController._rprm`` (RobustOptions; TRACKS = derotate and track_s > 0).
(Q_K_IMG, Q_V_MAX, Q_FILTER_W, Q_DEROTATE, Q_TI, Q_TRACK_S, Q_GATE, Q_TRACKS, Q_LEARN, Q_WINDOW,
 Q_FORGET, Q_P0, Q_PHI_MIN, Q_EXTERNAL) = range(14)
# Its extra outputs: the virtual pixel y_v (px) and the velocity reference r (NED, m/s).
O_YV_U, O_YV_V, O_R_N, O_R_E, O_R_D = range(N_OUT, N_OUT + 5)


def cfg_tracks(cfg) -> bool:
    """Whether the de-rotation tracks a reference tilt (RobustOptions.derotate_track_s > 0)."""
    return cfg.robust.derotate and cfg.robust.derotate_track_s > 0.0


@njit
def integrate_reference(dt, f, rs, rprm, lost):
    """Over dt: the reference filter f = rows (r_f, r_f', r_f'', r_f''') exactly for a held
    r_f'''; the PI integral and the reference tilt, both only near the goal (bias_gate_px) and
    the tilt only while the feature was in view."""
    h2 = 0.5 * dt * dt
    for i in range(3):
        f[0, i] += dt * f[1, i] + h2 * f[2, i]
        f[1, i] += dt * f[2, i]
        f[2, i] += dt * f[3, i]
    near = math.hypot(rs[R_E_U], rs[R_E_V]) < rprm[Q_GATE]
    if rprm[Q_TI] > 0.0 and rs[R_E_INTEGRATES] != 0.0 and near:
        rs[R_IE_U] += dt * rs[R_E_U]
        rs[R_IE_V] += dt * rs[R_E_V]
    if rprm[Q_TRACKS] != 0.0 and near and not lost:          # TRACKS: derotate and track_s > 0
        a = min(1.0, dt / rprm[Q_TRACK_S])
        rs[R_REF_PHI] += a * (rs[R_TILT_PHI] - rs[R_REF_PHI])
        rs[R_REF_THETA] += a * (rs[R_TILT_THETA] - rs[R_REF_THETA])


@njit
def _inv3(M):
    """Inverse of a 3x3 matrix by its adjugate."""
    a, b, c = M[0, 0], M[0, 1], M[0, 2]
    d, e, f = M[1, 0], M[1, 1], M[1, 2]
    g, h, i = M[2, 0], M[2, 1], M[2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = A / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[1, 0], out[1, 1], out[1, 2] = B / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[2, 0], out[2, 1], out[2, 2] = C / det, (b * g - a * h) / det, (a * e - b * d) / det
    return out


@njit
def reference(theta, R, xi, y, euler, yd0, yd1, rs, rprm):
    """Velocity reference r (3-tuple, NED, m/s) and the virtual pixel y_v (2-tuple, px) of the
    module docstring; records the virtual image error in rs.  With learn_jacobian the error is
    taken on y_v - C (tilt - tilt_ref), C the learned residual of the de-rotation (learn_jacobian).
    With Q_EXTERNAL set, r is the external reference rs[R_EXT_N], rs[R_EXT_E] (bounded by v_max)
    and y_v the measured pixel."""
    psi = euler[2]
    if rprm[Q_EXTERNAL] != 0.0:
        r0, r1 = rs[R_EXT_N], rs[R_EXT_E]
        spd = math.hypot(r0, r1)
        if spd > rprm[Q_V_MAX]:
            r0, r1 = r0 * rprm[Q_V_MAX] / spd, r1 * rprm[Q_V_MAX] / spd
        rs[R_E_U] = rs[R_E_V] = rs[R_E_INTEGRATES] = 0.0
        return (r0, r1, 0.0), (y[0], y[1])
    N = theta[27:].reshape(3, 4)
    N3 = np.ascontiguousarray(N[:, :3])
    cp, sp = math.cos(psi), math.sin(psi)
    Rp = euler_to_R(0.0, 0.0, psi)                                # Rz(psi)
    if rprm[Q_DEROTATE] != 0.0:
        q = _mv(_inv3(N3), (y[0], y[1], 1.0))                     # N3^-1 [y; 1]
        q = _mtv(Rp, _mv(R, q))                                   # R_tilt = Rz^T R
        if rprm[Q_TRACKS] != 0.0:                                 # relative to the reference tilt
            q = _mtv(euler_to_R(rs[R_REF_PHI], rs[R_REF_THETA], 0.0), q)
        hv = _mv(N3, q)
        yv0, yv1 = hv[0] / hv[2], hv[1] / hv[2]
    else:
        yv0, yv1 = y[0], y[1]
    # eq. 6 at the virtual level camera, v_x, v_y columns: A_t = -(N[:2, :2] - y_v n3[:2])
    a00, a01 = -(N[0, 0] - yv0 * N[2, 0]), -(N[0, 1] - yv0 * N[2, 1])
    a10, a11 = -(N[1, 0] - yv1 * N[2, 0]), -(N[1, 1] - yv1 * N[2, 1])
    # virtual-camera depth cz_hat = n3^T [Rz^T (x - xi); 1] from the products (eq. 7)
    cz = N[2, 3]
    for a in range(3):                                            # theta[18 + 3 a + l] = n_3a x_l
        cz += (Rp[0, a] * theta[18 + 3 * a] + Rp[1, a] * theta[19 + 3 * a]
               + Rp[2, a] * theta[20 + 3 * a]
               - N[2, a] * (Rp[0, a] * xi[0] + Rp[1, a] * xi[1] + Rp[2, a] * xi[2]))
    e0, e1 = yv0 - yd0, yv1 - yd1
    if rprm[Q_LEARN] != 0.0:                                      # what the de-rotation left of the tilt
        tp, tt = (rs[R_REF_PHI], rs[R_REF_THETA]) if rprm[Q_TRACKS] != 0.0 else (0.0, 0.0)
        e0 -= rs[R_J + 2] * (euler[0] - tp) + rs[R_J + 3] * (euler[1] - tt)
        e1 -= rs[R_J + 6] * (euler[0] - tp) + rs[R_J + 7] * (euler[1] - tt)
    rs[R_E_U], rs[R_E_V] = e0, e1
    if rprm[Q_TI] > 0.0:                                          # PI image loop
        e0, e1 = e0 + rs[R_IE_U] / rprm[Q_TI], e1 + rs[R_IE_V] / rprm[Q_TI]
    if rprm[Q_LEARN] != 0.0:                                      # the learned Jacobian instead of A_t / cz
        if math.isnan(rs[R_B00]):
            rs[R_B00], rs[R_B01], rs[R_B10], rs[R_B11] = a00 / cz, a01 / cz, a10 / cz, a11 / cz
        a00, a01, a10, a11, cz = rs[R_B00], rs[R_B01], rs[R_B10], rs[R_B11], 1.0
    g = -rprm[Q_K_IMG] * cz / (a00 * a11 - a01 * a10)            # r = -k (A_t / cz)^-1 e
    r0, r1 = g * (a11 * e0 - a01 * e1), g * (-a10 * e0 + a00 * e1)
    spd = math.hypot(r0, r1)
    vmax = rprm[Q_V_MAX]
    rs[R_E_INTEGRATES] = 1.0 if spd <= vmax else 0.0             # anti-windup: not while saturated
    if spd > vmax:
        r0, r1 = r0 * vmax / spd, r1 * vmax / spd
    return (cp * r0 - sp * r1, sp * r0 + cp * r1, 0.0), (yv0, yv1)


@njit
def learn_jacobian(dt, yv, v, euler, lost, rs, rprm):
    """Recursive least squares of the image loop's Jacobian B (y_v' = B v_yaw: the virtual level
    camera's pixel rate per yaw-frame horizontal velocity) over windows of ``Q_WINDOW`` s:

        dy_v = B phi + C dtilt,   phi = int v_yaw dt (m),  dtilt = change of (roll, pitch) (rad)

    C takes up what the de-rotation with the *estimated* camera leaves of the tilt's pixel motion
    (without it the tilt of every acceleration biases B: measured, 2x at +-50 %). Forgetting
    factor exp(-window / forget_s); a window is used only when the vehicle moved (|phi| >=
    Q_PHI_MIN m) and the feature stayed in view; an update that would flip the sign of det B or
    make it ill-conditioned (|B|_F^2 > 100 |det B|) is refused."""
    psi = euler[2]
    cp, sp = math.cos(psi), math.sin(psi)
    rs[R_W_PHI0] += dt * (cp * v[0] + sp * v[1])
    rs[R_W_PHI1] += dt * (-sp * v[0] + cp * v[1])
    rs[R_W_T] += dt
    if lost or math.isnan(rs[R_W_Y0]):
        rs[R_W_T] = rs[R_W_PHI0] = rs[R_W_PHI1] = 0.0
        rs[R_W_Y0], rs[R_W_Y1] = (math.nan, math.nan) if lost else (yv[0], yv[1])
        rs[R_W_TILT0], rs[R_W_TILT1] = euler[0], euler[1]
        return
    if rs[R_W_T] < rprm[Q_WINDOW] - 1e-9:
        return
    x = np.array([rs[R_W_PHI0], rs[R_W_PHI1], euler[0] - rs[R_W_TILT0], euler[1] - rs[R_W_TILT1]])
    dy = np.array([yv[0] - rs[R_W_Y0], yv[1] - rs[R_W_Y1]])
    rs[R_W_T] = rs[R_W_PHI0] = rs[R_W_PHI1] = 0.0
    rs[R_W_Y0], rs[R_W_Y1], rs[R_W_TILT0], rs[R_W_TILT1] = yv[0], yv[1], euler[0], euler[1]
    if math.hypot(x[0], x[1]) < rprm[Q_PHI_MIN]:
        return
    lam = math.exp(-rprm[Q_WINDOW] / rprm[Q_FORGET])
    Th = rs[R_J:R_J + 8].reshape(2, 4)
    P = rs[R_P:R_P + 16].reshape(4, 4)
    Px = P @ x
    K = Px / (lam + x @ Px)                                          # gain P x / (lam + x^T P x)
    Th_new = Th + np.outer(dy - Th @ x, K)                           # innovation dy - [B | C] x
    b00, b01, b10, b11 = Th_new[0, 0], Th_new[0, 1], Th_new[1, 0], Th_new[1, 1]
    det_old, det_new = Th[0, 0] * Th[1, 1] - Th[0, 1] * Th[1, 0], b00 * b11 - b01 * b10
    if det_new * det_old <= 0.0 or b00 * b00 + b01 * b01 + b10 * b10 + b11 * b11 > 100.0 * abs(det_new):
        return
    Th[:, :] = Th_new
    P[:, :] = (P - np.outer(K, Px)) / lam
    rs[R_N_UPDATES] += 1.0


@njit
def robust_step(t, z, st, prm, KK, I, Pinv, theta, rhs, Linv, H, Minv, G, W0, out, f, rs, rprm):
    """One control period of the robust variant (module docstring); the arguments are
    paper.paper_step's plus f (4, 3) the reference filter, rs and rprm (R_*, Q_*)."""
    t_prev = st[S_T_PREV]
    if not math.isnan(t_prev) and t - t_prev > 0.0:
        integrate_reference(t - t_prev, f, rs, rprm, st[S_LOST] != 0.0)
    xi, v, euler, w, y, R = advance(t, z, st, prm, theta, rhs, Linv, H, Minv)
    if rprm[Q_TRACKS] != 0.0:
        rs[R_TILT_PHI], rs[R_TILT_THETA] = euler[0], euler[1]
    r, yv = reference(theta, R, xi, y, euler, prm[P_YD_U], prm[P_YD_V], rs, rprm)
    if rprm[Q_LEARN] != 0.0 and not math.isnan(t_prev) and t > t_prev:
        learn_jacobian(t - t_prev, yv, v, euler, st[S_LOST] != 0.0, rs, rprm)
    if st[S_LOST] != 0.0:                                         # hold: zero velocity reference
        r = (0.0, 0.0, 0.0)
        rs[R_E_INTEGRATES] = 0.0
    wf = rprm[Q_FILTER_W]
    w3, w2 = wf ** 3, 3.0 * wf * wf
    for i in range(3):
        f[3, i] = w3 * (r[i] - f[0, i]) - w2 * f[1, i] - 3.0 * wf * f[2, i]
    ch = chain(xi, v, R, w, euler, st[S_U], st[S_DU], prm[P_M], prm[P_G], prm[P_Z_BAR],
               prm[P_PSI_BAR], f)
    zero = (0.0, 0.0, 0.0)
    ddu, _, tau = torque_law(ch, zero, 0.0, 0.0, I, Pinv, prm[P_C1], prm[P_C2])
    wd, du_d = rate_law(ch, zero, 0.0)
    st[S_DDU] = ddu
    if prm[P_RATE_MODE] != 0.0:
        st[S_DU] = du_d
    if prm[P_ADAPT] != 0.0:
        rhs[:] = 0.0                                              # only the e_j term (implicit)
        st[S_HAVE_RHS] = 1.0
    out[O_U] = st[S_U]
    out[O_TAU_X], out[O_TAU_Y], out[O_TAU_Z] = tau
    out[O_WD_P], out[O_WD_Q], out[O_WD_R] = wd
    report(out, ch, y[0] - prm[P_YD_U], y[1] - prm[P_YD_V], 0.0, 0.0, 0.0, theta, G, W0,
           st[S_N_IMAGES], prm[P_N38] != 0.0)
    out[O_YV_U], out[O_YV_V] = yv
    out[O_R_N], out[O_R_E], out[O_R_D] = r


class RobustController(PaperController):
    """The robust variant (module docstring).  cfg : ControllerConfig with variant "robust"."""

    _kernel = staticmethod(robust_step)

    def __init__(self, cfg):
        super().__init__(cfg)
        ro = cfg.robust
        if ro.adapt and self._learner is not None:
            raise ValueError("robust.adapt and estimator.learning are two estimators: choose one")
        self.adapt = bool(ro.adapt)
        if self.adapt:
            self._set_Linv(est.lambda_inverse(replace(cfg.estimator, lambda_mode="per_parameter"),
                                              self._theta0_39[self._free]))
        self._rprm = np.array([ro.k_img, ro.v_max, ro.filter_w, ro.derotate, ro.image_integral_s,
                               ro.derotate_track_s, ro.bias_gate_px, cfg_tracks(cfg),
                               ro.learn_jacobian, ro.jacobian_window_s, ro.jacobian_forget_s,
                               ro.jacobian_p0, ro.jacobian_min_move_m, 0.0], float)

    def reset(self):
        super().reset()
        self._out = np.concatenate([self._out, np.full(5, math.nan)])
        self._f = np.zeros((4, 3))       # rows r_f, r_f', r_f'', r_f''' (NED)
        ref = 0.0 if cfg_tracks(self.cfg) else math.nan   # level until the final approach
        self._rs = np.zeros(N_RS)
        self._rs[[R_E_U, R_E_V, R_REF_PHI, R_REF_THETA, R_B00, R_W_Y0]] = (
            math.inf, math.inf, ref, ref, math.nan, math.nan)
        P = self._rs[R_P:R_P + 16].reshape(4, 4)
        P[[0, 1], [0, 1]] = self.cfg.robust.jacobian_p0             # 1/m^2 on B
        P[[2, 3], [2, 3]] = self.cfg.robust.jacobian_p0 * 1e4         # 1/rad^2 on C (prior C = 0)

    def _kernel_args(self):
        return super()._kernel_args() + (self._f, self._rs, self._rprm)

    @property
    def f(self) -> list:
        """The reference filter's states [r_f, r_f', r_f''] (each (3,) NED; assignable)."""
        return [self._f[0].copy(), self._f[1].copy(), self._f[2].copy()]

    @f.setter
    def f(self, rows):
        self._f[0:3] = np.asarray(rows, float)

    f3 = property(lambda s: s._f[3].copy(), doc="r_f''' of the last step (3,), NED.")
    ie = property(lambda s: (s._rs[R_IE_U], s._rs[R_IE_V]),
                  doc="Integral of the virtual image error, px s (image_integral_s).")

    @property
    def learned_jacobian(self) -> np.ndarray | None:
        """The image loop's Jacobian B (2, 2), px/m (learn_jacobian; None before the first step
        or when off), and ``jacobian_updates``: how many RLS windows moved it."""
        if not self.cfg.robust.learn_jacobian or math.isnan(self._rs[R_B00]):
            return None
        return self._rs[R_J:R_J + 8].reshape(2, 4)[:, :2].copy()

    jacobian_updates = property(lambda s: int(s._rs[R_N_UPDATES]), doc="RLS windows used so far.")

    @property
    def tilt_ref(self):
        """(phi, theta) rad the de-rotation is relative to; None when it does not track."""
        if math.isnan(self._rs[R_REF_PHI]):
            return None
        return (float(self._rs[R_REF_PHI]), float(self._rs[R_REF_THETA]))

    def diagnostics(self) -> dict:
        """PaperController.diagnostics plus the virtual pixel y_v and the velocity reference."""
        out = super().diagnostics()
        if self.t_prev is not None:
            o = self._out
            yv = o[O_YV_U:O_YV_V + 1].copy()
            out["virtual_pixel"] = yv
            out["velocity_ref_ned"] = o[O_R_N:O_R_D + 1].copy()
            out["virtual_image_error_px"] = float(np.linalg.norm(yv - self.cfg.targets.y_d))
        return out
