"""The paper's adaptive law on several feature points (variants "paper-points", issue 18).

One unknown camera matrix N (3x4, n33 = 1) shared by n ground points x_1 .. x_n: every point's
parameter vector theta_i of eq. 7 is a selection S_i of one stacked vector Theta
(camera_model, "Several points": the 27 products n_kj x_i,l of each point, then N's 12 entries;
27 n + 11 estimated entries with n33 fixed).  Per visible point i, A_i = A(theta_i, R, xi, y_i)
(eq. 6) and Dy_i = y_i - y_d,i; the torque law (eqs. 31, 32) takes the *mean* over the visible
points of the paper's single-point image terms,

    img3    = (1/n_v) sum_i R A1_i^T K1 Dy_i,                   A1 = [A5, -A4, A3]
    img_yaw = (1/n_v) sum_i cos(phi) sec(theta) A2_i^T K2 Dy_i,  A2 = A6

so n = 1 is the paper exactly and n points do not multiply the loop gain by n (the paper's law
is gain-critical: +30 % on theta-hat already diverges with one point).  Eq. 37 runs on Theta with
the matching weights:

    Lambda Theta' = (1/n_v) sum_i S_i^T Y_p,i^T o - H Theta - (dU1 + dU2) |o|^2,
    H = sum_j sum_i S_i^T W_ji^T K5 W_ji S_i   (every stored image holds all n points),

U1 (eq. 36) on Theta (|Theta|^2 of the estimated entries), U2 (the det barrier, if on) the mean
of the per-point barriers rho D0_i / det(A_p,i A_p,i^T) (a stacked det(A_p A_p^T) of 2n rows
would vanish for n >= 3: rank 4), the e_j term by backward Euler as for one point
(paper.integrate_theta).  H is *not* divided by n: each point is one more measurement of the
same N, as one more image is.  Yaw and height for n >= 2: the chain's z_bar and psi_bar move
with the similarity of the point sets on the ground plane exactly as in "partitioned"
(partitioned.outer_rates, with N3-hat from Theta's N part); n = 1 holds them (the paper).

A point out of view drops out of the means (and of U2); the targets move and images are stored
only while all points are in view; with none in view the image terms vanish (the paper's
feature-lost hold).  The learning estimator (EstimatorOptions.learning) is not available here.
Units: SI, px; shapes per function.  Pure math, no I/O.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from . import camera_model as cm
from . import estimator as est
from .backstepping import _mtv
from .jit import njit
from .paper import (P_ADAPT, P_ALPHA1, P_BETA1, P_FIXED_SQ, P_K3, P_K4, P_N38, P_U2_DET,
                    P_U2_RHO, S_HAVE_RHS, S_N_IMAGES, PaperController, add_potentials, advance,
                    chain_command, image_terms, regressor_weights, report)
from .partitioned import PartitionedController
from .types import Command


@njit
def paper_points_step(t, z, st, prm, KK, I, Pinv, theta, rhs, Linv, H, Minv, G, W0, out,
                      pix, vis, sel, yd, d0):
    """One control period of the stacked law (module docstring), as paper.paper_step.

    Parameters (after paper_step's)
    ----------
    pix : ndarray, shape (n, 2)
        Every point's pixel, px (rows of points out of view are not read).
    vis : ndarray, shape (n,)
        1.0 where the point is in view, 0.0 where not.
    sel : ndarray of int64, shape (n, 39)
        S_i (camera_model.points_selection).
    yd : ndarray, shape (n, 2)
        The desired image, px.
    d0 : ndarray, shape (n,)
        D0_i of the U2 barrier (NaN until the point's first visible step).
    """
    xi, v, euler, w, _, R = advance(t, z, st, prm, theta, rhs, Linv, H, Minv)
    n = pix.shape[0]
    nv = 0
    for i in range(n):
        if vis[i] > 0.5:
            nv += 1
    wgt = 1.0 / nv if nv > 0 else 0.0
    sec = math.cos(euler[0]) / math.cos(euler[1])
    s3 = np.zeros(3)
    s3r = np.zeros(3)
    s_yaw = s_yawr = dym0 = dym1 = 0.0
    Gks = np.zeros((n, 4, 2))
    for i in range(n):
        if vis[i] < 0.5:
            continue
        A = cm._interaction_matrix(theta[sel[i]], R, xi, pix[i])       # A-hat_i (eq. 6)
        dy0, dy1 = pix[i, 0] - yd[i, 0], pix[i, 1] - yd[i, 1]          # eq. 30, per point
        Gk, a3, ayaw, a3r, ayawr = image_terms(A, dy0, dy1, KK, R, sec)
        Gks[i] = Gk
        for c in range(3):
            s3[c] += a3[c]
            s3r[c] += a3r[c]
        s_yaw += ayaw
        s_yawr += ayawr
        dym0 += dy0
        dym1 += dy1
    img3 = (s3[0] * wgt, s3[1] * wgt, s3[2] * wgt)
    img3r = (s3r[0] * wgt, s3r[1] * wgt, s3r[2] * wgt)
    img_yaw, img_yawr = s_yaw * wgt, s_yawr * wgt
    adapt = prm[P_ADAPT] != 0.0
    kappa = U1 = U2 = c1 = n2 = 0.0
    dU2 = np.zeros(theta.size)
    if adapt:                                        # kappa = k3 |Theta^T dU1| + k4 |dU2|
        nsq = theta @ theta - prm[P_FIXED_SQ]
        U1, c1 = est.u1_coef(nsq, prm[P_ALPHA1], prm[P_BETA1])
        if prm[P_U2_DET] != 0.0:
            for i in range(n):
                if vis[i] < 0.5:
                    continue
                th = theta[sel[i]]
                if math.isnan(d0[i]):
                    d0[i] = est.det_barrier(th, R, xi, pix[i], 1.0, 1.0)[2]
                u2, g2, _ = est.det_barrier(th, R, xi, pix[i], prm[P_U2_RHO], d0[i])
                U2 += wgt * u2
                for k in range(39):
                    dU2[sel[i, k]] += wgt * g2[k]
            fixed = dU2[theta.size - 2] ** 2 if prm[P_N38] != 0.0 else 0.0     # n33: N is last
            n2 = math.sqrt(dU2 @ dU2 - fixed)
        kappa = prm[P_K3] * abs(c1 * nsq) + prm[P_K4] * n2
    ch = chain_command(xi, v, R, w, euler, st, prm, img3, img_yaw, img3r, img_yawr, kappa, I, Pinv,
                       out)
    if adapt:                                        # explicit part of eq. 37 on Theta
        h = _mtv(R, ch.d4)
        rhs[:] = 0.0
        for i in range(n):
            if vis[i] < 0.5:
                continue
            r = cm._functional_A(regressor_weights(Gks[i], h, sec * ch.e4), R, xi, pix[i])
            for k in range(39):
                rhs[sel[i, k]] += wgt * r[k]         # S_i^T Y_p,i^T o / n_v
        add_potentials(rhs, theta, c1, dU2, ch)
        st[S_HAVE_RHS] = 1.0
    report(out, ch, dym0 * wgt, dym1 * wgt, kappa, U1, U2, theta, G, W0, st[S_N_IMAGES],
           prm[P_N38] != 0.0)


class PaperPointsCore(PaperController):
    """The stacked law's state and kernel (the inner chain of :class:`PaperPointsController`).

    ``theta`` is the full stacked Theta (27 n + 12,); ``cfg.theta0`` its 27 n + 11 estimated
    entries (``estimator.n_params`` = 38, n33 = 1) or all 27 n + 12 (39).  Steps through
    :meth:`step_pixels`.
    """

    _kernel = staticmethod(paper_points_step)

    def __init__(self, cfg):
        if cfg.estimator.learning != "none":
            raise ValueError(f"variant {cfg.variant!r} has no learning estimator "
                             f"(estimator.learning = {cfg.estimator.learning!r})")
        self.points_d = np.ascontiguousarray(cfg.targets.points_d, dtype=float)
        self.n_points = len(self.points_d)
        self._sel = cm.points_selection(self.n_points)
        super().__init__(cfg)

    def _initial_estimate(self, cfg):
        """Theta-hat(0) (27 n + 12,) from cfg.theta0; adapted for "paper-points"."""
        n = self.n_points
        if cfg.theta0 is None:
            raise ValueError(f"variant {cfg.variant!r} needs cfg.theta0")
        size = np.asarray(cfg.theta0).size
        want = cm.points_size(n) - (cfg.estimator.n_params == 38)
        if size != want:
            raise ValueError(f"theta0 has {size} entries but {n} points with estimator.n_params = "
                             f"{cfg.estimator.n_params} need {want} (27 n + {want - 27 * n})")
        self.n_params = cfg.estimator.n_params
        self._free = cm.points_free(n, self.n_params)
        return cm.points_full(cfg.theta0, n), cfg.variant == "paper-points"

    def _image_store(self) -> est.ImageStore:
        """Stored images of all n points: stacked W_j (2 n, 27 n + 12), K5 per point."""
        eo, n = self.cfg.estimator, self.n_points
        return est.ImageStore(np.kron(np.eye(n), self.cfg.gains.K5), eo.n_images, eo.image_period,
                              eo.image_policy, functools.partial(cm.W_points, sel=self._sel),
                              cm.points_size(n))

    def reset(self):
        """Back to the state before the first call."""
        super().reset()
        self._pix = np.zeros((self.n_points, 2))
        self._vis = np.zeros(self.n_points)
        self._d0 = np.full(self.n_points, math.nan)

    def _kernel_args(self) -> tuple:
        return super()._kernel_args() + (self._pix, self._vis, self._sel, self.points_d, self._d0)

    def step_pixels(self, t: float, z: np.ndarray, pixels: np.ndarray, visible: np.ndarray) -> Command:
        """One control period on n points.

        Parameters
        ----------
        t : float
            Time, s.
        z : ndarray, shape (15,)
            The packed measurement (its pixel entries are not read; not modified).
        pixels : ndarray, shape (n, 2)
            px, in the order of ``targets.points_d``.
        visible : ndarray of bool, shape (n,)
        """
        self._pix[:] = pixels
        self._vis[:] = visible
        zc = np.array(z, float)
        zc[14] = 1.0 if self._vis.any() else 0.0
        return self.step_packed(t, zc)

    def _image_pixels(self, z):
        """Every point's pixel (n, 2) for a stored image, or None unless all are in view."""
        return self._pix.copy() if self._vis.all() else None


class PaperPointsController(PartitionedController):
    """Variants "paper-points" (Theta adapted by eq. 37) and "paper-points-noadapt" (frozen).

    Parameters
    ----------
    cfg : controller.ControllerConfig
        ``targets.points_d`` (n, 2) px, n >= 1 (the desired image, in the FMU's point order);
        ``theta0`` the stacked estimate (27 n + 11,) (run_core.scenario builds it:
        scenario_camera.initial_theta_points); gains, estimator as for "paper"; ``partitioned``
        the outer loops (n >= 2).
    """

    min_points = 1

    def _make_inner(self, cfg):
        return PaperPointsCore(cfg)

    def _outer(self, dt, z, pixels, depth) -> None:
        """n >= 2: the similarity of the point sets moves z_bar, psi_bar (as "partitioned")."""
        if len(self.points_d) >= 2:
            super()._outer(dt, z, pixels, depth)

    def _inner_step(self, t, z, pixels, visible) -> Command:
        return self.inner.step_pixels(t, z, pixels, visible)
