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

import numpy as np

from . import estimator as est
from .backstepping import Chain, _mtv, _mv, euler_to_R_list, rate_law, torque_law
from .paper import PaperController
from .types import Command, Measurement

_Z3 = np.zeros(3)


def cfg_tracks(cfg) -> bool:
    """Whether the de-rotation tracks a reference tilt (RobustOptions.derotate_track_s > 0)."""
    return cfg.robust.derotate and cfg.robust.derotate_track_s > 0.0


class RobustController(PaperController):
    """The robust variant (module docstring).  cfg : ControllerConfig with variant "robust"."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.adapt = bool(cfg.robust.adapt)
        if self.adapt:
            from dataclasses import replace
            self._set_Linv(est.lambda_inverse(replace(cfg.estimator, lambda_mode="per_parameter"),
                                              self._theta0_39[self._free]))

    def reset(self):
        super().reset()
        self.f = [(0.0, 0.0, 0.0)] * 3                      # r_f, r_f', r_f'' (NED, floats)
        self.f3 = (0.0, 0.0, 0.0)
        self._cam_version = None
        self.ie = (0.0, 0.0)            # integral of the virtual image error, px s (image_integral_s)
        self._e = (math.inf, math.inf)  # the last virtual image error, px, and whether it may integrate
        self._e_integrates = False
        self._tilt = (0.0, 0.0)         # the last measured roll, pitch, rad
        #: (phi, theta) the de-rotation is relative to, rad: level until the final approach
        self.tilt_ref = (0.0, 0.0) if cfg_tracks(self.cfg) else None

    def _integrate(self, dt: float):
        super()._integrate(dt)
        f0, f1, f2 = self.f
        f3, h2 = self.f3, 0.5 * dt * dt
        self.f = [tuple(f0[i] + dt * f1[i] + h2 * f2[i] for i in range(3)),
                  tuple(f1[i] + dt * f2[i] for i in range(3)),
                  tuple(f2[i] + dt * f3[i] for i in range(3))]
        if self.adapt:
            self._cam_version = None
        ro = self.cfg.robust
        near = math.hypot(*self._e) < ro.bias_gate_px
        if ro.image_integral_s > 0.0 and self._e_integrates and near:
            self.ie = (self.ie[0] + dt * self._e[0], self.ie[1] + dt * self._e[1])
        if ro.derotate_track_s > 0.0 and near and not self.feature_lost:
            a = min(1.0, dt / ro.derotate_track_s)
            self.tilt_ref = tuple(r + a * (m - r) for r, m in zip(self.tilt_ref, self._tilt))

    def _camera_lists(self):
        """N-hat pieces as nested float lists, recomputed only when theta-hat changes."""
        if self._cam_version is None:
            N = self.theta[27:].reshape(3, 4)
            self._N = N.tolist()
            self._N3 = N[:, :3].tolist()
            self._N3inv = np.linalg.inv(N[:, :3]).tolist()
            self._Q3 = self.theta[18:27].reshape(3, 3).tolist()     # Q[2, a, l] = n_3a x_l
            self._cam_version = 1

    def _reference(self, Rl, xi, y, psi):
        """Velocity reference r (3,) NED m/s and the virtual pixel y_v (2,) (module doc)."""
        ro = self.cfg.robust
        self._camera_lists()
        N, N3, Q3 = self._N, self._N3, self._Q3
        cp, sp = math.cos(psi), math.sin(psi)
        Rp = ((cp, -sp, 0.0), (sp, cp, 0.0), (0.0, 0.0, 1.0))         # Rz(psi)
        y0, y1 = float(y[0]), float(y[1])
        if ro.derotate:
            q = _mv(self._N3inv, (y0, y1, 1.0))                       # N3^-1 [y; 1]
            q = _mtv(Rp, _mv(Rl, q))                                  # R_tilt = Rz^T R
            if self.tilt_ref is not None:                             # relative to the reference tilt
                q = _mtv(euler_to_R_list(self.tilt_ref[0], self.tilt_ref[1], 0.0), q)
            hv = _mv(N3, q)
            yv0, yv1 = hv[0] / hv[2], hv[1] / hv[2]
        else:
            yv0, yv1 = y0, y1
        # eq. 6 at the virtual level camera, v_x, v_y columns: A_t = -(N[:2, :2] - y_v n3[:2])
        a00, a01 = -(N[0][0] - yv0 * N[2][0]), -(N[0][1] - yv0 * N[2][1])
        a10, a11 = -(N[1][0] - yv1 * N[2][0]), -(N[1][1] - yv1 * N[2][1])
        # virtual-camera depth cz_hat = n3^T [Rz^T (x - xi); 1] from the products (eq. 7)
        x0, x1, x2 = float(xi[0]), float(xi[1]), float(xi[2])
        cz = N[2][3]
        for a in range(3):
            cz += Rp[0][a] * Q3[a][0] + Rp[1][a] * Q3[a][1] + Rp[2][a] * Q3[a][2] - N[2][a] * (
                Rp[0][a] * x0 + Rp[1][a] * x1 + Rp[2][a] * x2)
        yd = self.cfg.targets.y_d
        e0, e1 = yv0 - float(yd[0]), yv1 - float(yd[1])
        self._e = (e0, e1)
        if ro.image_integral_s > 0.0:                                 # PI image loop
            e0, e1 = e0 + self.ie[0] / ro.image_integral_s, e1 + self.ie[1] / ro.image_integral_s
        g = -ro.k_img * cz / (a00 * a11 - a01 * a10)
        r0, r1 = g * (a11 * e0 - a01 * e1), g * (-a10 * e0 + a00 * e1)
        spd = math.hypot(r0, r1)
        self._e_integrates = spd <= ro.v_max                          # anti-windup: not while saturated
        if spd > ro.v_max:
            r0, r1 = r0 * ro.v_max / spd, r1 * ro.v_max / spd
        return (cp * r0 - sp * r1, sp * r0 + cp * r1, 0.0), (yv0, yv1)

    def step(self, t: float, meas: Measurement) -> Command:
        """One control period (see PaperController.step)."""
        xi, v, euler, w, y, Rl, R = self._read(t, meas)
        if self.tilt_ref is not None:
            self._tilt = (float(euler[0]), float(euler[1]))
        if self.adapt and meas.pixel is not None and self.store.maybe_store(t, R, xi, y):
            self._cache_key = None
        r, yv = self._reference(Rl, xi, y, float(euler[2]))
        if self.feature_lost:                                 # hold: zero velocity reference
            r = (0.0, 0.0, 0.0)
            self._e_integrates = False
        wf = self.cfg.robust.filter_w
        w3, w2 = wf ** 3, 3.0 * wf * wf
        f0, f1, f2 = self.f
        self.f3 = tuple(w3 * (r[i] - f0[i]) - w2 * f1[i] - 3.0 * wf * f2[i] for i in range(3))
        tg = self.cfg.targets
        ch = Chain(xi, v, Rl, w, euler, self.u, self.du, self._m, self._g, tg.z_bar, tg.psi_bar,
                   ref=(f0, f1, f2, self.f3))
        ddu, tt, tau = torque_law(ch, _Z3, 0.0, 0.0, self._I, self._Pinv, self._c1, self._c2)
        wd, du_d = rate_law(ch, _Z3, 0.0)
        self.ddu = ddu
        if self.cfg.mode == "rate":
            self.du = du_d
        if self.adapt:
            self._thdot = np.zeros(39)                        # only the e_j term (implicit)
        self._diag = (y - tg.y_d, ch, 0.0, 0.0, 0.0, np.array(yv), np.array(r))
        return Command(u=float(self.u), tau=tau, rates_sp=wd)

    def diagnostics(self) -> dict:
        """PaperController.diagnostics plus the virtual pixel y_v and the velocity reference."""
        out = super().diagnostics()
        if self._diag:
            out["virtual_pixel"] = self._diag[5].copy()
            out["velocity_ref_ned"] = self._diag[6].copy()
            out["virtual_image_error_px"] = float(np.linalg.norm(self._diag[5] -
                                                                 self.cfg.targets.y_d))
        return out
