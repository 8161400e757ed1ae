"""Margins of the several-point loop broken at the plant input (docs/stability.md, "Several
feature points"): the plant and the controller linearised apart by central differences, the
gain, loop-at-a-time, disk and delay margins on them, and the delay margin checked on the
nonlinear FMU loop. Units: N for the inputs, s, rad/s; shapes per function.
"""
from __future__ import annotations

import copy
import math

import numpy as np
from scipy.optimize import brentq

from .common import PLANT_INPUTS, PLANT_STATES, StabilityError, _ss
from .delay import delay_margin_continuous
from .loop import default_omega, loop_at_plant_input, loop_channel
from .margins import mimo_margins, siso_margins
from .points_loop import PointsLoop, Snapshot, coords, ctrl_vec, perturbed

#: central-difference step of each plant input: thrust u N, then tau_x, tau_y, tau_z N
_INPUT_STEPS = np.array([1e-4, 1e-5, 1e-5, 1e-5])
_N_PLANT = len(PLANT_STATES)


def _plant_period(loop: PointsLoop, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """FMU continuous states (13,) one period after ``x`` with the inputs ``u`` (4,) held."""
    loop.plant.set_continuous_states(x)
    loop.apply(u)
    return loop.plant.continuous_states()


def _controller_step(loop: PointsLoop, s: Snapshot) -> tuple[np.ndarray, np.ndarray]:
    """The command (u, tau_x, tau_y, tau_z) (4,) the controller of ``s`` gives on the plant
    state of ``s``, and its states after that step (``loop.labels[12:]``) (``s`` is not changed)."""
    ctrl = copy.deepcopy(s.ctrl)
    loop.plant.set_continuous_states(s.x)
    return loop.command(ctrl, s.t), ctrl_vec(ctrl)


def split_points_loop(loop: PointsLoop, eq: Snapshot):
    """The sampled loop at ``eq`` as plant and controller, by central differences.

    Returns
    -------
    P : control.StateSpace
        The plant over one period with its inputs held: states and outputs
        stability.common.PLANT_STATES (12, the attitude through the chart at ``eq``), inputs
        PLANT_INPUTS (u, tau_x, tau_y, tau_z; N), dt = the period.
    K : control.StateSpace
        The controller: its states (``loop.labels[12:]``: 17, 5 for paper-points), inputs the plant's 12 states, outputs
        the command PLANT_INPUTS; u_k = C c_k + D x_k, c_{k+1} = A c_k + B x_k.
    u_eq : ndarray, shape (4,)
        The command at ``eq`` (hover thrust N, torques N).
    """
    n_c = len(loop.labels) - _N_PLANT
    u_eq, _ = _controller_step(loop, eq)
    x_next = _plant_period(loop, eq.x, u_eq)

    def plant_coords(x):
        return coords(Snapshot(x, eq.ctrl, eq.t), Snapshot(x_next, eq.ctrl, eq.t))[:_N_PLANT]

    Ap, Bp = np.empty((_N_PLANT, _N_PLANT)), np.empty((_N_PLANT, 4))
    Ak, Bk = np.empty((n_c, n_c)), np.empty((n_c, _N_PLANT))
    Ck, Dk = np.empty((4, n_c)), np.empty((4, _N_PLANT))
    for j in range(len(loop.labels)):
        d = np.zeros(len(loop.labels))
        d[j] = loop.steps[j]
        sp, sm = perturbed(eq, d), perturbed(eq, -d)
        (up, cp), (um, cm_) = _controller_step(loop, sp), _controller_step(loop, sm)
        du, dc = (up - um) / (2 * loop.steps[j]), (cp - cm_) / (2 * loop.steps[j])
        if j < _N_PLANT:
            Dk[:, j], Bk[:, j] = du, dc
            xp, xm = sp.x, sm.x
            Ap[:, j] = (plant_coords(_plant_period(loop, xp, u_eq))
                        - plant_coords(_plant_period(loop, xm, u_eq))) / (2 * loop.steps[j])
        else:
            Ck[:, j - _N_PLANT], Ak[:, j - _N_PLANT] = du, dc
    for i in range(4):
        e = np.zeros(4)
        e[i] = _INPUT_STEPS[i]
        Bp[:, i] = (plant_coords(_plant_period(loop, eq.x, u_eq + e))
                    - plant_coords(_plant_period(loop, eq.x, u_eq - e))) / (2 * _INPUT_STEPS[i])
    P = _ss(Ap, Bp, np.eye(_N_PLANT), np.zeros((_N_PLANT, 4)), loop.h, PLANT_STATES, PLANT_INPUTS,
            PLANT_STATES, "plant_d")
    K = _ss(Ak, Bk, Ck, Dk, loop.h, loop.labels[_N_PLANT:], PLANT_STATES, PLANT_INPUTS, "ctrl_d")
    return P, K, u_eq


def composed_loop(P, K, gain: float = 1.0, delay_periods: int = 0) -> np.ndarray:
    """The closed loop's A with the controller's command scaled by ``gain`` (all four inputs at
    once) and delayed by ``delay_periods`` whole periods (a shift register of 4 per period);
    ``gain`` 1 and no delay give the loop of :func:`linearize_points` (up to the differences)."""
    Ap, Bp, Ak, Bk, Ck, Dk = P.A, P.B, K.A, K.B, K.C, K.D
    n_p, n_c, m = Ap.shape[0], Ak.shape[0], 4 * delay_periods
    A = np.zeros((n_p + n_c + m, n_p + n_c + m))
    A[n_p:n_p + n_c, :n_p], A[n_p:n_p + n_c, n_p:n_p + n_c] = Bk, Ak
    A[:n_p, :n_p] = Ap
    if delay_periods == 0:
        A[:n_p, :n_p] += gain * Bp @ Dk
        A[:n_p, n_p:n_p + n_c] = gain * Bp @ Ck
        return A
    o = n_p + n_c                              # the register: newest command first
    A[o:o + 4, :n_p], A[o:o + 4, n_p:o] = gain * Dk, gain * Ck
    A[o + 4:, o:o + m - 4] = np.eye(m - 4)
    A[:n_p, o + m - 4:] = Bp
    return A


def _rho_minus_1(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A)))) - 1.0


def points_margins(P, K, max_delay_s: float = 2.0) -> dict:
    """Margins of the several-point loop broken at the plant input.

    Parameters
    ----------
    P, K : control.StateSpace
        From :func:`split_points_loop`.
    max_delay_s : float
        Longest input delay searched, s.

    Returns
    -------
    dict
        ``gain``: the simultaneous factor on all four plant inputs, ``upper`` / ``lower`` (inf /
        0 if none within 100 / 1e-3), exact for the sampled loop (spectral radius 1, scan and
        bisection); ``channels``: loop-at-a-time margins per input (stability.margins.
        siso_margins of stability.loop.loop_channel); ``mimo``: stability.margins.mimo_margins
        (return difference, disk margins); ``delay``: the pure delay in all four inputs,
        ``eigen_loci_s`` (stability.delay.delay_margin_continuous of the sampled L, whose phase
        n whole periods shift by n w h), ``whole_periods`` (the largest stable n, found on the
        exact delayed loop) and ``delay_margin_s`` = whole_periods x h (stable up to that
        delay; unstable one period more).
    """
    h = P.dt
    A0, dA = composed_loop(P, K, 0.0), composed_loop(P, K, 1.0) - composed_loop(P, K, 0.0)

    def rho(k):
        return _rho_minus_1(A0 + k * dA)

    if rho(1.0) >= 0:
        raise StabilityError("the composed loop is not stable: no margins")
    up, prev = math.inf, 1.0
    for k in np.logspace(0.0, 2.0, 81)[1:]:
        if rho(k) >= 0:
            up = brentq(rho, prev, k, xtol=1e-8)
            break
        prev = k
    lo, prev = 0.0, 1.0
    for k in np.logspace(0.0, -3.0, 61)[1:]:
        if rho(k) >= 0:
            lo = brentq(rho, k, prev, xtol=1e-10)
            break
        prev = k
    L = loop_at_plant_input(P, K)
    omega = default_omega(h, 2000)
    ch = {PLANT_INPUTS[i]: siso_margins(loop_channel(P, K, i), omega) for i in range(4)}
    loci = delay_margin_continuous(L, np.logspace(-4, math.log10(0.999 * math.pi / h), 7000))
    # the exact delayed loop: the first whole number of periods that is unstable
    n_max = int(round(max_delay_s / h))
    stable = lambda n: _rho_minus_1(composed_loop(P, K, 1.0, n)) < 0   # noqa: E731
    guess = loci["delay_margin_s"]
    n = min(n_max, int(guess / h)) if math.isfinite(guess) else n_max
    if stable(n):
        while n < n_max and stable(n + 1):
            n += 1
    else:
        while n > 0 and not stable(n):
            n -= 1
    return dict(gain=dict(upper=float(up), lower=float(lo)), channels=ch,
                mimo=mimo_margins(L, omega),
                delay=dict(eigen_loci_s=loci["delay_margin_s"], frequency_rad_s=loci["frequency_rad_s"],
                           whole_periods=n, delay_margin_s=n * h, searched_to_s=n_max * h))


def run_delayed(loop: PointsLoop, s: Snapshot, register: np.ndarray, duration_s: float,
                ref: Snapshot, u_ref: np.ndarray, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The nonlinear loop from ``s`` with its commands delayed by n whole periods, as
    run_core.direct does for ``run.input_delay_s``.

    Parameters
    ----------
    register : ndarray, shape (n, 4)
        The n commands (u, tau_x, tau_y, tau_z; N) already on their way at the start, newest
        first (row n - 1 is applied in the first period).
    ref, u_ref : Snapshot, ndarray (4,)
        The equilibrium and its command, the origin of the returned coordinates.

    Returns
    -------
    t : ndarray, shape (m,)
        Times since the start, s, every ``every`` periods.
    dev : ndarray, shape (m, len(loop.labels) + 4 n)
        The loop's state there in the coordinates of :func:`composed_loop` (``loop.labels``
        relative to ``ref``, then the register relative to ``u_ref``, newest first).
    """
    ctrl, t = copy.deepcopy(s.ctrl), s.t
    p = loop.plant
    p.set_continuous_states(s.x)
    fifo = [np.array(r, float) for r in register[::-1]]          # oldest first
    ts, dev = [], []
    for k in range(int(round(duration_s / loop.h))):
        fifo.append(loop.command(ctrl, t))
        loop.apply(fifo.pop(0))
        t += loop.h
        if (k + 1) % every == 0:
            ts.append(t - s.t)
            x = coords(Snapshot(p.continuous_states(), ctrl, t), ref)
            dev.append(np.concatenate([x, (np.array(fifo[::-1]) - u_ref).ravel()]))
    return np.array(ts), np.array(dev)


def delay_cross_check(loop: PointsLoop, eq: Snapshot, P, K, u_eq: np.ndarray, whole_periods: int,
                      frequency_rad_s: float, offsets=(-8, 8), duration_s: float = 40.0) -> dict:
    """The delay margin against the nonlinear loop: with ``whole_periods + offset`` periods of
    input delay, the nonlinear loop started on the delayed linear loop's critical mode (the
    largest eigenvalue oscillating within a factor 2 of ``frequency_rad_s``, the frequency at
    which the margin is lost; no state more than 2000 difference steps off) grows or decays at
    the rate (1/h) ln|eigenvalue| the linear loop predicts: the deviation projected on the
    mode's left eigenvector, a log-linear fit from 5 s on.

    Returns
    -------
    dict
        ``runs``: per delay, ``delay_s``, ``predicted_rate_1_s``, ``measured_rate_1_s``,
        ``agrees`` (the same sign and within 10 % + 0.005 1/s); ``agrees``: every run does.
    """
    runs, ok = [], True
    for off in offsets:
        n = max(1, whole_periods + off)
        lam, V = np.linalg.eig(composed_loop(P, K, 1.0, n))
        wh = np.abs(np.angle(lam)) / (frequency_rad_s * loop.h)
        i = int(np.argmax(np.where((wh > 0.5) & (wh < 2.0), np.abs(lam), 0.0)))
        pred = math.log(abs(lam[i])) / loop.h
        w = np.linalg.solve(V.T, np.eye(len(lam))[i])          # left eigenvector: w^T V = e_i^T
        v = np.real(V[:, i])
        steps = np.concatenate([loop.steps, np.tile(_INPUT_STEPS, n)])
        v = v * (2000.0 / float(np.max(np.abs(v) / steps)))
        nl = len(loop.labels)
        start = perturbed(eq, v[:nl])
        register = u_eq + v[nl:].reshape(n, 4)
        ts, dev = run_delayed(loop, start, register, duration_s, eq, u_eq, every=25)
        eta = np.abs(dev @ w)
        m = ts >= 5.0
        rate = float(np.polyfit(ts[m], np.log(eta[m]), 1)[0])
        good = (rate > 0) == (pred > 0) and abs(rate - pred) <= 0.1 * abs(pred) + 0.005
        ok = ok and good
        runs.append(dict(delay_s=n * loop.h, predicted_rate_1_s=pred, measured_rate_1_s=rate,
                         agrees=bool(good)))
    return dict(runs=runs, agrees=bool(ok), duration_s=duration_s)
