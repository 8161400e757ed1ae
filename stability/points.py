"""Stability of the several-point loop (the variants of controller.config.POINT_VARIANTS).

The single-point analysis (stability.analysis) builds the loop from a linearised plant and a
linearised controller. The several-point controllers add outer loops (the height and yaw targets
moving with the image) and read n pixels, so here the **whole sampled closed loop** is
linearised at once: one control period of the direct loop (controller step on the FMU's outputs
and points, then the FMU's RK4 period over Model Exchange, identical in arithmetic to its
Co-Simulation step) as a map x_k -> x_{k+1}, differentiated by central differences at the
equilibrium the nonlinear loop converges to (the goal pose, hovering).

The loop and its coordinates: stability.points_loop; the margins at the plant input:
stability.points_margins.

Result (:func:`analyse_points`): the discrete A (python-control ``StateSpace``, dt = the
period), its modes (stability.loop.modes: slowest first), and a nonlinear cross-check: the loop
started on the slowest mode's eigenvector decays at the predicted rate (the deviation projected
on the left eigenvector, a log-linear fit); with ``margins``, the loop broken at the plant input.
"""
from __future__ import annotations

import math
import time

import numpy as np

from .common import _ss
from .loop import modes, verdict
from .points_loop import PointsLoop, coords, linearize_points, perturbed
from .points_margins import composed_loop, delay_cross_check, points_margins, split_points_loop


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
    loop = PointsLoop(scenario, fmu_path)
    try:
        say(f"settling the nonlinear loop for {settle_s:g} s")
        eq = loop.run(loop.start(), settle_s)
        step = coords(loop.period(eq), eq)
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
        s = perturbed(eq, scale * v)
        ts, eta = [], []
        ref_drift = step                      # the equilibrium's own residual motion per period
        n_per = int(round(0.5 / loop.h))
        for k in range(int(round(check_s / 0.5))):
            s = loop.run(s, 0.5)
            dev = coords(s, eq) - ref_drift * (k + 1) * n_per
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
