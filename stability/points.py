"""Stability of the several-point loop (variants "partitioned" and "ibvs-calibrated-points").

The single-point analysis (stability.analysis) builds the loop from a linearised plant and a
linearised controller. The several-point controllers add outer loops (the height and yaw targets
moving with the image) and read n pixels, so here the **whole sampled closed loop** is
linearised at once: one control period of the direct loop (controller step on the FMU's outputs
and points, then the FMU's RK4 period over Model Exchange, identical in arithmetic to its
Co-Simulation step) as a map x_k -> x_{k+1}, differentiated by central differences at the
equilibrium the nonlinear loop converges to (the goal pose, hovering).

State (:data:`STATE_LABELS`, 29): the plant's 12 (NED position m and velocity m/s, the body-axis
attitude error of the quaternion chart rad, body rates rad/s) and the controller's 17: thrust u
N and its rate u' N/s and u'' N/s^2 (held over a period), the robust reference filter's rows
r_f, r_f', r_f'', r_f''' (NED, m/s and derivatives), and the moving targets z_bar m and psi_bar
rad. The paper-points variants (controller/paper_points.py) have no reference filter: their
state is the plant's 12 and u, u', u'', z_bar, psi_bar (:data:`STACKED_STATE_LABELS`, 17), and
they are analysed **frozen** ("paper-points-noadapt", Theta-hat held at theta0): with eq. 37 on,
the 119 entries of Theta-hat would be states too, most of them unobservable from the hover at the
goal (an eigenvalue 1 per direction the stored images do not excite), so the linearisation would
say "marginal" about the estimator rather than anything about the loop. The robust law's learned Jacobian is frozen at its theta-hat value (``learn_jacobian`` off,
as stability.controller_lin.frozen_config does for the single point: at rest the RLS makes no
update); its PI integral and tilt tracking are off in the several-point scenario.

Result (:func:`analyse_points`): the discrete A (python-control ``StateSpace``, dt = the
period), its modes (stability.loop.modes: slowest first), and a nonlinear cross-check: the loop
started on the slowest mode's eigenvector decays at the predicted rate (the deviation projected
on the left eigenvector, a log-linear fit).
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time

import numpy as np
from scipy.optimize import brentq

from controller import make_controller
from controller.config import POINT_VARIANTS, STACKED_VARIANTS
from controller.paper import P_PSI_BAR, P_Z_BAR, S_DDU, S_DU, S_U
from controller.types import MEASUREMENT_LAYOUT
from fmu_plant import Plant, ensure_fmu

from .common import PLANT_INPUTS, PLANT_STATES, StabilityError, _ss
from .delay import delay_margin_continuous
from .loop import default_omega, loop_at_plant_input, loop_channel, modes, verdict
from .margins import mimo_margins, siso_margins

#: the closed loop's state, in A's order (module docstring)
STATE_LABELS = PLANT_STATES + ("u", "du", "ddu") + tuple(
    f"{row}_{axis}" for row in ("rf", "rf1", "rf2", "rf3") for axis in "ned") + ("z_bar", "psi_bar")
#: central-difference step of each state, in its unit
_STEPS = np.array([1e-4] * 3 + [1e-5] * 3 + [1e-6] * 3 + [1e-6] * 3 + [1e-4, 1e-4, 1e-3]
                  + [1e-6] * 12 + [1e-4, 1e-6])
#: the closed loop's state with the paper-points law (no reference filter), and its steps
STACKED_STATE_LABELS = PLANT_STATES + ("u", "du", "ddu", "z_bar", "psi_bar")
_STACKED_STEPS = np.r_[_STEPS[:15], _STEPS[-2:]]


@dataclasses.dataclass
class _Snapshot:
    """The closed loop at a period boundary: FMU continuous states (13, ME order), controller
    (a deep copy), time, s."""

    x: np.ndarray
    ctrl: object
    t: float


class _Loop:
    """One control period of the direct loop over the FMU's Model Exchange interface."""

    def __init__(self, scenario, fmu_path=None):
        cfg = scenario.controller_cfg
        if cfg.variant not in POINT_VARIANTS:
            raise StabilityError(f"stability.points analyses {POINT_VARIANTS}, not {cfg.variant!r}")
        self.cfg = dataclasses.replace(cfg, robust=dataclasses.replace(cfg.robust, learn_jacobian=False))
        stacked = cfg.variant in STACKED_VARIANTS
        if stacked:                       # analysed frozen (module docstring)
            self.cfg = dataclasses.replace(self.cfg, variant="paper-points-noadapt")
        self.labels = STACKED_STATE_LABELS if stacked else STATE_LABELS
        self.steps = _STACKED_STEPS if stacked else _STEPS
        self.h = scenario.period_s
        self.plant = Plant(fmu_path or ensure_fmu(), scenario.plant_params, interface="me",
                           instance_name="stability-points")
        names = self.plant.output_vector_names
        self._idx = np.array([names.index(n) for n in MEASUREMENT_LAYOUT])
        self._z = np.empty(len(MEASUREMENT_LAYOUT))

    def close(self) -> None:
        self.plant.close()

    def start(self) -> _Snapshot:
        """The scenario's initial state with a fresh controller."""
        return _Snapshot(self.plant.continuous_states(), make_controller(self.cfg), 0.0)

    def _advance(self, ctrl, t: float) -> None:
        """One period from the plant's current state: ``ctrl`` steps in place at t."""
        p = self.plant
        p.output_vector().take(self._idx, out=self._z)
        px, depth, vis = p.features()
        cmd = ctrl.step_points(t, self._z, px, depth, vis)
        p.set_inputs(cmd.u, *cmd.tau)
        p.do_step(self.h)

    def period(self, s: _Snapshot) -> _Snapshot:
        """The snapshot one period later (``s`` is not changed)."""
        return self.run(s, self.h)

    def run(self, s: _Snapshot, duration_s: float) -> _Snapshot:
        """The snapshot after ``duration_s`` (``s`` is not changed: its controller is copied)."""
        ctrl, t = copy.deepcopy(s.ctrl), s.t
        self.plant.set_continuous_states(s.x)
        for _ in range(int(round(duration_s / self.h))):
            self._advance(ctrl, t)
            t += self.h
        return _Snapshot(self.plant.continuous_states(), ctrl, t)


def _ctrl_vec(ctrl) -> np.ndarray:
    """The controller's dynamic states (module docstring): 17 with the robust chain's reference
    filter ``_f``, 5 without (paper-points)."""
    inner = ctrl.inner
    st, prm = inner._st, inner._prm
    f = inner._f.ravel() if hasattr(inner, "_f") else np.zeros(0)
    return np.concatenate([[st[S_U], st[S_DU], st[S_DDU]], f, [prm[P_Z_BAR], prm[P_PSI_BAR]]])


def _set_ctrl_vec(ctrl, c: np.ndarray) -> None:
    inner = ctrl.inner
    inner._st[S_U], inner._st[S_DU], inner._st[S_DDU] = c[0], c[1], c[2]
    if hasattr(inner, "_f"):
        inner._f[:] = c[3:15].reshape(4, 3)
    inner._prm[P_Z_BAR], inner._prm[P_PSI_BAR] = c[-2], c[-1]


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _perturbed(s: _Snapshot, d: np.ndarray) -> _Snapshot:
    """``s`` moved by d (the loop's labels) in STATE_LABELS coordinates (attitude through the chart)."""
    x = s.x.copy()
    x[0:6] += d[0:6]
    a = d[6:9]
    ang = float(np.linalg.norm(a))
    dq = np.r_[math.cos(ang / 2), (math.sin(ang / 2) / ang) * a if ang > 0 else np.zeros(3)]
    x[6:10] = _quat_mul(x[6:10], dq)
    x[10:13] += d[9:12]
    ctrl = copy.deepcopy(s.ctrl)
    _set_ctrl_vec(ctrl, _ctrl_vec(ctrl) + d[12:])
    return _Snapshot(x, ctrl, s.t)


def _coords(s: _Snapshot, ref: _Snapshot) -> np.ndarray:
    """``s`` in STATE_LABELS coordinates relative to ``ref`` (attitude: the chart at ref)."""
    q0 = ref.x[6:10]
    dq = _quat_mul(q0 * np.array([1.0, -1.0, -1.0, -1.0]), s.x[6:10])     # q0^* (x) q
    att = 2.0 * dq[1:] * (1.0 if dq[0] >= 0 else -1.0)
    return np.concatenate([s.x[0:6] - ref.x[0:6], att, s.x[10:13] - ref.x[10:13],
                           _ctrl_vec(s.ctrl) - _ctrl_vec(ref.ctrl)])


def linearize_points(loop: _Loop, eq: _Snapshot) -> np.ndarray:
    """The sampled closed loop's A (29, 29; 17 for paper-points: ``loop.labels``) at ``eq`` by
    central differences of one period."""
    nxt = loop.period(eq)
    n = len(loop.labels)
    A = np.empty((n, n))
    for j in range(n):
        d = np.zeros(n)
        d[j] = loop.steps[j]
        plus = _coords(loop.period(_perturbed(eq, d)), nxt)
        minus = _coords(loop.period(_perturbed(eq, -d)), nxt)
        A[:, j] = (plus - minus) / (2 * loop.steps[j])
    return A


def analyse_points(scenario, fmu_path=None, settle_s: float = 150.0, check_s: float = 40.0,
                   progress=None, margins: bool = True, delay_check_s: float = 40.0) -> dict:
    """Linearised stability of a several-point scenario's loop, with a nonlinear cross-check.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
        one of controller.config.POINT_VARIANTS (the paper-points variants analysed frozen).
    settle_s : float
        Simulated time the nonlinear loop runs from the scenario's start to reach the
        equilibrium, s.
    check_s : float
        Simulated time of the cross-check run, s.
    progress : callable(str) or None
    margins : bool
        Also break the loop at the plant input (:func:`split_points_loop`) for its margins
        (:func:`points_margins`) and check the delay margin on the nonlinear loop
        (:func:`delay_cross_check`, runs of ``delay_check_s``; 0: no check).

    Returns
    -------
    dict
        ``sys`` (python-control StateSpace of A, dt = the period), ``modes`` (slowest first),
        ``stable``, ``slowest`` (s, 1/s), ``verdict``, ``equilibrium`` (pose and the residual
        image error), ``cross_check`` (predicted vs measured decay rate, ``agrees``),
        ``wall_time_s``; with ``margins``: ``margins`` (:func:`points_margins`, plus
        ``split_error``: max |A of plant and controller composed - A|, and ``delay_check``).
    """
    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    loop = _Loop(scenario, fmu_path)
    try:
        say(f"settling the nonlinear loop for {settle_s:g} s")
        eq = loop.run(loop.start(), settle_s)
        step = _coords(loop.period(eq), eq)
        say(f"linearising one period ({2 * len(loop.labels)} perturbed periods)")
        A = linearize_points(loop, eq)
        sys = _ss(A, np.zeros((len(A), 1)), np.eye(len(A)), np.zeros((len(A), 1)), loop.h,
                  loop.labels, ["none"], loop.labels, "points_loop")
        ms = modes(sys)
        slow = ms[0]
        # cross-check: start on the slowest mode (its real part), follow the left-eigenvector coordinate
        lam, V = np.linalg.eig(A)
        i = int(np.argmin(np.abs(lam - slow["eig"])))
        W = np.linalg.inv(V)
        v = np.real(V[:, i])
        # sized so that no state moves more than 2000 finite-difference steps (0.2 m, 0.02 m/s,
        # 2 mrad, 0.2 N, ...): small, but far above the equilibrium's residual motion
        scale = 2000.0 / float(np.max(np.abs(v) / loop.steps))
        say(f"cross-check: {check_s:g} s from the slowest mode")
        s = _perturbed(eq, scale * v)
        ts, eta = [], []
        ref_drift = step                      # the equilibrium's own residual motion per period
        n_per = int(round(0.5 / loop.h))
        for k in range(int(round(check_s / 0.5))):
            s = loop.run(s, 0.5)
            dev = _coords(s, eq) - ref_drift * (k + 1) * n_per
            ts.append(s.t - eq.t)
            eta.append(complex(W[i] @ dev))
        ts, eta = np.array(ts), np.array(eta)
        m = ts >= 5.0
        rate = float(np.polyfit(ts[m], np.log(np.abs(eta[m])), 1)[0])
        pred = float(slow["s"].real)
        agrees = abs(rate - pred) <= 0.1 * abs(pred) + 0.002
        marg = None
        if margins:
            say("margins: the loop broken at the plant input")
            P, K, u_eq = split_points_loop(loop, eq)
            marg = points_margins(P, K)
            marg["split_error"] = float(np.max(np.abs(composed_loop(P, K) - A)))
            if delay_check_s > 0:
                say(f"delay margin against the nonlinear loop ({delay_check_s:g} s runs)")
                marg["delay_check"] = delay_cross_check(loop, eq, P, K, u_eq,
                                                        marg["delay"]["whole_periods"],
                                                        marg["delay"]["frequency_rad_s"],
                                                        duration_s=delay_check_s)
        ctrl = eq.ctrl
        p = loop.plant
        p.set_continuous_states(eq.x)
        px, _, _ = p.features()
        rms = float(np.sqrt(np.mean(np.sum((px - scenario.targets.points_d) ** 2, axis=1))))
        return dict(
            sys=sys, modes=ms, states=list(loop.labels), analysed_variant=loop.cfg.variant, stable=bool(all(mo["stable"] for mo in ms)), slowest=slow["s"],
            verdict=verdict(slow),
            equilibrium=dict(t_s=eq.t, position_ned_m=eq.x[0:3].tolist(), z_bar_m=float(ctrl.z_bar),
                             psi_bar_rad=float(ctrl.psi_bar), image_error_rms_px=rms,
                             drift_per_period=float(np.linalg.norm(step))),
            cross_check=dict(predicted_rate_1_s=pred, measured_rate_1_s=rate, agrees=bool(agrees),
                             duration_s=check_s),
            margins=marg, wall_time_s=time.perf_counter() - t0)
    finally:
        loop.close()


def points_summary_text(r: dict) -> str:
    """The result of :func:`analyse_points` as lines of text."""
    s = r["slowest"]
    eq = r["equilibrium"]
    lines = [f"stable: {r['stable']}; slowest mode {s.real:+.4f} {s.imag:+.4f}j 1/s "
             f"(time constant {(-1 / s.real if s.real < 0 else math.inf):.2f} s): {r['verdict']}",
             f"equilibrium after {eq['t_s']:.0f} s: position {np.round(eq['position_ned_m'], 3).tolist()} m, "
             f"z_bar {eq['z_bar_m']:.3f} m, psi_bar {eq['psi_bar_rad']:.4f} rad, "
             f"residual {eq['image_error_rms_px']:.2g} px RMS",
             "slowest modes: " + ", ".join(f"{m['s'].real:+.3f}{m['s'].imag:+.3f}j" for m in r["modes"][:6])]
    c = r["cross_check"]
    lines.append(f"nonlinear decay from the slowest mode: measured {c['measured_rate_1_s']:.4f} 1/s vs "
                 f"predicted {c['predicted_rate_1_s']:.4f} ({'agrees' if c['agrees'] else 'DISAGREES'})")
    m = r.get("margins")
    if m is not None:
        g, d, mi = m["gain"], m["delay"], m["mimo"]
        lines.append(f"margins at the plant input: gain x{g['lower']:.3f} .. x{g['upper']:.3f} (all four inputs "
                     f"at once); delay {d['delay_margin_s']:.3f} s ({d['whole_periods']} periods; eigen-loci "
                     f"{d['eigen_loci_s']:.4f} s at {d['frequency_rad_s']:.2f} rad/s); disk (multiloop) "
                     f"{mi['disk_margin_multiloop']:.3f}: gain x{mi['disk_gain_margin_multiloop'][0]:.2f} .. "
                     f"x{mi['disk_gain_margin_multiloop'][1]:.2f}, phase +-{mi['disk_phase_margin_deg_multiloop']:.1f} deg")
        lines.append("loop at a time: " + "; ".join(
            f"{k} PM {v['phase_margin_deg']:.1f} deg, GM x{v['gain_margin_lower']:.2f}..x{v['gain_margin']:.3g}"
            for k, v in m["channels"].items()))
        dc = m.get("delay_check")
        if dc is not None:
            lines.append("delay margin on the nonlinear loop: " + "; ".join(
                f"{x['delay_s']:.3f} s: measured {x['measured_rate_1_s']:+.4f} vs predicted "
                f"{x['predicted_rate_1_s']:+.4f} 1/s" for x in dc["runs"])
                + f" ({'agrees' if dc['agrees'] else 'DISAGREES'})")
    return "\n".join(lines)


def points_json(r: dict) -> dict:
    """The result of :func:`analyse_points` as JSON-ready data (complex numbers as [re, im])."""
    def c(z):
        return [float(z.real), float(z.imag)]
    return dict(stable=r["stable"], slowest_1_s=c(r["slowest"]), verdict=r["verdict"],
                modes=[dict(s_1_s=c(m["s"]), eig=c(m["eig"]), zeta=m["zeta"],
                            time_constant_s=m["time_constant_s"]) for m in r["modes"]],
                states=r["states"], analysed_variant=r["analysed_variant"], A=r["sys"].A.tolist(),
                equilibrium=r["equilibrium"], cross_check=r["cross_check"], margins=r.get("margins"),
                wall_time_s=r["wall_time_s"])


# ------------------------------------------------------------------------------------------
# the loop broken at the plant input: margins

#: central-difference step of each plant input: thrust u N, then tau_x, tau_y, tau_z N
_INPUT_STEPS = np.array([1e-4, 1e-5, 1e-5, 1e-5])
_N_PLANT = len(PLANT_STATES)


def _plant_period(loop: _Loop, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """FMU continuous states (13,) one period after ``x`` with the inputs ``u`` (4,) held."""
    p = loop.plant
    p.set_continuous_states(x)
    p.set_inputs(*u)
    p.do_step(loop.h)
    return p.continuous_states()


def _controller_step(loop: _Loop, s: _Snapshot) -> tuple[np.ndarray, np.ndarray]:
    """The command (u, tau_x, tau_y, tau_z) (4,) the controller of ``s`` gives on the plant
    state of ``s``, and its states after that step (``loop.labels[12:]``) (``s`` is not changed)."""
    p, ctrl = loop.plant, copy.deepcopy(s.ctrl)
    p.set_continuous_states(s.x)
    p.output_vector().take(loop._idx, out=loop._z)
    px, depth, vis = p.features()
    cmd = ctrl.step_points(s.t, loop._z, px, depth, vis)
    return np.array([cmd.u, *cmd.tau]), _ctrl_vec(ctrl)


def split_points_loop(loop: _Loop, eq: _Snapshot):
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
    u_eq, c_next = _controller_step(loop, eq)
    x_next = _plant_period(loop, eq.x, u_eq)

    def plant_coords(x):
        return _coords(_Snapshot(x, eq.ctrl, eq.t), _Snapshot(x_next, eq.ctrl, eq.t))[:_N_PLANT]

    Ap, Bp = np.empty((_N_PLANT, _N_PLANT)), np.empty((_N_PLANT, 4))
    Ak, Bk = np.empty((n_c, n_c)), np.empty((n_c, _N_PLANT))
    Ck, Dk = np.empty((4, n_c)), np.empty((4, _N_PLANT))
    for j in range(len(loop.labels)):
        d = np.zeros(len(loop.labels))
        d[j] = loop.steps[j]
        (up, cp), (um, cm_) = (_controller_step(loop, _perturbed(eq, sgn * d)) for sgn in (1.0, -1.0))
        du, dc = (up - um) / (2 * loop.steps[j]), (cp - cm_) / (2 * loop.steps[j])
        if j < _N_PLANT:
            Dk[:, j], Bk[:, j] = du, dc
            xp, xm = (_perturbed(eq, sgn * d).x for sgn in (1.0, -1.0))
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


def run_delayed(loop: _Loop, s: _Snapshot, register: np.ndarray, duration_s: float,
                ref: _Snapshot, u_ref: np.ndarray, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The nonlinear loop from ``s`` with its commands delayed by n whole periods, as
    run_core.direct does for ``run.input_delay_s``.

    Parameters
    ----------
    register : ndarray, shape (n, 4)
        The n commands (u, tau_x, tau_y, tau_z; N) already on their way at the start, newest
        first (row n - 1 is applied in the first period).
    ref, u_ref : _Snapshot, ndarray (4,)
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
        p.output_vector().take(loop._idx, out=loop._z)
        px, depth, vis = p.features()
        cmd = ctrl.step_points(t, loop._z, px, depth, vis)
        fifo.append(np.array([cmd.u, *cmd.tau]))
        p.set_inputs(*fifo.pop(0))
        p.do_step(loop.h)
        t += loop.h
        if (k + 1) % every == 0:
            ts.append(t - s.t)
            x = _coords(_Snapshot(p.continuous_states(), ctrl, t), ref)
            dev.append(np.concatenate([x, (np.array(fifo[::-1]) - u_ref).ravel()]))
    return np.array(ts), np.array(dev)


def delay_cross_check(loop: _Loop, eq: _Snapshot, P, K, u_eq: np.ndarray, whole_periods: int,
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
        start = _perturbed(eq, v[:nl])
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
