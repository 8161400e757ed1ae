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
    """

    def __init__(self, K5, n: int, period: float, policy: str):
        if policy not in ("first", "sliding"):
            raise ValueError(f"unknown image policy {policy!r}")
        self.K5 = np.asarray(K5, float)
        self.n, self.period, self.policy = int(n), float(period), policy
        self.reset()

    def reset(self):
        self.Ws: list[np.ndarray] = []
        self.times: list[float] = []
        self.H = np.zeros((39, 39))                    # sum W^T K5 W
        self.G = np.zeros((39, 39))                    # sum W^T W (for |e|)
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
        W = cm.W_matrix(R, xi, y)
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
