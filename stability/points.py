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

from controller import make_controller
from controller.config import POINT_VARIANTS, STACKED_VARIANTS
from controller.paper import P_PSI_BAR, P_Z_BAR, S_DDU, S_DU, S_U
from controller.types import MEASUREMENT_LAYOUT
from fmu_plant import Plant, ensure_fmu

from .common import PLANT_STATES, StabilityError, _ss
from .loop import modes, verdict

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
                   progress=None) -> dict:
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

    Returns
    -------
    dict
        ``sys`` (python-control StateSpace of A, dt = the period), ``modes`` (slowest first),
        ``stable``, ``slowest`` (s, 1/s), ``verdict``, ``equilibrium`` (pose and the residual
        image error), ``cross_check`` (predicted vs measured decay rate, ``agrees``),
        ``wall_time_s``.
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
            wall_time_s=time.perf_counter() - t0)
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
    return "\n".join(lines)


def points_json(r: dict) -> dict:
    """The result of :func:`analyse_points` as JSON-ready data (complex numbers as [re, im])."""
    def c(z):
        return [float(z.real), float(z.imag)]
    return dict(stable=r["stable"], slowest_1_s=c(r["slowest"]), verdict=r["verdict"],
                modes=[dict(s_1_s=c(m["s"]), eig=c(m["eig"]), zeta=m["zeta"],
                            time_constant_s=m["time_constant_s"]) for m in r["modes"]],
                states=r["states"], analysed_variant=r["analysed_variant"], A=r["sys"].A.tolist(), equilibrium=r["equilibrium"],
                cross_check=r["cross_check"], wall_time_s=r["wall_time_s"])
