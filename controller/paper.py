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
from .backstepping import Chain, _mtv, _mv, euler_to_R_list, rate_law, torque_law
from .config import ControllerConfig
from .types import Command, Measurement


class PaperController:
    """Adaptive IBVS of the paper.  See module docstring; cfg : ControllerConfig."""

    def __init__(self, cfg: ControllerConfig):
        self.cfg = cfg
        veh, g = cfg.vehicle, cfg.gains
        self._m, self._g = veh.m, veh.g
        self._I, self._Pinv = veh.I.tolist(), np.linalg.inv(veh.P).tolist()
        self._c1, self._c2 = veh.c1, veh.c2
        self._K1, self._K2 = np.asarray(g.K1, float), np.asarray(g.K2, float)
        self._K1r, self._K2r = np.asarray(g.K1_rate, float), np.asarray(g.K2_rate, float)
        self._KK = np.vstack([self._K1, self._K2, self._K1r, self._K2r])      # (8, 2)
        eo = cfg.estimator
        if cfg.variant == "ibvs-calibrated":
            cam = cfg.true_camera
            if cam is None:
                raise ValueError("ibvs-calibrated needs cfg.true_camera")
            theta0_39 = cm.theta_from_N(cam.N(True), cam.feature)
            self.adapt = False
        else:
            if cfg.theta0 is None:
                raise ValueError(f"variant {cfg.variant!r} needs cfg.theta0")
            theta0_39 = cm.to39(cfg.theta0)
            self.adapt = cfg.variant == "paper"
            if np.asarray(cfg.theta0).size != eo.n_params:
                raise ValueError(f"theta0 has {np.asarray(cfg.theta0).size} entries but "
                                 f"estimator.n_params = {eo.n_params}")
        self.n_params = np.asarray(cfg.theta0).size if cfg.theta0 is not None else 38
        if self.n_params == 39:
            self._free = np.arange(39)
        else:
            self._free = cm.FREE38
        self._theta0_39 = theta0_39
        self._set_Linv(est.lambda_inverse(eo, theta0_39[self._free]))
        self.store = est.ImageStore(g.K5, eo.n_images, eo.image_period, eo.image_policy)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self):
        """Back to the state before the first call."""
        self.theta = self._theta0_39.copy()
        self.t_prev = None
        self.u = self._m * self._g
        self.du = 0.0
        self.ddu = 0.0
        self._thdot = None                     # explicit part of Lambda theta' (39,)
        self.feature_lost = False
        self._D0 = None
        self._cache_key = None
        self.store.reset()
        self._diag = ()

    def _integrate(self, dt: float):
        if self.cfg.mode == "rate":
            self.u += self.du * dt             # u' = u'_d (first-order extension, rate mode)
        else:
            self.u += self.du * dt + 0.5 * self.ddu * dt * dt   # eq. 19, u'' held over dt
            self.du += self.ddu * dt
        if self.adapt and self._thdot is not None:
            self._integrate_theta(dt)

    def _set_Linv(self, linv_free):
        """Diagonal of Lambda^-1 on the full 39-vector; 0 on n33 when it is fixed (38 params),
        so every update runs on theta39 without index gymnastics and n33 stays exactly 1."""
        self._Linv = np.zeros(39)
        self._Linv[self._free] = linv_free

    def _integrate_theta(self, dt: float):
        """eq. 37 over dt: explicit for the Y_p^T o and potential terms (self._thdot, computed at
        the previous call), backward Euler for the stiff sum_j W_j^T K5 e_j = H39 theta39 (the
        38-parameter offset is the n33 column of H39, kept exactly since theta39[n33] = 1)."""
        L = self._Linv
        if not self.store.Ws:
            self.theta += dt * L * self._thdot
            return
        if self.cfg.estimator.integrator == "euler":
            self.theta += dt * L * (self._thdot - self.store.H @ self.theta)
            return
        key = (round(dt, 12), self.store.version)
        if key != self._cache_key:                            # backward Euler on the stiff part
            self._Minv = np.linalg.inv(np.eye(39) + dt * L[:, None] * self.store.H)
            self._cache_key = key
        self.theta = self._Minv @ (self.theta + dt * L * self._thdot)
        if self.n_params == 38:
            self.theta[cm.I_N33] = 1.0                        # exact (row is e_33 up to rounding)

    # ------------------------------------------------------------------ step
    def _read(self, t: float, meas: Measurement):
        """Integrate to t and unpack the measurement (shared by the variants)."""
        if self.t_prev is not None:
            dt = t - self.t_prev
            if dt > 0.0:
                self._integrate(dt)
        self.t_prev = t
        self.feature_lost = meas.pixel is None
        y = self.cfg.targets.y_d if self.feature_lost else np.asarray(meas.pixel, float)
        euler = np.asarray(meas.euler, float)
        Rl = euler_to_R_list(*euler.tolist())
        return (np.asarray(meas.pos_ned, float), np.asarray(meas.vel_ned, float), euler,
                np.asarray(meas.rates_body, float), y, Rl, np.array(Rl))

    def _kappa(self, R, xi, y):
        """kappa = k3 |theta^T dU1| + k4 |dU2| (eqs. 31, 32), U1 (eq. 36), U2 (option)."""
        gs, eo = self.cfg.gains, self.cfg.estimator
        U1, dU1, th_dU1 = est.U1_and_grad(self.theta, gs.alpha1, gs.beta1,
                                          1.0 if self.n_params == 38 else 0.0)   # eq. 36
        U2, dU2, n2 = 0.0, None, 0.0
        if eo.u2 == "det_barrier":
            if self._D0 is None:
                _, _, self._D0 = est.det_barrier(self.theta, R, xi, y, 1.0, 1.0)
            U2, g39, _ = est.det_barrier(self.theta, R, xi, y, eo.u2_rho, self._D0)
            dU2 = g39                                         # n33 entry masked by Lambda^-1
            g_free = g39[self._free]                          # norm over the estimated entries
            n2 = float(np.sqrt(g_free @ g_free))
        elif eo.u2 != "none":
            raise ValueError(f"unknown u2 {eo.u2!r}")
        return gs.k3 * abs(th_dU1) + gs.k4 * n2, U1, dU1, U2, dU2

    def step(self, t: float, meas: Measurement) -> Command:
        """One control period: integrate the states to t, return the command for [t, t+h)."""
        xi, v, euler, w, y, Rl, R = self._read(t, meas)
        if self.adapt and meas.pixel is not None and self.store.maybe_store(t, R, xi, y):
            self._cache_key = None
        A = cm.interaction_matrix(self.theta, R, xi, y)               # A-hat (eq. 6)
        dy = y - self.cfg.targets.y_d                                 # eq. 30
        G = (self._KK @ dy).reshape(4, 2)                             # K1, K2, K1r, K2r times Dy
        g1, g2 = G[0], G[1]
        AG = (A.T @ G.T).tolist()               # AG[c][i] = A(:, c+1) . G[i], (6, 4)
        c3, c4, c5, c6 = AG[2], AG[3], AG[4], AG[5]
        sec = math.cos(euler[0]) / math.cos(euler[1])
        img3 = _mv(Rl, (c5[0], -c4[0], c3[0]))  # R A1^T K1 Dy, A1 = [A5, -A4, A3] (eq. 33)
        img_yaw = sec * c6[1]                   # cos(phi) sec(theta) A2^T K2 Dy, A2 = A6
        img3r = _mv(Rl, (c5[2], -c4[2], c3[2]))  # rate-mode image terms (K1_rate, K2_rate)
        img_yawr = sec * c6[3]
        if self.adapt:
            kappa, U1, dU1, U2, dU2 = self._kappa(R, xi, y)
        else:
            kappa, U1, dU1, U2, dU2 = 0.0, 0.0, None, 0.0, None
        tg = self.cfg.targets
        ch = Chain(xi, v, Rl, w, euler, self.u, self.du, self._m, self._g, tg.z_bar, tg.psi_bar)
        ddu, tt, tau = torque_law(ch, img3, img_yaw, kappa, self._I, self._Pinv, self._c1,
                                  self._c2)
        wd, du_d = rate_law(ch, img3r, img_yawr)
        self.ddu = ddu
        if self.cfg.mode == "rate":
            self.du = du_d
        if self.adapt:
            self._thdot = self._estimator_rhs(R, xi, y, sec, ch, g1, g2, dU1, dU2)
        self._diag = (dy, ch, kappa, U1, U2)
        return Command(u=float(self.u), tau=tau, rates_sp=wd)

    def _estimator_rhs(self, R, xi, y, sec, ch, g1, g2, dU1, dU2):
        """Explicit part of eq. 37 on theta39 (the e_j term is added in _integrate_theta)."""
        h = _mtv(ch.R, ch.d4)                                 # R^T delta4
        Om = np.empty((2, 6))                                 # weights on A: cols A3, A4, A5, A6
        Om[:, :2] = 0.0
        Om[:, 2:5] = np.multiply.outer(g1, (h[2], -h[1], h[0]))
        Om[:, 5] = g2 * (sec * ch.e4)
        rhs = cm.functional_A(Om, R, xi, y)                   # Y_p^T o (eq. 37), sign: -(-)
        if dU1 is not None or dU2 is not None:
            d4 = ch.d4
            o2 = d4[0] * d4[0] + d4[1] * d4[1] + d4[2] * d4[2] + ch.e4 * ch.e4   # |o|^2
            if dU1 is not None:
                rhs = rhs - dU1 * o2
            if dU2 is not None:
                rhs = rhs - dU2 * o2
        return rhs

    # ------------------------------------------------------------------ diagnostics
    def trace(self) -> tuple[float, float, float, float]:
        """The per-step logged subset of :meth:`diagnostics`, cheap enough for every step.

        Returns (theta_hat_norm, e_norm px m, e1_u, e1_v); e1 is NaN before the first stored image.
        """
        th = self.theta[self._free]
        e1 = self.store.Ws[0] @ self.theta if self.store.Ws else (math.nan, math.nan)
        return (math.sqrt(float(th @ th)), self.store.e_norm(self.theta), float(e1[0]), float(e1[1]))

    def diagnostics(self) -> dict:
        """State for logging.

        Keys: theta_hat (n_params,), theta_hat_norm, e_norm (|stacked e_j|, eq. 35, px m),
        e1 (2,) e_j of the first stored image or None, n_images, u N, du N/s, ddu N/s^2, and
        after the first step image_error_px, delta1, delta2_norm .. delta4_norm, eps3 rad,
        eps4 rad/s, kappa, U1, U2.
        """
        th = self.theta[self._free]
        out = dict(theta_hat=th.copy(), theta_hat_norm=float(np.linalg.norm(th)),
                   e_norm=self.store.e_norm(self.theta), n_images=len(self.store.Ws),
                   e1=(self.store.Ws[0] @ self.theta if self.store.Ws else None),
                   u=float(self.u), du=float(self.du), ddu=float(self.ddu))
        if self._diag:
            dy, ch, kappa, U1, U2 = self._diag[:5]
            out.update(image_error_px=float(np.linalg.norm(dy)), delta1=float(ch.d1),
                       delta2_norm=float(np.linalg.norm(ch.d2)),
                       delta3_norm=float(np.linalg.norm(ch.d3)),
                       delta4_norm=float(np.linalg.norm(ch.d4)), eps3=float(ch.e3),
                       eps4=float(ch.e4), kappa=float(kappa), U1=float(U1), U2=float(U2))
        return out
