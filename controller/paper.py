"""The paper's adaptive controller (eqs. 8-37) and its two baselines.

variants
  "paper"            eqs. 8-37, theta-hat adapted by eq. 37 (EstimatorOptions resolve the gaps).
  "paper-noadapt"    the same law with theta-hat frozen at theta0.
  "ibvs-calibrated"  classical IBVS: the same chain with the TRUE interaction matrix (theta from
                     ControllerConfig.true_camera), no adaptation.

Discretisation: ``step(t, meas)`` is called once per control period; the controller integrates
its states over the measured interval t - t_prev with the derivatives computed at the previous
call (u, u' exactly for a constant u'': u += u' dt + u'' dt^2 / 2, u' += u'' dt; theta-hat by
estimator.py's scheme).  The first call initialises u = m g (hover), u' = 0.  The outputs are
held by the caller (ZOH).  Feature lost (``meas.pixel is None``): the image term is switched off
(Delta y := 0, no image is stored, theta-hat is not driven by it) so the chain holds height, yaw
and zero horizontal velocity instead of chasing a stale pixel; it resumes from the next
measured pixel.
"""
from __future__ import annotations

import math

import numpy as np

from . import camera_model as cm
from . import estimator as est
from .backstepping import NO_REF, _mtv, _mv, chain, euler_to_R, rate_law, torque_law
from .config import ControllerConfig
from .jit import njit
from .types import Command, Measurement, pack_measurement

# Scalar state of a controller, ``PaperController._st`` (float64; NaN = not yet set).
S_T_PREV, S_U, S_DU, S_DDU, S_HAVE_RHS, S_MINV_DT, S_D0, S_LOST, S_N_IMAGES = range(9)
N_STATE = 9
# Constant parameters, ``PaperController._prm``.
(P_M, P_G, P_C1, P_C2, P_Z_BAR, P_PSI_BAR, P_YD_U, P_YD_V, P_K3, P_K4, P_ALPHA1, P_BETA1,
 P_FIXED_SQ, P_RATE_MODE, P_ADAPT, P_U2_DET, P_U2_RHO, P_IMPLICIT, P_N38) = range(19)
N_PARAM = 19
# Outputs of one step, ``PaperController._out``: the command, then what diagnostics() and
# trace() report (the chain's errors, the image error, the estimator's health).
(O_U, O_TAU_X, O_TAU_Y, O_TAU_Z, O_WD_P, O_WD_Q, O_WD_R, O_DY_U, O_DY_V, O_D1, O_D2, O_D3, O_D4,
 O_E3, O_E4, O_KAPPA, O_U1, O_U2, O_TH_NORM, O_E_NORM, O_E1_U, O_E1_V) = range(22)
N_OUT = 22


@njit
def integrate(dt, st, prm, theta, rhs, Linv, H, Minv):
    """Integrate the controller's states over dt (module docstring): u, u' exactly for a held
    u'' (eq. 19; rate mode: u' = u'_d held), theta-hat by eq. 37 (``integrate_theta``)."""
    if prm[P_RATE_MODE] != 0.0:
        st[S_U] += st[S_DU] * dt                # u' = u'_d (first-order extension, rate mode)
    else:
        st[S_U] += st[S_DU] * dt + 0.5 * st[S_DDU] * dt * dt   # eq. 19, u'' held over dt
        st[S_DU] += st[S_DDU] * dt
    if prm[P_ADAPT] != 0.0 and st[S_HAVE_RHS] != 0.0:
        integrate_theta(dt, st, prm, theta, rhs, Linv, H, Minv)


@njit
def integrate_theta(dt, st, prm, theta, rhs, Linv, H, Minv):
    """eq. 37 over dt: explicit for the Y_p^T o and potential terms (``rhs``, computed at the
    previous call), backward Euler for the stiff sum_j W_j^T K5 e_j = H39 theta39 (the
    38-parameter offset is the n33 column of H39, kept exactly since theta39[n33] = 1).
    Minv = (1 + dt Lambda^-1 H)^-1 is cached while dt (to 1e-12 s) and the image set hold
    (``S_MINV_DT`` NaN = stale)."""
    n = theta.size
    if st[S_N_IMAGES] == 0.0:
        for i in range(n):
            theta[i] += dt * Linv[i] * rhs[i]
        return
    if prm[P_IMPLICIT] == 0.0:                                   # explicit Euler, as printed
        Ht = H @ theta
        for i in range(n):
            theta[i] += dt * Linv[i] * (rhs[i] - Ht[i])
        return
    key = round(dt, 12)
    if st[S_MINV_DT] != key:
        M = np.eye(n)
        for i in range(n):
            for j in range(n):
                M[i, j] += dt * Linv[i] * H[i, j]
        Minv[:, :] = np.linalg.inv(M)
        st[S_MINV_DT] = key
    b = theta + dt * Linv * rhs
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += Minv[i, j] * b[j]
        theta[i] = acc
    if prm[P_N38] != 0.0:
        theta[n - 2] = 1.0     # n33 exact (its row is e_33 up to rounding): N is last in theta39
                               # (cm.I_N33 = 37) and in the stacked Theta (cm.points_n33)


@njit
def advance(t, z, st, prm, theta, rhs, Linv, H, Minv):
    """Integrate to t (from the previous call) and read the measurement z (types.pack_measurement).

    Returns (xi, v, euler, w, y, R): y is the pixel, or y_d while the feature is lost."""
    if not math.isnan(st[S_T_PREV]):
        dt = t - st[S_T_PREV]
        if dt > 0.0:
            integrate(dt, st, prm, theta, rhs, Linv, H, Minv)
    st[S_T_PREV] = t
    lost = z[14] < 0.5
    st[S_LOST] = 1.0 if lost else 0.0
    y = np.empty(2)
    y[0], y[1] = (prm[P_YD_U], prm[P_YD_V]) if lost else (z[12], z[13])
    euler = z[6:9]
    return z[0:3], z[3:6], euler, z[9:12], y, euler_to_R(euler[0], euler[1], euler[2])


@njit
def report(out, ch, dy0, dy1, kappa, U1, U2, theta, G, W0, n_images, n38):
    """Fill the diagnostics part of ``out`` (O_DY_U ...)."""
    out[O_DY_U], out[O_DY_V] = dy0, dy1
    out[O_D1] = ch.d1
    out[O_D2] = math.sqrt(ch.d2[0] ** 2 + ch.d2[1] ** 2 + ch.d2[2] ** 2)
    out[O_D3] = math.sqrt(ch.d3[0] ** 2 + ch.d3[1] ** 2 + ch.d3[2] ** 2)
    out[O_D4] = math.sqrt(ch.d4[0] ** 2 + ch.d4[1] ** 2 + ch.d4[2] ** 2)
    out[O_E3], out[O_E4], out[O_KAPPA], out[O_U1], out[O_U2] = ch.e3, ch.e4, kappa, U1, U2
    nsq = theta @ theta
    out[O_TH_NORM] = math.sqrt(nsq - 1.0 if n38 else nsq)       # |theta-hat| of the estimated entries
    out[O_E_NORM] = math.sqrt(max(0.0, theta @ (G @ theta)))    # |stacked e_j|, eq. 35
    if n_images > 0:
        out[O_E1_U], out[O_E1_V] = W0[0] @ theta, W0[1] @ theta
    else:
        out[O_E1_U] = out[O_E1_V] = math.nan


@njit
def image_terms(A, dy0, dy1, KK, R, sec):
    """The image terms of the torque law (eqs. 31-33) for one point.

    Parameters
    ----------
    A : ndarray, shape (2, 6)
        A-hat of the point (eq. 6), px m per (m/s, rad/s).
    dy0, dy1 : float
        Its image error Dy = y - y_d (eq. 30), px.
    KK : ndarray, shape (8, 2)
        K1, K2, K1_rate, K2_rate stacked (PaperController._KK).
    R : ndarray, shape (3, 3)
        Body -> NED.
    sec : float
        cos(phi) sec(theta).

    Returns
    -------
    Gk : ndarray, shape (4, 2)
        K_i Dy for K1, K2, K1_rate, K2_rate (the estimator's weights, :func:`regressor_weights`).
    img3 : 3-tuple
        R A1^T K1 Dy, A1 = [A5, -A4, A3] (eq. 33), NED.
    img_yaw : float
        cos(phi) sec(theta) A2^T K2 Dy, A2 = A6.
    img3r, img_yawr
        The same with K1_rate, K2_rate (rate mode).
    """
    Gk = np.empty((4, 2))
    for i in range(4):
        for r in range(2):
            Gk[i, r] = KK[2 * i + r, 0] * dy0 + KK[2 * i + r, 1] * dy1
    AG = np.empty((6, 4))                            # AG[c, i] = A(:, c) . Gk[i]
    for c in range(6):
        for i in range(4):
            AG[c, i] = A[0, c] * Gk[i, 0] + A[1, c] * Gk[i, 1]
    img3 = _mv(R, (AG[4, 0], -AG[3, 0], AG[2, 0]))
    img_yaw = sec * AG[5, 1]
    img3r = _mv(R, (AG[4, 2], -AG[3, 2], AG[2, 2]))
    img_yawr = sec * AG[5, 3]
    return Gk, img3, img_yaw, img3r, img_yawr


@njit
def regressor_weights(Gk, h, sec_e4):
    """Omega (2, 6), the weights on A's entries whose regressor (camera_model.functional_A) is
    the point's Y_p^T o of eq. 37: columns A3, A4, A5 weighted by K1 Dy (x) R^T delta4 as in
    A1 = [A5, -A4, A3], column A6 by K2 Dy cos(phi) sec(theta) eps4.  Gk : (4, 2) of
    :func:`image_terms`; h : R^T delta4 (3-tuple); sec_e4 : cos(phi) sec(theta) eps4."""
    Om = np.zeros((2, 6))
    for r in range(2):
        gr = Gk[0, r]
        Om[r, 2], Om[r, 3], Om[r, 4] = gr * h[2], -gr * h[1], gr * h[0]
        Om[r, 5] = Gk[1, r] * sec_e4
    return Om


@njit
def add_potentials(rhs, theta, c1, dU2, ch):
    """rhs -= (dU1 + dU2) |o|^2 (eq. 37, dU1 = c1 theta, o = [delta4; eps4]), in place."""
    d4 = ch.d4
    o2 = d4[0] * d4[0] + d4[1] * d4[1] + d4[2] * d4[2] + ch.e4 * ch.e4   # |o|^2
    for i in range(theta.size):
        rhs[i] = rhs[i] - c1 * theta[i] * o2 - dU2[i] * o2


@njit
def chain_command(xi, v, R, w, euler, st, prm, img3, img_yaw, img3r, img_yawr, kappa, I, Pinv, out):
    """The backstepping chain (eqs. 8-29) with the image terms, its torque and rate laws (eqs. 31,
    32): u'' into st (and u' = u'_d in rate mode), the command (u, tau, rate setpoint) into
    ``out``; returns the chain (its errors, for eq. 37 and the diagnostics)."""
    ch = chain(xi, v, R, w, euler, st[S_U], st[S_DU], prm[P_M], prm[P_G], prm[P_Z_BAR],
               prm[P_PSI_BAR], NO_REF)
    ddu, _, tau = torque_law(ch, img3, img_yaw, kappa, I, Pinv, prm[P_C1], prm[P_C2])
    wd, du_d = rate_law(ch, img3r, img_yawr)
    st[S_DDU] = ddu
    if prm[P_RATE_MODE] != 0.0:
        st[S_DU] = du_d
    out[O_U] = st[S_U]
    out[O_TAU_X], out[O_TAU_Y], out[O_TAU_Z] = tau
    out[O_WD_P], out[O_WD_Q], out[O_WD_R] = wd
    return ch


@njit
def paper_step(t, z, st, prm, KK, I, Pinv, theta, rhs, Linv, H, Minv, G, W0, out):
    """One control period of the paper's law (eqs. 8-37): integrate to t, write the command for
    [t, t+h) and the diagnostics into ``out``; updates st, theta, rhs (Minv: its cache)."""
    xi, v, euler, w, y, R = advance(t, z, st, prm, theta, rhs, Linv, H, Minv)
    A = cm._interaction_matrix(theta, R, xi, y)                  # A-hat (eq. 6)
    dy0, dy1 = y[0] - prm[P_YD_U], y[1] - prm[P_YD_V]            # eq. 30
    sec = math.cos(euler[0]) / math.cos(euler[1])
    Gk, img3, img_yaw, img3r, img_yawr = image_terms(A, dy0, dy1, KK, R, sec)
    adapt = prm[P_ADAPT] != 0.0
    kappa = U1 = U2 = c1 = n2 = 0.0
    dU2 = np.zeros(theta.size)
    if adapt:                                        # kappa = k3 |theta^T dU1| + k4 |dU2| (eqs. 31, 32)
        nsq = theta @ theta - prm[P_FIXED_SQ]
        U1, c1 = est.u1_coef(nsq, prm[P_ALPHA1], prm[P_BETA1])   # eq. 36: dU1 = c1 theta
        if prm[P_U2_DET] != 0.0:
            if math.isnan(st[S_D0]):
                st[S_D0] = est.det_barrier(theta, R, xi, y, 1.0, 1.0)[2]
            U2, dU2, _ = est.det_barrier(theta, R, xi, y, prm[P_U2_RHO], st[S_D0])
            n2 = math.sqrt(dU2 @ dU2 - (dU2[cm.I_N33] ** 2 if prm[P_N38] != 0.0 else 0.0))
        kappa = prm[P_K3] * abs(c1 * nsq) + prm[P_K4] * n2
    ch = chain_command(xi, v, R, w, euler, st, prm, img3, img_yaw, img3r, img_yawr, kappa, I, Pinv,
                       out)
    if adapt:                                        # explicit part of eq. 37 on theta39
        h = _mtv(R, ch.d4)                           # R^T delta4
        rhs[:] = cm._functional_A(regressor_weights(Gk, h, sec * ch.e4), R, xi, y)   # Y_p^T o (eq. 37), sign: -(-)
        add_potentials(rhs, theta, c1, dU2, ch)
        st[S_HAVE_RHS] = 1.0
    report(out, ch, dy0, dy1, kappa, U1, U2, theta, G, W0, st[S_N_IMAGES], prm[P_N38] != 0.0)


class PaperController:
    """Adaptive IBVS of the paper.  See module docstring; cfg : ControllerConfig.

    The per-step math runs in the compiled ``paper_step``; this object holds the state arrays
    (``theta`` (39,), the scalar state ``_st`` indexed by S_*), the image store and the config.
    """

    _kernel = staticmethod(paper_step)

    def __init__(self, cfg: ControllerConfig):
        self.cfg = cfg
        veh, g, tg, eo = cfg.vehicle, cfg.gains, cfg.targets, cfg.estimator
        self._I = np.ascontiguousarray(veh.I, dtype=float)
        self._Pinv = np.linalg.inv(veh.P)
        self._KK = np.ascontiguousarray(np.vstack([g.K1, g.K2, g.K1_rate, g.K2_rate]), float)   # (8, 2)
        theta0_39, adapt = self._initial_estimate(cfg)
        # the learning estimator (EstimatorOptions.learning) replaces eq. 37 in "paper" and
        # "robust"; the kernel then runs with adapt off and theta-hat is set by ``_learn``
        self._learner = None
        if eo.learning != "none" and cfg.variant in ("paper", "robust"):
            self._learner = est.Learner(eo, theta0_39)
            adapt = False
        if eo.u2 not in ("none", "det_barrier"):
            raise ValueError(f"unknown u2 {eo.u2!r}")
        self._theta0_39 = theta0_39
        self._set_Linv(est.lambda_inverse(eo, theta0_39[self._free]))
        self.store = self._image_store()
        n38 = self.n_params == 38
        prm = np.zeros(N_PARAM)
        prm[[P_M, P_G, P_C1, P_C2]] = veh.m, veh.g, veh.c1, veh.c2
        prm[[P_Z_BAR, P_PSI_BAR, P_YD_U, P_YD_V]] = tg.z_bar, tg.psi_bar, *tg.y_d
        prm[[P_K3, P_K4, P_ALPHA1, P_BETA1]] = g.k3, g.k4, g.alpha1, g.beta1
        prm[P_ADAPT] = adapt
        prm[[P_FIXED_SQ, P_RATE_MODE, P_U2_DET, P_U2_RHO, P_IMPLICIT, P_N38]] = (
            1.0 if n38 else 0.0, cfg.mode == "rate", eo.u2 == "det_barrier", eo.u2_rho,
            eo.integrator != "euler", n38)
        self._prm = prm
        self.reset()

    def _initial_estimate(self, cfg: ControllerConfig) -> tuple[np.ndarray, bool]:
        """theta-hat(0) as the full vector the kernel runs on (theta39) and whether eq. 37
        adapts it; sets ``n_params`` and ``_free`` (the estimated entries)."""
        if cfg.variant == "ibvs-calibrated":
            cam = cfg.true_camera
            if cam is None:
                raise ValueError("ibvs-calibrated needs cfg.true_camera")
            theta0_39 = cm.theta_from_N(cam.N(True), cam.feature)
            adapt = False
        else:
            if cfg.theta0 is None:
                raise ValueError(f"variant {cfg.variant!r} needs cfg.theta0")
            theta0_39 = cm.to39(cfg.theta0)
            adapt = cfg.variant == "paper"
            if np.asarray(cfg.theta0).size != cfg.estimator.n_params:
                raise ValueError(f"theta0 has {np.asarray(cfg.theta0).size} entries but "
                                 f"estimator.n_params = {cfg.estimator.n_params}")
        self.n_params = np.asarray(cfg.theta0).size if cfg.theta0 is not None else 38
        self._free = np.arange(39) if self.n_params == 39 else cm.FREE38
        return theta0_39, adapt

    def _image_store(self) -> est.ImageStore:
        """The stored images of eq. 35 (one point: W_j (2, 39))."""
        eo = self.cfg.estimator
        return est.ImageStore(self.cfg.gains.K5, eo.n_images, eo.image_period, eo.image_policy)

    @property
    def adapt(self) -> bool:
        """Whether theta-hat is adapted (eq. 37)."""
        return bool(self._prm[P_ADAPT])

    @adapt.setter
    def adapt(self, on: bool):
        self._prm[P_ADAPT] = bool(on)

    # ------------------------------------------------------------------ state
    def reset(self):
        """Back to the state before the first call."""
        self.theta = self._theta0_39.copy()
        self._st = np.full(N_STATE, math.nan)
        self._st[[S_U, S_DU, S_DDU, S_HAVE_RHS, S_LOST, S_N_IMAGES]] = (
            self.cfg.vehicle.m * self.cfg.vehicle.g, 0, 0, 0, 0, 0)
        n = self.theta.size                     # 39 (one point; the stacked Theta: more)
        self._rhs = np.zeros(n)                 # explicit part of Lambda theta' (n,)
        self._Minv = np.zeros((n, n))
        self._z = np.zeros(15)
        self._out = np.full(N_OUT, math.nan)
        self._W0 = np.zeros((2, n))
        self.store.reset()
        if self._learner is not None:
            self._learner.reset()
        th = self.theta[self._free]
        self._out[O_TH_NORM], self._out[O_E_NORM] = math.sqrt(th @ th), 0.0
        self._args = None               # the kernel's arguments after (t, z), built on first use

    def _set_Linv(self, linv_free):
        """Diagonal of Lambda^-1 on the full vector (theta39, or the stacked Theta); 0 on n33
        when it is fixed, so every update runs on the full vector without index gymnastics and
        n33 stays exactly 1."""
        self._Linv = np.zeros(self._theta0_39.size)
        self._Linv[self._free] = linv_free

    u = property(lambda s: s._st[S_U], lambda s, x: s._st.__setitem__(S_U, x),
                 doc="Thrust state u, N (eq. 19).")
    du = property(lambda s: s._st[S_DU], lambda s, x: s._st.__setitem__(S_DU, x),
                  doc="u', N/s.")
    ddu = property(lambda s: s._st[S_DDU], doc="u'' of the last step, N/s^2 (held over the period).")
    t_prev = property(lambda s: None if math.isnan(s._st[S_T_PREV]) else s._st[S_T_PREV],
                      doc="Time of the last call, s (None before the first).")
    feature_lost = property(lambda s: bool(s._st[S_LOST]),
                            doc="Whether the last measurement had no pixel.")

    # ------------------------------------------------------------------ step
    def _store_image(self, t: float, z) -> None:
        """Store the measured image at t if one is due (eq. 35), after the step's law: it enters
        theta-hat's update from the next period on (the implicit update's cache is dropped) and
        the trace of this one."""
        if self.adapt and self.store.due(t):
            y = self._image_pixels(z)
            if y is None:
                return
            R = euler_to_R(z[6], z[7], z[8])
            if self.store.maybe_store(t, R, z[0:3].copy(), y):
                self._st[S_MINV_DT] = math.nan
                self._st[S_N_IMAGES] = len(self.store.Ws)
                self._W0[:] = self.store.Ws[0][:2]
                e1 = self._W0 @ self.theta
                self._out[O_E_NORM] = self.store.e_norm(self.theta)
                self._out[O_E1_U], self._out[O_E1_V] = e1

    def _image_pixels(self, z):
        """The pixel an image would store (2,), px, or None while the feature is out of view."""
        return z[12:14].copy() if z[14] >= 0.5 else None

    def _learn(self, t: float, z) -> None:
        """The learning estimator (EstimatorOptions.learning): add the measurement at t to the
        least-squares problem and move theta-hat (in place: the kernel holds the array) towards
        its solution, theta += (1 - exp(-learn_period / learn_tau_s)) (theta_LS - theta)."""
        lr = self._learner
        lr.sample(t, euler_to_R(z[6], z[7], z[8]), z[0:3].copy(), z[12:14].copy())
        tau = self.cfg.estimator.learn_tau_s
        a = 1.0 if tau <= 0.0 else -math.expm1(-lr.period / tau)
        self.theta += a * (lr.target - self.theta)

    def _kernel_args(self) -> tuple:
        """The kernel's arguments after (t, z): the state and parameter arrays (updated in place)."""
        return (self._st, self._prm, self._KK, self._I, self._Pinv, self.theta, self._rhs,
                self._Linv, self.store.H, self._Minv, self.store.G, self._W0, self._out)

    def step(self, t: float, meas: Measurement) -> Command:
        """One control period: integrate the states to t, return the command for [t, t+h)."""
        return self.step_packed(t, pack_measurement(meas, self._z))

    def step_packed(self, t: float, z: np.ndarray) -> Command:
        """``step`` for a measurement already packed as z (15,) float64 (types.MEASUREMENT_LAYOUT:
        the loops' fast path, no Measurement object)."""
        if self._args is None:
            self._args = self._kernel_args()
        self._kernel(float(t), z, *self._args)
        self._store_image(t, z)
        lr = self._learner
        if lr is not None:
            if z[14] < 0.5:
                lr.drop_window()
            else:
                if lr.average:
                    lr.accumulate(euler_to_R(z[6], z[7], z[8]), z[0:3], z[12:14])
                if lr.due(t):
                    self._learn(t, z)
        o = self._out
        return Command(u=float(o[O_U]), tau=o[O_TAU_X:O_TAU_Z + 1].copy(),
                       rates_sp=o[O_WD_P:O_WD_R + 1].copy())

    def warm_up(self) -> None:
        """Step twice on a level, at-rest measurement at the desired pixel, then :meth:`reset`:
        the compiled kernels' machine code is loaded (or compiled) now, not in the first control
        period of a real-time link (a controller process answers its first state in time)."""
        m = Measurement(t=0.0, pos_ned=np.array([0.0, 0.0, self.cfg.targets.z_bar]),
                        vel_ned=np.zeros(3), euler=np.zeros(3), rates_body=np.zeros(3),
                        pixel=np.array(self.cfg.targets.y_d, float))
        self.step(0.0, m)
        self.step(0.002, m)
        self.reset()

    # ------------------------------------------------------------------ diagnostics
    def trace(self) -> tuple[float, float, float, float]:
        """The per-step logged subset of :meth:`diagnostics`, cheap enough for every step.

        Returns (theta_hat_norm, e_norm px m, e1_u, e1_v); e1 is NaN before the first stored image.
        """
        o = self._out
        return (float(o[O_TH_NORM]), float(o[O_E_NORM]), float(o[O_E1_U]), float(o[O_E1_V]))

    def diagnostics(self) -> dict:
        """State for logging.

        Keys: theta_hat (n_params,), theta_hat_norm, e_norm (|stacked e_j|, eq. 35, px m),
        e1 (2,) e_j of the first stored image or None, n_images, u N, du N/s, ddu N/s^2,
        with the learning estimator learn_samples and learn_cost (its least-squares cost), and
        after the first step image_error_px, delta1, delta2_norm .. delta4_norm, eps3 rad,
        eps4 rad/s, kappa, U1, U2.
        """
        th = self.theta[self._free]
        out = dict(theta_hat=th.copy(), theta_hat_norm=float(np.linalg.norm(th)),
                   e_norm=self.store.e_norm(self.theta), n_images=len(self.store.Ws),
                   e1=(self.store.Ws[0] @ self.theta if self.store.Ws else None),
                   u=float(self.u), du=float(self.du), ddu=float(self.ddu))
        if self._learner is not None:
            out.update(learn_samples=self._learner.n_samples, learn_cost=float(self._learner.cost))
        if self.t_prev is not None:
            o = self._out
            out.update(image_error_px=math.hypot(o[O_DY_U], o[O_DY_V]), delta1=float(o[O_D1]),
                       delta2_norm=float(o[O_D2]), delta3_norm=float(o[O_D3]),
                       delta4_norm=float(o[O_D4]), eps3=float(o[O_E3]), eps4=float(o[O_E4]),
                       kappa=float(o[O_KAPPA]), U1=float(o[O_U1]), U2=float(o[O_U2]))
        return out
