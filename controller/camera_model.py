"""Camera model of the paper: projection matrix N, parameter vector theta_p (eq. 7), the
depth-independent interaction matrix A (eq. 6) and its linear parameterisations (eqs. 33, 35).

Conventions (docs/INTERFACES.md): R maps body -> NED, ``xi`` is the NED position of the centre of
mass, ``x`` the NED position of the feature, ``p_b = R^T (x - xi)`` the feature in body axes.

Projection (eq. 5): ``cz [y; 1] = N [p_b; 1]`` with ``N = K [Rc^T, -Rc^T tc]`` (3x4) where
``Rc`` (3x3) holds the camera axes (columns) in body axes and ``tc`` the camera centre in body
axes, m.  N is defined up to scale; the paper fixes ``n33 = 1``.

Parameter layout (39 entries, 0-based indices)::

    theta39[9 k + 3 j + l] = n_kj * x_l      k, j, l in 0..2   (27 products, (k, j, l) order)
    theta39[27 + 4 k + j]  = n_kj            k in 0..2, j in 0..3   (n11..n14, n21..n24, n31..n34)

The paper's 38-vector (eq. 7) is theta39 without n33 (index ``I_N33`` = 37), n33 := 1.

Several points (variant "paper-points"): one camera matrix N shared by n points x_1 .. x_n, so
the n single-point vectors theta_i are selections of one stacked vector (``27 n + 12`` entries)::

    Theta[27 i + 9 k + 3 j + l] = n_kj * x_i,l    i in 0..n-1 (the 27 products of point i)
    Theta[27 n + 4 k + j]       = n_kj            (N last, as in theta39)
    theta_i = Theta[S_i],  S_i = points_selection(n)[i] = (27 i + 0..26, 27 n + 0..11)

N comes last so that n = 1 *is* theta39 (the single-point law reproduces the paper to the bit)
and n33 is the second-to-last entry of every layout (``points_n33(n)`` = 27 n + 10; 37 for n = 1).
With n33 fixed the estimated vector has 27 n + 11 entries (38 for n = 1, eq. 7).

Every function below is *exactly linear* in theta39.  With n33 fixed to 1 the 38-parameter forms
are therefore affine: ``f(theta39) = F[:, FREE38] @ theta38 + F[:, I_N33] * 1``.  This is the
offset term that docs/model.md warns about (confirmed here and in the tests): eqs. 33 and 35 as
printed (``Y1 theta``, ``W theta``) hold only with that offset when n33 is not estimated.
"""
from __future__ import annotations

import numpy as np

from .jit import njit

I_N33 = 37                                      # index of n33 in theta39
FREE38 = np.array([i for i in range(39) if i != I_N33])


def skew(a: np.ndarray) -> np.ndarray:
    """sk(a), shape (3, 3), with ``sk(a) b = a x b``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def intrinsics_matrix(a_u: float, a_v: float, u0: float, v0: float) -> np.ndarray:
    """K (3x3), px."""
    return np.array([[a_u, 0.0, u0], [0.0, a_v, v0], [0.0, 0.0, 1.0]])


def projection_matrix(a_u, a_v, u0, v0, Rc, tc, normalize: bool = True) -> np.ndarray:
    """N = K [Rc^T, -Rc^T tc] (eq. 5), shape (3, 4); divided by n33 when ``normalize``."""
    Rc = np.asarray(Rc, float)
    tc = np.asarray(tc, float)
    N = intrinsics_matrix(a_u, a_v, u0, v0) @ np.hstack([Rc.T, (-Rc.T @ tc)[:, None]])
    return N / N[2, 2] if normalize else N


def theta_from_N(N: np.ndarray, x: np.ndarray) -> np.ndarray:
    """theta39 (eq. 7 layout plus n33) from N (3, 4) and the feature x (3,) NED, m."""
    N = np.asarray(N, float)
    Q = N[:, :3, None] * np.asarray(x, float)[None, None, :]
    return np.concatenate([Q.ravel(), N.ravel()])


def to39(theta: np.ndarray) -> np.ndarray:
    """Embed a 38-vector (n33 := 1) into theta39; a 39-vector is returned as a copy."""
    theta = np.asarray(theta, float)
    if theta.size == 39:
        return theta.copy()
    if theta.size != 38:
        raise ValueError(f"theta must have 38 or 39 entries, got {theta.size}")
    out = np.empty(39)
    out[FREE38] = theta
    out[I_N33] = 1.0
    return out


def n3_of(theta: np.ndarray) -> np.ndarray:
    """N3 (3, 3), the first three columns of N, from a full parameter vector: theta39 or the
    stacked Theta of several points (N is the last 12 entries of both)."""
    return np.ascontiguousarray(np.asarray(theta)[-12:].reshape(3, 4)[:, :3])


def reduce(theta39: np.ndarray, n_params: int) -> np.ndarray:
    """theta39 -> the ``n_params`` (38 | 39) vector (38 requires n33 == 1: divide first)."""
    theta39 = np.asarray(theta39, float)
    if n_params == 39:
        return theta39.copy()
    return (theta39 / theta39[I_N33])[FREE38]


def split(theta39: np.ndarray):
    """Views (Q (3,3,3) with Q[k,j,l] = n_kj x_l, N (3,4)) of theta39."""
    return theta39[:27].reshape(3, 3, 3), theta39[27:].reshape(3, 4)


def products_body(theta39, R, xi) -> np.ndarray:
    """P[k, a, b] = n_ka * p_b,b, shape (3, 3, 3): R^T (Q[k,a] - n_ka xi) (linear in theta)."""
    Q, N = split(theta39)
    return (Q - N[:, :3, None] * xi[None, None, :]) @ R


def depth(theta39, R, xi) -> float:
    """Depth cz = n3^T [p_b; 1] (eq. 5), m times the scale of theta (exact for true theta)."""
    P = products_body(theta39, R, xi)
    return float(P[2, 0, 0] + P[2, 1, 1] + P[2, 2, 2] + theta39[38])


def _f64(*arrays) -> list[np.ndarray]:
    """The arguments as C-contiguous float64 arrays (what the compiled functions take)."""
    return [np.ascontiguousarray(a, dtype=np.float64) for a in arrays]


def interaction_matrix(theta39, R, xi, y) -> np.ndarray:
    """Depth-independent interaction matrix A (eq. 6), shape (2, 6), acting on [v_body; w].

    theta39 : (39,); R : (3, 3) body -> NED; xi : (3,) NED position, m; y : (2,) pixel, px.
    ``y' = A [v_body; w] / cz``.  ``A = [-M, M sk(p_b)]`` with ``M = N[:2, :3] - y n3[:3]^T``; row
    i of ``M sk(p_b)`` is ``M_i x p_b``, computed from the products P (eq. 7 parameters only):
    ``(M_i x p)_c = eps_cab Z_i[a, b]`` with ``Z_i = P[i] - y_i P[2]``.  Compiled (controller.jit).
    """
    return _interaction_matrix(*_f64(theta39, R, xi, y))


@njit
def _interaction_matrix(theta39, R, xi, y):
    N = theta39[27:].reshape(3, 4)
    Q = theta39[:27].reshape(3, 3, 3)                 # Q[k, a, l] = n_ka x_l
    # P[k, a, b] = n_ka p_b = (R^T (Q[k, a] - n_ka xi))_b
    P = np.empty((3, 3, 3))
    for k in range(3):
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for l in range(3):
                    acc += (Q[k, a, l] - N[k, a] * xi[l]) * R[l, b]
                P[k, a, b] = acc
    A = np.empty((2, 6))
    for i in range(2):
        for c in range(3):
            A[i, c] = y[i] * N[2, c] - N[i, c]
        Z = P[i] - y[i] * P[2]
        A[i, 3] = Z[1, 2] - Z[2, 1]                   # eps_0ab Z[a, b]
        A[i, 4] = Z[2, 0] - Z[0, 2]
        A[i, 5] = Z[0, 1] - Z[1, 0]
    return A


def functional_A(Omega: np.ndarray, R, xi, y) -> np.ndarray:
    """Regressor r (39,) with ``sum(Omega * A(theta)) == r @ theta39`` for every theta39.

    Omega : (2, 6) weights on the entries of A (eq. 6).  Used for Y1, Y2 (eq. 33), for the
    estimator's ``Y_p^T o`` (eq. 37) and for the gradient of the U2 barrier.  Derivation:
    ``sum_r [-Omega_r,v . M_r + M_r . (p x s_r)]``, ``M_r = sum_k coef[r, k] n_k``,
    ``m . (p x s) = sum_ab m_a p_b T[a, b]`` with ``T = -sk(s)``, and
    ``n_ka p_b = (R^T (Q_ka - n_ka xi))_b``.  Compiled (controller.jit).
    """
    return _functional_A(*_f64(Omega, R, xi, y))


@njit
def _functional_A(Omega, R, xi, y):
    out = np.zeros(39)
    for r in range(2):
        s0, s1, s2 = Omega[r, 3], Omega[r, 4], Omega[r, 5]
        # T_r = -sk(s_r): T[a, b] = eps_abc s_c
        T = ((0.0, s2, -s1), (-s2, 0.0, s0), (s1, -s0, 0.0))
        for k in range(3):
            ck = (1.0 if k == r else 0.0) - (y[r] if k == 2 else 0.0)   # M_r = sum_k coef[r, k] n_k
            if ck == 0.0:
                continue
            for a in range(3):
                xa = 0.0
                for l in range(3):
                    TR = ck * (T[a][0] * R[l, 0] + T[a][1] * R[l, 1] + T[a][2] * R[l, 2])
                    out[9 * k + 3 * a + l] += TR            # d/d(n_ka x_l)
                    xa += TR * xi[l]
                out[27 + 4 * k + a] -= xa + ck * Omega[r, a]   # d/d(n_ka); d/d(n_k4) = 0
    return out


def Y1_matrix(R, xi, y, g1) -> np.ndarray:
    """Y1 (3, 39) of eq. 33: ``A1^T g1 = Y1 theta39`` with A1 = [A5, -A4, A3], g1 = K1 Dy."""
    rows = []
    for col, sgn in ((4, 1.0), (3, -1.0), (2, 1.0)):
        Om = np.zeros((2, 6))
        Om[:, col] = sgn * np.asarray(g1)
        rows.append(functional_A(Om, R, xi, y))
    return np.array(rows)


def Y2_row(R, xi, y, g2) -> np.ndarray:
    """Y2 (39,) of eq. 33: ``A2^T g2 = Y2 theta39`` with A2 = A6, g2 = K2 Dy."""
    Om = np.zeros((2, 6))
    Om[:, 5] = g2
    return functional_A(Om, R, xi, y)


def W_matrix(R, xi, y) -> np.ndarray:
    """W(t_j) (2, 39) of eq. 35: ``e_j = cz_hat y_j - P_hat T_h^-1 [x_hat; 1] = W theta39``.

    R, xi, y are the attitude, position and pixel stored at t_j.  Row i is the gradient of
    ``c^T N [p_b; 1]`` with c = y_i e3 - e_i.
    """
    Rt_xi = R.T @ xi
    W = np.zeros((2, 39))
    for i in range(2):
        c = np.array([0.0, 0.0, y[i]])
        c[i] = -1.0
        W[i, :27] = (c[:, None, None] * R.T[None]).ravel()
        Nb = W[i, 27:].reshape(3, 4)
        Nb[:, :3] = -c[:, None] * Rt_xi[None, :]
        Nb[:, 3] = c
    return W


def project(N, x, R, xi):
    """Independent pinhole projection: pixel (2,) and depth cz, from N (3, 4)."""
    h = N @ np.append(R.T @ (np.asarray(x) - np.asarray(xi)), 1.0)
    return h[:2] / h[2], float(h[2])


# --------------------------------------------------------------------------- several points


def points_size(n: int) -> int:
    """Entries of the stacked Theta of n points (module docstring): 27 n + 12."""
    return 27 * n + 12


def points_n33(n: int) -> int:
    """Index of n33 in the stacked Theta of n points (27 n + 10; ``I_N33`` for n = 1)."""
    return 27 * n + 10


def points_selection(n: int) -> np.ndarray:
    """S (n, 39) int64: theta_i = Theta[S[i]] is point i's theta39 (module docstring)."""
    return np.array([np.r_[27 * i + np.arange(27), 27 * n + np.arange(12)] for i in range(n)],
                    dtype=np.int64)


def points_free(n: int, n_params: int) -> np.ndarray:
    """The estimated entries of Theta: all (``n_params`` = 39) or all but n33 (38)."""
    full = points_size(n)
    return np.arange(full) if n_params == 39 else np.array([i for i in range(full) if i != points_n33(n)])


def theta_points_from_N(N: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Theta (27 n + 12,) from N (3, 4) and the points X (n, 3) NED, m."""
    X = np.asarray(X, float).reshape(-1, 3)
    return np.concatenate([theta_from_N(N, x)[:27] for x in X] + [np.asarray(N, float).ravel()])


def points_full(theta: np.ndarray, n: int) -> np.ndarray:
    """The full stacked Theta (27 n + 12,) of a 27 n + 11 vector (n33 := 1 inserted) or a copy."""
    theta = np.asarray(theta, float)
    full = points_size(n)
    if theta.size == full:
        return theta.copy()
    if theta.size != full - 1:
        raise ValueError(f"the stacked theta of {n} points has {full - 1} or {full} entries, got {theta.size}")
    return np.insert(theta, points_n33(n), 1.0)


def W_points(R, xi, pixels, sel: np.ndarray) -> np.ndarray:
    """The stacked W_j (2 n, 27 n + 12) of one image of n points: rows 2 i, 2 i + 1 are point i's
    W (eq. 35, ``W_matrix``) scattered into Theta's columns S_i, so e_j = W_points @ Theta stacks
    every point's e_j,i = W_j,i S_i Theta.  pixels (n, 2) px, sel = ``points_selection(n)``."""
    n = len(sel)
    out = np.zeros((2 * n, points_size(n)))
    for i in range(n):
        out[2 * i:2 * i + 2, sel[i]] = W_matrix(R, xi, pixels[i])
    return out
