"""On-line estimator of theta_p (paper eqs. 35-37): stored images, potentials U1, U2, Lambda.

eq. 37:  theta' = -Lambda^-1 { -Y_p^T o + sum_j W_j^T K5 e_j + (dU1 + dU2) |o|^2 },
         o = [delta4; eps4],  Y_p^T = [Y1^T R^T, cos(phi) sec(theta) Y2^T].

Resolutions (docs/model.md, "Estimator gaps and resolutions", EstimatorOptions):

* All regressors are exactly linear in theta39 (camera_model).  With 38 parameters (n33 = 1)
  ``e_j = W_j[:, free] theta38 + W_j[:, n33]`` (affine offset, exact); the sum over images is
  kept as ``sum_j W_j^T K5 e_j = H39 theta39`` with ``H39 = sum_j W_j^T K5 W_j`` (39x39, updated
  once per stored image, "stacked once per stored image") and the update runs on theta39 with
  Lambda^-1 = 0 on n33 (PaperController._set_Linv): the offsets are exact by construction.
* The e_j term is stiff (|Lambda^-1 H| reaches 1e4-1e5 1/s with lambda = 1e3); it is integrated
  implicitly (backward Euler, a 38x38 matrix inverse cached per (dt, image set)); the rest of
  eq. 37 explicitly.  ``integrator="euler"`` integrates everything explicitly (as printed).
* U1 (eq. 36) = 1 / (exp(alpha |theta|^2) - 1 + beta) computed without overflow through
  exp(-alpha |theta|^2).  With |theta| ~ 1.3e5 and alpha1 = 1 the exponent is ~ -1.8e10: U1 and
  its gradient underflow to exactly 0.0 (confirmed; diagnostics()["U1"]), so the k3 term is inert.
* U2 (never written down in the paper): "none" or "det_barrier"
  U2 = rho D0 / D, D = det(A_p A_p^T), A_p = [A5, -A4, A3, A6] (after eq. 42); A_p is affine in
  theta so dD/dtheta = 2 sum (adj(G) A_p) * dA_p/dtheta is exact (camera_model.functional_A).
* The learning estimator (EstimatorOptions.learning, not the paper's; ``Learner`` below)
  replaces eq. 37 by a batch least-squares solution of the stacked e_j over the whole flight,
  with theta constrained to the products of eq. 7 ("structured"): eq. 37 cannot learn theta's
  direction from level flight (docs/controller.md, "The learning estimator").
"""
from __future__ import annotations

import math

import numpy as np

from . import camera_model as cm
from .jit import njit


@njit
def u1_coef(nsq: float, alpha: float, beta: float):
    """U1 (eq. 36) of |theta|^2 = ``nsq`` and c with dU1/dtheta = c theta, overflow-free.

    Returns (U1, c); both are exactly 0.0 when exp(-alpha nsq) underflows (x > ~745).
    """
    q = math.exp(-alpha * nsq)                         # underflows to 0.0 for x > ~745
    if q == 0.0:
        return 0.0, 0.0                                # exact underflow: U1 = dU1 = 0
    den = 1.0 - (1.0 - beta) * q                       # (e^x - 1 + beta) e^-x
    return q / den, -2.0 * alpha * q / (den * den)


def U1_and_grad(theta: np.ndarray, alpha: float, beta: float, fixed_sq: float = 0.0):
    """U1 (eq. 36) and dU1/dtheta, overflow-free.  Returns (U1, grad (n,) or None, theta_p^T grad).

    ``fixed_sq`` is subtracted from |theta|^2 (1.0 when theta is theta39 with n33 = 1 fixed, so
    the norm is that of the 38 estimated entries; the n33 entry of grad is then meaningless and
    masked by Lambda^-1 = 0).  grad is None on exact underflow (U1 = dU1 = 0).
    """
    nsq = float(theta @ theta) - fixed_sq
    U1, coef = u1_coef(nsq, alpha, beta)
    if coef == 0.0:
        return 0.0, None, 0.0
    return U1, coef * theta, coef * nsq


@njit
def det_barrier(theta39, R, xi, y, rho: float, D0: float):
    """U2 = rho D0 / det(A_p A_p^T) and its exact gradient (39,).  Returns (U2, grad, D).

    theta39 (39,), R (3, 3), xi (3,), y (2,) float arrays.
    """
    A = cm._interaction_matrix(theta39, R, xi, y)
    Ap = np.empty((2, 4))
    Ap[:, 0], Ap[:, 1], Ap[:, 2], Ap[:, 3] = A[:, 4], -A[:, 3], A[:, 2], A[:, 5]
    G00 = Ap[0, 0] ** 2 + Ap[0, 1] ** 2 + Ap[0, 2] ** 2 + Ap[0, 3] ** 2
    G11 = Ap[1, 0] ** 2 + Ap[1, 1] ** 2 + Ap[1, 2] ** 2 + Ap[1, 3] ** 2
    G01 = Ap[0, 0] * Ap[1, 0] + Ap[0, 1] * Ap[1, 1] + Ap[0, 2] * Ap[1, 2] + Ap[0, 3] * Ap[1, 3]
    D = G00 * G11 - G01 * G01
    Om = np.zeros((2, 6))                              # dD = sum(Xi * dA_p), Xi = 2 adj(G) A_p
    for c, (col, sgn) in enumerate(((4, 1.0), (3, -1.0), (2, 1.0), (5, 1.0))):
        Om[0, col] = sgn * 2.0 * (G11 * Ap[0, c] - G01 * Ap[1, c])
        Om[1, col] = sgn * 2.0 * (-G01 * Ap[0, c] + G00 * Ap[1, c])
    dD = cm._functional_A(Om, R, xi, y)
    return rho * D0 / D, -rho * D0 / (D * D) * dD, D


class ImageStore:
    """Stored images t_j (eq. 35) as Gram matrices of W_j (2, 39).

    policy "first": keep the first n images, one every ``period`` s; "sliding": the latest n.
    Several points (variant "paper-points"): ``regressor(R, xi, pixels)`` gives the stacked W_j
    (2 n, size) of all points (camera_model.W_points) and K5 is block-diagonal (2 n, 2 n), so
    H = sum_j sum_i S_i^T W_ji^T K5 W_ji S_i.  Default: one point, camera_model.W_matrix, 39.
    """

    def __init__(self, K5, n: int, period: float, policy: str, regressor=None, size: int = 39):
        if policy not in ("first", "sliding"):
            raise ValueError(f"unknown image policy {policy!r}")
        self.K5 = np.asarray(K5, float)
        self.n, self.period, self.policy = int(n), float(period), policy
        self.regressor = regressor or cm.W_matrix
        self.size = int(size)
        self.reset()

    def reset(self):
        self.Ws: list[np.ndarray] = []
        self.times: list[float] = []
        self.H = np.zeros((self.size, self.size))      # sum W^T K5 W
        self.G = np.zeros((self.size, self.size))      # sum W^T W (for |e|)
        self.t_next: float | None = None
        self.version = 0

    def due(self, t: float) -> bool:
        """Whether ``maybe_store`` at t would act (cheap: the per-step check); never again once
        the "first" policy holds its n images."""
        if self.policy == "first" and len(self.Ws) >= self.n:
            return False
        return self.t_next is None or t + 1e-9 >= self.t_next

    def maybe_store(self, t: float, R, xi, y) -> bool:
        """Store the image at t if one is due; returns True when the set changed."""
        if self.t_next is None:
            self.t_next = t
        if t + 1e-9 < self.t_next:
            return False
        self.t_next += self.period * max(1, math.floor((t - self.t_next) / self.period + 1e-9) + 1)
        if len(self.Ws) >= self.n:
            if self.policy == "first":
                return False
            W0 = self.Ws.pop(0)
            self.times.pop(0)
            self.H -= W0.T @ self.K5 @ W0
            self.G -= W0.T @ W0
        W = self.regressor(R, xi, y)
        self.Ws.append(W)
        self.times.append(t)
        self.H += W.T @ self.K5 @ W
        self.G += W.T @ W
        self.version += 1
        return True

    def errors(self, theta39) -> np.ndarray:
        """Stacked e_j (2 s,) for theta39 (eq. 35)."""
        if not self.Ws:
            return np.zeros(0)
        return np.concatenate([W @ theta39 for W in self.Ws])

    def e_norm(self, theta39) -> float:
        """|stacked e_j| through the Gram matrix."""
        return math.sqrt(max(0.0, float(theta39 @ self.G @ theta39)))


def lambda_inverse(opts, theta0: np.ndarray) -> np.ndarray:
    """Diagonal of Lambda^-1 (n,): 1/lam, or gamma (theta0^2 + (floor_rel |theta0|_rms)^2)."""
    if opts.lambda_mode == "scalar":
        return np.full(theta0.size, 1.0 / opts.lam)
    if opts.lambda_mode == "per_parameter":
        rms = math.sqrt(float(theta0 @ theta0) / theta0.size)
        return opts.gamma * (theta0 ** 2 + (opts.floor_rel * rms) ** 2)
    raise ValueError(f"unknown lambda_mode {opts.lambda_mode!r}")


# --------------------------------------------------------------------------- learning estimator
#
# EstimatorOptions.learning (docs/controller.md, "The learning estimator"): a batch least-squares
# solution of the stacked projection errors e_j = W_j theta39 = 0 over *all* regressor samples
# (one every learn_period s while the feature is in view), with a Gaussian prior at theta0, kept
# as a square-root information matrix R (39x39, R^T R = sum_j W_j^T W_j / sigma^2) so that the
# cost is evaluated without the cancellation of theta^T H theta (|theta| ~ 1e5).
#
#   "ls"            the 38 (39) entries of theta free: the linear problem of eq. 35.  From
#                   level, height- and yaw-holding flight R^T is ~constant, so of the nine
#                   products n_kj x_l of row k only ~4 combinations are excited: measured 25 of
#                   38 scaled eigenvalues of H below 1e-12 of the largest after 60 s.
#   "structured"    theta39 = theta(phi) with phi = (N (12, n33 fixed), x (3)): the products of
#                   eq. 7 are products (n_kj x_l), which the linear parameterisation forgets.
#                   14 unknowns, bilinear; Gauss-Newton with step halving on
#                   |R theta(phi)|^2 + |phi - phi0|^2_{P0^-1}.  The attitude changes of the
#                   manoeuvre itself (a few degrees of tilt) make them observable.

PHI_N33 = 10                                    # index of n33 in phi = [N row-major (12), x (3)]


@njit
def structured_theta(phi):
    """theta39 (39,) of phi (15,) = [N (3x4 row-major), x (3,) NED m]: eq. 7 plus n33."""
    out = np.empty(39)
    for k in range(3):
        for j in range(3):
            for l in range(3):
                out[9 * k + 3 * j + l] = phi[4 * k + j] * phi[12 + l]
    for i in range(12):
        out[27 + i] = phi[i]
    return out


@njit
def structured_jacobian(phi):
    """d theta39 / d phi, (39, 15), of ``structured_theta``."""
    J = np.zeros((39, 15))
    for k in range(3):
        for j in range(3):
            for l in range(3):
                J[9 * k + 3 * j + l, 4 * k + j] = phi[12 + l]
                J[9 * k + 3 * j + l, 12 + l] = phi[4 * k + j]
    for i in range(12):
        J[27 + i, i] = 1.0
    return J


def structured_from_theta(theta39: np.ndarray) -> np.ndarray:
    """phi (15,) nearest to theta39 (39,): N read off, x the least-squares fit of the 27
    products Q[k, j, :] = n_kj x (m).  theta39 need not be structured (theta0 of a per-component
    error is not)."""
    theta39 = np.asarray(theta39, float)
    N = theta39[27:].reshape(3, 4)
    Q = theta39[:27].reshape(3, 3, 3)
    n3 = N[:, :3]
    x = np.einsum("kj,kjl->l", n3, Q) / float(np.sum(n3 ** 2))
    return np.concatenate([N.ravel(), x])


@njit
def information_update(Rinfo, W, inv_sigma):
    """Square-root information update: R <- the R of QR([R; W / sigma]).  Rinfo (39, 39) upper
    triangular, in place; W (m, 39) regressor rows (px m per unit theta); inv_sigma 1/(px m)."""
    n = Rinfo.shape[0]
    M = np.empty((n + W.shape[0], n))
    M[:n] = Rinfo
    M[n:] = W * inv_sigma
    _, r = np.linalg.qr(M)
    Rinfo[:, :] = r[:n]


@njit
def w_accumulate(Wsum, R, xi, y):
    """Wsum (2, 39) += W(R, xi, y) of eq. 35 (camera_model.W_matrix), in place."""
    Rt_xi0 = R[0, 0] * xi[0] + R[1, 0] * xi[1] + R[2, 0] * xi[2]
    Rt_xi1 = R[0, 1] * xi[0] + R[1, 1] * xi[1] + R[2, 1] * xi[2]
    Rt_xi2 = R[0, 2] * xi[0] + R[1, 2] * xi[1] + R[2, 2] * xi[2]
    for i in range(2):
        for k in range(3):
            ck = (-1.0 if k == i else 0.0) + (y[i] if k == 2 else 0.0)
            if ck == 0.0:
                continue
            for j in range(3):
                for l in range(3):
                    Wsum[i, 9 * k + 3 * j + l] += ck * R[l, j]
            Wsum[i, 27 + 4 * k] -= ck * Rt_xi0
            Wsum[i, 28 + 4 * k] -= ck * Rt_xi1
            Wsum[i, 29 + 4 * k] -= ck * Rt_xi2
            Wsum[i, 30 + 4 * k] += ck


@njit
def _learn_theta(phi, structured):
    return structured_theta(phi) if structured else phi


@njit
def learn_cost(phi, phi0, p0inv, Rinfo, structured):
    """|R theta(phi)|^2 + sum p0inv (phi - phi0)^2 (dimensionless)."""
    r = Rinfo @ _learn_theta(phi, structured)
    d = phi - phi0
    return r @ r + np.sum(p0inv * d * d)


@njit
def learn_solve(phi, phi0, p0inv, Rinfo, free, structured, iters, max_step):
    """Gauss-Newton iterations (exact Newton for "ls") on ``learn_cost`` over the entries ``free``
    of phi, in place; the normal equations are Jacobi-scaled by the prior's standard deviations
    s, a step is shortened to at most ``max_step`` in that scale (|step / s| <= max_step: a trust
    region, so that the first, poorly informed samples cannot throw the bilinear problem into a
    wrong basin) and then halved (up to 10 times) until the cost does not increase.  Returns the
    cost.

    phi, phi0, p0inv : (p,) with p = 15 (structured) or 39; Rinfo (39, 39); free : int indices;
    max_step : prior standard deviations per iteration (inf = plain Gauss-Newton).
    """
    nf = free.size
    cost = learn_cost(phi, phi0, p0inv, Rinfo, structured)
    for _ in range(iters):
        th = _learn_theta(phi, structured)
        if structured:
            J = np.ascontiguousarray(structured_jacobian(phi)[:, free])
        else:
            J = np.zeros((39, nf))
            for c in range(nf):
                J[free[c], c] = 1.0
        RJ = Rinfo @ J
        r = Rinfo @ th
        s = np.empty(nf)
        for c in range(nf):
            s[c] = 1.0 / math.sqrt(p0inv[free[c]])       # prior standard deviation
        RJs = RJ * s                                      # columns scaled
        A = RJs.T @ RJs
        g = RJs.T @ r
        for c in range(nf):
            A[c, c] += 1.0                                # p0inv * s^2 = 1
            g[c] += s[c] * p0inv[free[c]] * (phi[free[c]] - phi0[free[c]])
        step = np.linalg.solve(A, -g)
        norm = math.sqrt(step @ step)
        if norm > max_step:
            step = step * (max_step / norm)
        step = step * s
        a = 1.0
        accepted = False
        for _ in range(11):
            trial = phi.copy()
            for c in range(nf):
                trial[free[c]] += a * step[c]
            ct = learn_cost(trial, phi0, p0inv, Rinfo, structured)
            if ct <= cost:
                phi[:] = trial
                cost = ct
                accepted = True
                break
            a *= 0.5
        if not accepted:
            break
    return cost


class Learner:
    """The learning estimator (EstimatorOptions.learning; module notes above).

    Parameters
    ----------
    opts : controller.config.EstimatorOptions
        learning ("structured" | "ls"), learn_period s, learn_sigma px m, learn_prior_rel,
        learn_average, learn_iters, learn_max_step (prior stds), learn_restart_s s,
        learn_restart_iters, floor_rel.
    theta0_39 : ndarray, shape (39,)
        The initial estimate and the prior's mean (its n33 is kept fixed: 1 in the paper's
        38-parameter mode).

    Attributes: Rinfo (39, 39) square-root information, 1/(px m) per unit theta; phi (15,) =
    [N (12) px, x (3) m] ("structured") or (39,) theta ("ls"); cost, n_samples.  ``sample`` adds the regressor of one measurement and re-solves; ``target`` is the
    least-squares theta39 that theta-hat is pulled to (PaperController: first-order, time
    constant learn_tau_s).
    """

    def __init__(self, opts, theta0_39: np.ndarray):
        if opts.learning not in ("ls", "structured"):
            raise ValueError(f"unknown learning {opts.learning!r}")
        self.structured = opts.learning == "structured"
        self.period, self.iters = float(opts.learn_period), int(opts.learn_iters)
        self.average = bool(opts.learn_average)
        self.max_step = float(opts.learn_max_step)
        self.restart_every = max(1, int(round(opts.learn_restart_s / self.period))) if opts.learn_restart_s > 0 else 0
        self.restart_iters = int(opts.learn_restart_iters)
        self.inv_sigma = 1.0 / float(opts.learn_sigma)
        self.rel = float(opts.learn_prior_rel)
        self.theta0 = np.asarray(theta0_39, float).copy()
        if self.structured:
            self.phi0 = structured_from_theta(self.theta0)
            free = [i for i in range(15) if i != PHI_N33]
            blocks = (slice(0, 12), slice(12, 15))        # floors per block: N (px), x (m)
        else:
            self.phi0 = self.theta0.copy()
            free = [i for i in range(39) if i != cm.I_N33]
            blocks = (slice(0, 27), slice(27, 39))        # products, N
        self.p0inv = self._prior(self.phi0, blocks, opts.floor_rel)
        self.free = np.array(free, dtype=np.int64)
        # the linear problem's prior, for the restarts of the structured one
        self.p0inv_lin = self._prior(self.theta0, (slice(0, 27), slice(27, 39)), opts.floor_rel)
        self.free_lin = np.array([i for i in range(39) if i != cm.I_N33], dtype=np.int64)
        self.reset()

    def _prior(self, v0, blocks, floor_rel):
        """1 / std^2 of the prior at v0: std = rel (|v0_i| + floor_rel * rms of v0's block)."""
        sd = np.empty_like(v0)
        for b in blocks:
            v = v0[b]
            sd[b] = self.rel * (np.abs(v) + floor_rel * math.sqrt(float(v @ v) / v.size))
        return 1.0 / sd ** 2

    def reset(self):
        """Back to the prior: no information (R = 0), phi = phi0, no window, no samples."""
        self.Rinfo = np.zeros((39, 39))
        self.phi = self.phi0.copy()
        self.t_next: float | None = None
        self.n_samples = 0
        self.n_restarts_taken = 0
        self.Wsum = np.zeros((2, 39))
        self.n_sum = 0
        self.cost = 0.0

    def due(self, t: float) -> bool:
        """Whether a sample is due at t (one every ``period`` s from the first call)."""
        return self.t_next is None or t + 1e-9 >= self.t_next

    def accumulate(self, R, xi, y) -> None:
        """Add one measurement's W to the current window (learn_average)."""
        w_accumulate(self.Wsum, R, xi, y)
        self.n_sum += 1

    def drop_window(self) -> None:
        """Forget the current window (the feature left the image)."""
        self.Wsum[:] = 0.0
        self.n_sum = 0

    def sample(self, t: float, R, xi, y) -> None:
        """Add W(R, xi, y) (eq. 35; with ``average`` the mean W of the measurements accumulated
        since the last sample instead, which is as exact, sum_k W_k theta_true = 0, and averages
        the pixel noise) and re-solve: ``iters`` Gauss-Newton steps from the current
        solution and, every ``restart_every`` samples, a restart with all the information so
        far: "structured" from the structured fit (``structured_from_theta``) of the *linear*
        problem's solution (convex, so no basin to miss; its angle stays ~20 deg but its fit lies
        in the right basin), then ``restart_iters`` steps; "ls" from theta0.  The lower cost
        wins.  (The running solution alone drifts into a wrong basin of the bilinear problem:
        measured at +-50 %, 3 of 10 draws ended at 63-76 deg; restarting from phi0 instead
        still left 1 of them there.)"""
        self.t_next = (t if self.t_next is None else self.t_next) + self.period
        while self.t_next <= t + 1e-9:
            self.t_next += self.period
        if self.average and self.n_sum > 0:
            W = self.Wsum / self.n_sum
            self.drop_window()
        else:
            W = cm.W_matrix(R, xi, y)
        information_update(self.Rinfo, W, self.inv_sigma)
        self.cost = learn_solve(self.phi, self.phi0, self.p0inv, self.Rinfo, self.free,
                                self.structured, self.iters, self.max_step)
        self.n_samples += 1
        if self.restart_every and self.n_samples % self.restart_every == 0:
            phi = self.phi0.copy()
            if self.structured:
                th = self.theta0.copy()
                learn_solve(th, self.theta0, self.p0inv_lin, self.Rinfo, self.free_lin, False, 2,
                            math.inf)
                phi = structured_from_theta(th)
                phi[PHI_N33] = self.phi0[PHI_N33]
            cost = learn_solve(phi, self.phi0, self.p0inv, self.Rinfo, self.free, self.structured,
                               self.restart_iters, self.max_step)
            if cost < self.cost:
                self.phi, self.cost = phi, cost
                self.n_restarts_taken += 1

    @property
    def target(self) -> np.ndarray:
        """theta39 (39,) of the current solution."""
        return structured_theta(self.phi) if self.structured else self.phi.copy()
