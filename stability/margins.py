"""Loop margins at the plant input (loop at a time and multivariable) and the K1 gain margin."""
from __future__ import annotations

import math

import numpy as np

from .common import PLANT_INPUTS
from .controller_lin import ControllerLinearisation, linearize_controller
from .equilibrium import Equilibrium
from .loop import (
    closed_loop,
    default_omega,
    discretize_plant,
    freq_response,
    loop_at_plant_input,
    loop_channel,
)

# ------------------------------------------------------------------------------------------
# loop margins at the plant input

def _crossings(x, f):
    """Refined roots of f on the grid x (sign changes, linear interpolation in log x)."""
    out = []
    s = np.sign(f)
    for k in np.nonzero(s[:-1] * s[1:] < 0)[0]:
        t = f[k] / (f[k] - f[k + 1])
        out.append((k, float(np.exp(np.log(x[k]) + t * (np.log(x[k + 1]) - np.log(x[k]))))))
    return out


def siso_margins(Lsys, omega=None) -> dict:
    """Classical and disk margins of a SISO loop (negative-feedback convention).

    Returns
    -------
    dict
        ``gain_margin`` (upper factor, inf if none), ``gain_margin_lower`` (factor < 1 below which
        it is unstable, 0 if none), ``phase_margin_deg``, ``crossover_rad_s``, ``delay_margin_s``
        (min over gain crossovers of PM / w), ``disk_margin`` alpha (skew 0) with its
        ``disk_gain_margin`` [low, high] and ``disk_phase_margin_deg``; ``peak_sensitivity``.
    """
    w = default_omega(Lsys.dt) if omega is None else omega

    def L_of(wv):
        return freq_response(Lsys, np.atleast_1d(wv))[:, 0, 0]

    Lw = L_of(w)
    pm, wc, dm = math.inf, None, math.inf
    for k, wk in _crossings(w, np.abs(Lw) - 1.0):
        wk = _refine(lambda v: abs(L_of(v)[0]) - 1.0, w[k], w[k + 1], wk)
        Lk = L_of(wk)[0]
        ph = math.degrees(math.atan2(Lk.imag, Lk.real))       # (-180, 180]
        pmk = (ph + 180.0) % 360.0                             # signed distance to -1
        if pmk > 180.0:
            pmk -= 360.0
        if abs(pmk) < abs(pm):
            pm, wc = pmk, wk
        delay = ((math.radians(ph) + math.pi) % (2 * math.pi)) / wk
        dm = min(dm, delay)
    gm_up, gm_lo = math.inf, 0.0
    for k, wk in _crossings(w, Lw.imag):
        wk = _refine(lambda v: L_of(v)[0].imag, w[k], w[k + 1], wk)
        Lk = L_of(wk)[0]
        if Lk.real < 0:
            g = -1.0 / Lk.real
            if g > 1:
                gm_up = min(gm_up, g)
            else:
                gm_lo = max(gm_lo, g)
    S = 1.0 / (1.0 + Lw)
    alpha = 1.0 / np.max(np.abs(S - 0.5))
    return dict(gain_margin=gm_up, gain_margin_lower=gm_lo, phase_margin_deg=pm,
                crossover_rad_s=wc, delay_margin_s=dm, disk_margin=float(alpha),
                disk_gain_margin=list(_disk_gain(alpha)),
                disk_phase_margin_deg=_disk_phase(alpha),
                peak_sensitivity=float(np.max(np.abs(S))))


def _refine(fun, a, b, guess):
    from scipy.optimize import brentq
    try:
        return float(brentq(fun, a, b, xtol=1e-12 * max(a, 1e-9), rtol=1e-12))
    except ValueError:
        return guess


def _disk_gain(alpha: float):
    """Gain interval guaranteed by a balanced (skew 0) disk margin alpha."""
    if alpha >= 2.0:
        return (0.0, math.inf)
    return ((2 - alpha) / (2 + alpha), (2 + alpha) / (2 - alpha))


def _disk_phase(alpha: float) -> float:
    """Phase (deg) guaranteed by a balanced disk margin alpha: 2 atan(alpha / 2)."""
    return math.degrees(2.0 * math.atan(alpha / 2.0))


def _sigma_scaled(M: np.ndarray, ld: np.ndarray) -> float:
    d = np.exp(np.concatenate([[0.0], ld]))
    return float(np.linalg.norm((d[:, None] * M) / d[None, :], 2))


def _perron_logd(M: np.ndarray) -> np.ndarray:
    """log D of the Perron scaling of |M| (d_i = sqrt(y_i / x_i)), relative to d_0."""
    A = np.abs(M) + 1e-300
    lr, Vr = np.linalg.eig(A)
    ll, Vl = np.linalg.eig(A.T)
    x = np.abs(Vr[:, np.argmax(lr.real)]) + 1e-300
    y = np.abs(Vl[:, np.argmax(ll.real)]) + 1e-300
    ld = 0.5 * (np.log(y) - np.log(x))
    return ld[1:] - ld[0]


def _mu_upper(M: np.ndarray, d0=None):
    """Upper bound of mu (diagonal complex scalar structure): min_D sigma_max(D M D^-1).

    Every D gives an upper bound; the Perron scaling starts a Nelder-Mead search over log D.
    Returns (bound, log D).
    """
    from scipy.optimize import minimize
    starts = [_perron_logd(M), np.zeros(M.shape[0] - 1)] + ([] if d0 is None else [d0])
    best = min(((_sigma_scaled(M, x0), x0) for x0 in starts), key=lambda t: t[0])
    r = minimize(lambda ld: _sigma_scaled(M, ld), best[1], method="Nelder-Mead",
                 options=dict(xatol=1e-7, fatol=1e-12, maxiter=4000))
    return (r.fun, r.x) if r.fun < best[0] else best


def mimo_margins(Lsys, omega=None) -> dict:
    """Multivariable margins of L at the plant input.

    Returns
    -------
    dict
        ``return_difference_min`` = min_w sigma_min(I + L) (and its frequency): simultaneous
        gain factors in [1/(1+s), 1/(1-s)] and phases +-2 asin(s/2) in all channels keep the
        loop stable; ``disk_margin_unstructured`` = 1 / max sigma_max(S - I/2) (full complex
        perturbation); ``disk_margin_multiloop`` = 1 / max_w mu_ub(S - I/2) (independent
        perturbations in each channel; mu_ub by diagonal D-scaling, a valid upper bound at every
        grid frequency, so this is a guaranteed lower bound on the true multiloop disk margin,
        which the loop-at-a-time disk margins bound from above) with the gain and phase it
        guarantees.
    """
    w = default_omega(Lsys.dt, 1500) if omega is None else omega
    Lw = freq_response(Lsys, w)
    I = np.eye(Lw.shape[1])
    rd = np.array([np.linalg.svd(I + X, compute_uv=False)[-1] for X in Lw])
    M = np.array([np.linalg.inv(I + X) for X in Lw]) - 0.5 * I
    sv = np.array([np.linalg.norm(X, 2) for X in M])
    # a valid bound everywhere (Perron scaling), optimised where it is largest
    mu = np.array([_sigma_scaled(X, _perron_logd(X)) for X in M])
    mu = np.minimum(mu, sv)
    for k in np.argsort(mu)[-30:]:
        mu[k] = min(mu[k], _mu_upper(M[k])[0])
    jw = int(np.argmax(mu))
    a_mu = 1.0 / mu[jw]
    a_un = 1.0 / np.max(sv)
    s = float(np.min(rd))
    return dict(return_difference_min=s, return_difference_w_rad_s=float(w[np.argmin(rd)]),
                return_difference_gain=[1 / (1 + s), (1 / (1 - s)) if s < 1 else math.inf],
                return_difference_phase_deg=math.degrees(2 * math.asin(min(1.0, s / 2))),
                disk_margin_unstructured=float(a_un),
                disk_margin_multiloop=float(a_mu), disk_margin_multiloop_w_rad_s=float(w[jw]),
                disk_gain_margin_multiloop=list(_disk_gain(a_mu)),
                disk_phase_margin_deg_multiloop=_disk_phase(a_mu))


def loop_margins(plant, ctrl, omega=None) -> dict:
    """Per-channel (loop at a time) and multivariable margins at the plant input.

    Returns
    -------
    dict
        ``channels``: {input name: :func:`siso_margins`}, ``mimo``: :func:`mimo_margins`.
    """
    ch = {PLANT_INPUTS[i]: siso_margins(loop_channel(plant, ctrl, i), omega) for i in range(4)}
    return dict(channels=ch, mimo=mimo_margins(loop_at_plant_input(plant, ctrl), omega))


# ------------------------------------------------------------------------------------------
# K1 gain margin

def k1_gain_margin(scenario, eq: Equilibrium, plant, estimate="scenario", k_max: float = 100.0,
                   lin0: ControllerLinearisation | None = None,
                   lin1: ControllerLinearisation | None = None) -> dict:
    """The factor by which K1 may grow (and shrink) before the loop loses stability.

    (For the robust variant the image gain scaled is k_img; see :func:`frozen_config`.)

    The closed-loop matrix is affine in K1 (the image term R A1^T K1 Dy of eq. 31 is linear in
    K1 and Dy = 0 at the equilibrium), so A_cl(k) = A_cl(0) + k (A_cl(1) - A_cl(0)) exactly;
    the boundary k* solves max Re eig = 0 (continuous) / max |eig| = 1 (sampled loop), found by a
    log-spaced scan and bisection.

    Parameters
    ----------
    scenario, eq, plant : as for :func:`analyse`
    estimate : see :func:`estimate_theta`
    k_max : float
        Largest factor searched.
    lin0, lin1 : ControllerLinearisation, optional
        Linearisations at K1 = 0 and at the nominal K1 (computed if not given).

    Returns
    -------
    dict
        ``continuous`` and ``sampled``: {``upper`` (factor, inf if none below k_max),
        ``lower`` (factor < 1 below which it is unstable; 0 if stable down to K1 -> 0),
        ``frequency_rad_s`` of the critical mode at ``upper`` (0 for a real one)}.
    """
    from scipy.optimize import brentq
    lin0 = lin0 or linearize_controller(scenario, eq, estimate, k1_scale=0.0)
    lin1 = lin1 or linearize_controller(scenario, eq, estimate, k1_scale=1.0)
    out = {}
    h = scenario.period_s
    for key, P, K0, K1s in (("continuous", plant, lin0.continuous, lin1.continuous),
                            ("sampled", discretize_plant(plant, h), lin0.discrete,
                             lin1.discrete)):
        if K0 is None:
            continue
        A0 = closed_loop(P, K0).A
        dA = closed_loop(P, K1s).A - A0
        disc = bool(P.dt)

        def ab(k):
            lam = np.linalg.eigvals(A0 + k * dA)
            return float(np.max(np.abs(lam)) - 1.0) if disc else float(np.max(lam.real))

        up = math.inf
        ks = np.concatenate([np.linspace(1.0, 2.0, 41)[1:], np.logspace(math.log10(2.0),
                                                                      math.log10(k_max), 60)[1:]])
        prev = (1.0, ab(1.0))
        for k in ks:
            a = ab(k)
            if a >= 0 > prev[1]:
                up = brentq(ab, prev[0], k, xtol=1e-10)
                break
            prev = (k, a)
        lo = 0.0
        kl = np.logspace(0, -4, 80)[1:]
        prev = (1.0, ab(1.0))
        for k in kl:
            a = ab(k)
            if a >= 0 > prev[1]:
                lo = brentq(ab, k, prev[0], xtol=1e-12)
                break
            prev = (k, a)
        freq = None
        if math.isfinite(up):
            lam = np.linalg.eigvals(A0 + up * dA)
            crit = lam[np.argmax(np.abs(lam))] if disc else lam[np.argmax(lam.real)]
            s = np.log(complex(crit)) / h if disc else complex(crit)
            freq = abs(s.imag)
        out[key] = dict(upper=float(up), lower=float(lo), frequency_rad_s=freq)
    return out
