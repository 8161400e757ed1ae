"""The closed loop and its modes; the loop broken at the plant input and its frequency response."""
from __future__ import annotations

import math

import numpy as np

from .common import MEAS_NAMES, PLANT_INPUTS, _ss

# ------------------------------------------------------------------------------------------
# closed loop, modes

def discretize_plant(plant, h: float):
    """The plant sampled with a zero-order hold at period ``h`` (s): ``control.c2d(.., 'zoh')``."""
    import control
    return control.c2d(plant, h, "zoh")


def input_delay_discrete(n_steps: int, h: float, n_inputs: int = 4):
    """z^-n_steps I as a discrete StateSpace (a shift register of n_inputs * n_steps states)."""
    n = n_inputs * n_steps
    if n_steps == 0:
        return _ss(np.zeros((0, 0)), np.zeros((0, n_inputs)), np.zeros((n_inputs, 0)),
                   np.eye(n_inputs), h, [], [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS,
                   "delay")
    A = np.zeros((n, n))
    A[n_inputs:, :-n_inputs] = np.eye(n - n_inputs)
    B = np.zeros((n, n_inputs))
    B[:n_inputs] = np.eye(n_inputs)
    C = np.zeros((n_inputs, n))
    C[:, -n_inputs:] = np.eye(n_inputs)
    states = [f"dly{k}_{s}" for k in range(n_steps) for s in PLANT_INPUTS]
    return _ss(A, B, C, np.zeros((n_inputs, n_inputs)), h, states,
               [f"cmd_{s}" for s in PLANT_INPUTS], PLANT_INPUTS, "delay")


def closed_loop(plant, ctrl, delay=None):
    """The closed loop plant <- controller, with the controller's feedback sign built in.

    Parameters
    ----------
    plant : control.StateSpace
        Inputs :data:`PLANT_INPUTS`, outputs :data:`MEAS_NAMES` (continuous or discrete).
    ctrl : control.StateSpace
        Inputs :data:`MEAS_NAMES`, outputs :data:`PLANT_INPUTS`, same time base.
    delay : control.StateSpace, optional
        Inserted between controller and plant (e.g. :func:`input_delay_discrete`).

    Returns
    -------
    control.StateSpace
        ``control.feedback(plant, ctrl, sign=+1)``: inputs = additive disturbances at the plant
        input (``d_u, d_tau_x, ...``, N), outputs = the measurement, states = plant states then
        controller states (then delay states).
    """
    import control
    K = ctrl if delay is None else control.series(ctrl, _rename_inputs(delay))
    cl = control.feedback(plant, K, sign=1)
    states = list(plant.state_labels) + [f"ctrl_{s}" for s in ctrl.state_labels]
    if delay is not None:
        states += list(delay.state_labels)
    return _ss(cl.A, cl.B, cl.C, cl.D, cl.dt, states, [f"d_{s}" for s in PLANT_INPUTS],
               MEAS_NAMES, "closed_loop")


def _rename_inputs(delay):
    return _ss(delay.A, delay.B, delay.C, delay.D, delay.dt, delay.state_labels, PLANT_INPUTS,
               [f"plant_{s}" for s in PLANT_INPUTS], "delay")


def modes(sys) -> list[dict]:
    """Eigenvalues of ``sys.A`` with damping, natural frequency and time constant.

    For a discrete system the continuous equivalent s = ln(z) / dt is used for wn, zeta, tau.

    Returns
    -------
    list of dict
        Sorted slowest first (largest Re s): ``eig`` (complex; z for discrete), ``s`` (complex,
        1/s), ``wn_rad_s``, ``zeta``, ``time_constant_s`` (-1/Re s; inf if Re s >= 0),
        ``period_s`` (2 pi / |Im s|, None if real), ``stable``.
    """
    lam = np.linalg.eigvals(sys.A)
    dt = sys.dt
    out = []
    for z in lam:
        if dt:
            s = complex(np.log(complex(z))) / dt if z != 0 else complex(-np.inf, 0.0)
        else:
            s = complex(z)
        wn = abs(s)
        out.append(dict(eig=complex(z), s=s, wn_rad_s=wn,
                        zeta=(-s.real / wn) if wn > 0 and np.isfinite(wn) else 1.0,
                        time_constant_s=(-1.0 / s.real) if s.real < 0 else math.inf,
                        period_s=(2 * math.pi / abs(s.imag)) if abs(s.imag) > 1e-12 else None,
                        stable=bool(abs(z) < 1.0) if dt else bool(s.real < 0)))
    out.sort(key=lambda d: -d["s"].real)
    return out


def spectral_abscissa(sys) -> float:
    """max Re(eig A) (continuous) or max |eig A| - 1 (discrete): < 0 iff asymptotically stable."""
    lam = np.linalg.eigvals(sys.A) if not isinstance(sys, np.ndarray) else np.linalg.eigvals(sys)
    if getattr(sys, "dt", 0):
        return float(np.max(np.abs(lam)) - 1.0)
    return float(np.max(lam.real))


#: Damping ratio below which a stable oscillatory mode is reported as "oscillates".
OSCILLATION_ZETA = 0.02


def verdict(mode: dict) -> str:
    """"diverges" | "oscillates" (stable, zeta < OSCILLATION_ZETA) | "converges" for the
    slowest mode of a closed loop (see :func:`modes`)."""
    if not mode["stable"]:
        return "diverges"
    if mode["period_s"] is not None and mode["zeta"] < OSCILLATION_ZETA:
        return "oscillates"
    return "converges"


# ------------------------------------------------------------------------------------------
# loop broken at the plant input

def loop_at_plant_input(plant, ctrl):
    """L = -K P (4 x 4), the loop broken at the plant input, negative-feedback convention.

    Returns
    -------
    control.StateSpace
        Inputs: the plant inputs (N), outputs: the negated controller outputs (N), same names
        with prefixes ``in_`` / ``ret_``; I + L is the return difference.
    """
    import control
    L = -control.series(plant, ctrl)
    return _ss(L.A, L.B, L.C, L.D, L.dt, L.state_labels, [f"in_{s}" for s in PLANT_INPUTS],
               [f"ret_{s}" for s in PLANT_INPUTS], "L")


def loop_channel(plant, ctrl, i: int):
    """SISO loop L_i seen at plant input i with the other three channels closed.

    Parameters
    ----------
    plant, ctrl : control.StateSpace
        As for :func:`closed_loop` (same time base).
    i : int
        0..3, index into :data:`PLANT_INPUTS`.

    Returns
    -------
    control.StateSpace
        1 x 1, negative-feedback convention (the loop-at-a-time margins are those of L_i).
    """
    A, B, C = plant.A, plant.B, plant.C
    Ak, Bk, Ck, Dk = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    So = np.eye(4)
    So[i, i] = 0.0
    nk = Ak.shape[0]
    Acl = np.block([[A + B @ So @ Dk @ C, B @ So @ Ck], [Bk @ C, Ak]])
    Bcl = np.concatenate([B[:, i], np.zeros(nk)])[:, None]
    Ccl = -np.concatenate([Dk[i] @ C, Ck[i]])[None, :]
    return _ss(Acl, Bcl, Ccl, np.zeros((1, 1)), plant.dt,
               list(plant.state_labels) + [f"ctrl_{s}" for s in ctrl.state_labels],
               [f"in_{PLANT_INPUTS[i]}"], [f"ret_{PLANT_INPUTS[i]}"], f"L_{PLANT_INPUTS[i]}")


def default_omega(dt=None, n: int = 3000) -> np.ndarray:
    """Frequency grid, rad/s: 1e-3 .. 1e3 (continuous) or .. 0.999 pi / dt (discrete)."""
    hi = 3.0 if not dt else math.log10(0.999 * math.pi / dt)
    return np.logspace(-3, hi, n)


def freq_response(sys, omega) -> np.ndarray:
    """Complex frequency response, shape (len(omega), n_out, n_in): G(jw) or G(exp(jw dt))."""
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    pts = np.exp(1j * omega * sys.dt) if sys.dt else 1j * omega
    lam, V = np.linalg.eig(A)
    if np.linalg.cond(V) < 1e8:                        # diagonalisable: fast and accurate
        Cv, Bv = C @ V, np.linalg.solve(V, B)
        return np.einsum("ik,wk,kj->wij", Cv, 1.0 / (pts[:, None] - lam[None, :]), Bv) + D
    n = A.shape[0]
    return np.array([C @ np.linalg.solve(s * np.eye(n) - A, B) + D for s in pts])
