"""The delay margin: continuous and sampled eigen-loci, Pade and exact delayed-loop checks."""
from __future__ import annotations

import math

import numpy as np

from .common import MEAS_NAMES, PLANT_INPUTS, _ss
from .loop import (
    closed_loop,
    discretize_plant,
    freq_response,
    loop_at_plant_input,
    spectral_abscissa,
)
from .margins import _crossings, _refine

# ------------------------------------------------------------------------------------------
# delay margin

def delay_margin_continuous(Lsys, omega=None) -> dict:
    """Delay margin of a uniform pure delay in all plant-input channels (continuous L).

    With the delay, the characteristic equation is det(I + exp(-s tau) L(s)) = 0; a root on the
    imaginary axis s = jw needs an eigenvalue lambda(jw) of L(jw) with |lambda| = 1 and
    w tau = arg(lambda) + pi (mod 2 pi).  The moduli of the eigenvalues, sorted, are continuous in
    w; each crossing of 1 is refined by bisection and gives tau = ((arg lambda + pi) mod 2 pi)/w;
    the delay margin is the smallest (the nominal loop must be stable).

    Returns
    -------
    dict
        ``delay_margin_s``, ``frequency_rad_s`` (of the critical crossing, the oscillation that
        appears at the margin), ``crossings`` (list of [w, tau]).
    """
    w = np.logspace(-4, 3, 7000) if omega is None else omega

    def moduli(wv):
        ev = np.linalg.eigvals(freq_response(Lsys, np.atleast_1d(wv)))
        idx = np.argsort(np.abs(ev), axis=1)
        return np.take_along_axis(np.abs(ev), idx, 1), np.take_along_axis(ev, idx, 1)

    mods, _ = moduli(w)
    best, crossings = (math.inf, None), []
    for j in range(mods.shape[1]):
        for k, wk in _crossings(w, mods[:, j] - 1.0):
            wk = _refine(lambda v: moduli(v)[0][0, j] - 1.0, w[k], w[k + 1], wk)
            lam = moduli(wk)[1][0, j]
            tau = (math.atan2(lam.imag, lam.real) + math.pi) % (2 * math.pi) / wk
            crossings.append([wk, tau])
            if tau < best[0]:
                best = (tau, wk)
    return dict(delay_margin_s=best[0], frequency_rad_s=best[1], crossings=crossings)


def pade_delay(tau: float, order: int = 6, n_inputs: int = 4):
    """Pade approximant of exp(-s tau) I (n_inputs channels) as a continuous StateSpace."""
    import control
    num, den = control.pade(tau, order)
    one = control.tf2ss(control.tf(num, den))
    blocks = [one] * n_inputs
    A = _blkdiag([b.A for b in blocks])
    B = _blkdiag([b.B for b in blocks])
    C = _blkdiag([b.C for b in blocks])
    D = _blkdiag([b.D for b in blocks])
    states = [f"pade{i}_{k}" for i in range(n_inputs) for k in range(one.A.shape[0])]
    return _ss(A, B, C, D, 0, states, [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS, "pade")


def _blkdiag(mats):
    from scipy.linalg import block_diag
    return block_diag(*mats)


def plant_discrete_delayed(plant, h: float, tau: float):
    """The ZOH-sampled plant with a pure input delay tau >= 0 (any, not only whole periods).

    With tau = (d + e) h, 0 <= e < 1, the input applied on [t_k, t_k + e h) is u_{k-d-1} and on
    [t_k + e h, t_{k+1}) it is u_{k-d}:  x_{k+1} = Phi x_k + G1 u_{k-d-1} + G0 u_{k-d},
    Phi = exp(A h), G0 = int_0^{(1-e) h} exp(A s) ds B, G1 = exp(A (1-e) h) int_0^{e h} exp(A s)
    ds B.  State: [x_k, u_{k-1}, ..., u_{k-d-1}] (4 (d + 1) extra states).

    Returns
    -------
    control.StateSpace
        dt = h, inputs :data:`PLANT_INPUTS` (the controller's command at t_k), outputs
        :data:`MEAS_NAMES`.
    """
    from scipy.linalg import expm
    A, B, C = plant.A, plant.B, plant.C
    n, m = B.shape
    d = int(math.floor(tau / h + 1e-9))
    e = max(0.0, tau / h - d)
    if e < 1e-9:
        e = 0.0

    def phi_gamma(t):
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A * t, B * t
        X = expm(M)
        return X[:n, :n], X[:n, n:]

    Phi, _ = phi_gamma(h)
    P1, G0 = phi_gamma((1.0 - e) * h)
    _, S1 = phi_gamma(e * h)
    G1 = P1 @ S1
    nb = d + 1                                              # blocks u_{k-1} .. u_{k-d-1}
    N = n + m * nb
    Ad = np.zeros((N, N))
    Bd = np.zeros((N, m))
    Ad[:n, :n] = Phi
    Ad[:n, n + m * (nb - 1):] += G1                         # u_{k-d-1}
    if d == 0:
        Bd[:n] += G0
    else:
        Ad[:n, n + m * (d - 1):n + m * d] += G0              # u_{k-d}
    Bd[n:n + m] = np.eye(m)                                 # new u_{k-1} <- u_k
    if nb > 1:
        Ad[n + m:, n:n + m * (nb - 1)] = np.eye(m * (nb - 1))
    Cd = np.zeros((C.shape[0], N))
    Cd[:, :n] = C
    states = list(plant.state_labels) + [f"uprev{k + 1}_{s}" for k in range(nb)
                                         for s in PLANT_INPUTS]
    return _ss(Ad, Bd, Cd, np.zeros((C.shape[0], m)), h, states, PLANT_INPUTS, MEAS_NAMES,
               "plant_d_delayed")


def _rho_delayed(plant, ctrl_d, h, tau) -> float:
    return spectral_abscissa(closed_loop(plant_discrete_delayed(plant, h, tau), ctrl_d))


def delay_margin(plant, ctrl, ctrl_d=None, h: float | None = None, pade_order: int = 6,
                 verify: bool = True) -> dict:
    """Delay margin: continuous eigen-loci, Pade confirmation, sampled-loop margin.

    Parameters
    ----------
    plant : control.StateSpace
        Continuous plant.
    ctrl : control.StateSpace
        Continuous controller.
    ctrl_d : control.StateSpace, optional
        Discrete controller at period ``h``; with it the sampled loop's margin is computed.
    h : float, optional
        Control period, s.
    pade_order : int
        Order of the Pade check.
    verify : bool
        Check the sampled margin with the exact delayed discrete loop (eigenvalues at the two
        whole-period delays that bracket it).

    Returns
    -------
    dict
        ``continuous_s`` and ``continuous_frequency_rad_s`` (:func:`delay_margin_continuous`),
        ``pade_check`` (closed loop with a Pade delay of 0.98 and 1.02 times the margin), and
        with ``ctrl_d``: ``sampled_s`` (eigen-loci of the sampled loop L(exp(jwh)), whose phase
        a delay of n whole periods shifts by n w h, so n h < sampled_s is stable and the
        first n with n h > sampled_s is not), ``sampled_frequency_rad_s``,
        ``sampled_whole_periods`` (largest stable n) and ``sampled_check`` (spectral radius of
        the exact delayed loop at that n and at n + 1).
    """
    import control
    L = loop_at_plant_input(plant, ctrl)
    dc = delay_margin_continuous(L)
    out = dict(continuous_s=dc["delay_margin_s"], continuous_frequency_rad_s=dc["frequency_rad_s"],
               continuous_crossings=dc["crossings"])
    tc = dc["delay_margin_s"]
    if math.isfinite(tc):
        chk = {}
        for f in (0.98, 1.02):
            K = control.series(ctrl, _rename_inputs_c(pade_delay(f * tc, pade_order)))
            chk[f] = spectral_abscissa(control.feedback(plant, K, sign=1))
        out["pade_check"] = dict(order=pade_order, abscissa_at_0_98=chk[0.98],
                                 abscissa_at_1_02=chk[1.02],
                                 confirms=bool(chk[0.98] < 0 < chk[1.02]))
    if ctrl_d is not None and h:
        Pd = discretize_plant(plant, h)
        Ld = loop_at_plant_input(Pd, ctrl_d)
        dd = delay_margin_continuous(Ld, np.logspace(-4, math.log10(0.999 * math.pi / h), 7000))
        ts = dd["delay_margin_s"]
        n = int(math.ceil(ts / h - 1e-9)) - 1 if math.isfinite(ts) else None
        out.update(sampled_s=ts, sampled_frequency_rad_s=dd["frequency_rad_s"],
                   sampled_whole_periods=n)
        if verify and n is not None:
            r0 = _rho_delayed(plant, ctrl_d, h, n * h)
            r1 = _rho_delayed(plant, ctrl_d, h, (n + 1) * h)
            out["sampled_check"] = dict(periods=[n, n + 1], spectral_radius_minus_1=[r0, r1],
                                        confirms=bool(r0 < 0 <= r1))
    return out


def _rename_inputs_c(sys):
    return _ss(sys.A, sys.B, sys.C, sys.D, sys.dt, sys.state_labels, PLANT_INPUTS,
               [f"plant_{s}" for s in PLANT_INPUTS], sys.name)
