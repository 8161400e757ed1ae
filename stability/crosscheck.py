"""Nonlinear cross-checks of the linear predictions in the FMU co-simulation."""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from run_core.direct import run_direct
from run_core.results import convergence_verdict, read_trajectory

from .controller_lin import frozen_config, linearize_controller
from .delay import _rename_inputs_c, pade_delay
from .loop import closed_loop, modes, verdict
from .report import StabilityReport, _jsonable

# ------------------------------------------------------------------------------------------
# nonlinear cross-checks (FMU co-simulation, run_core.direct.run_direct)

#: Default initial perturbation from the equilibrium: NED position m, yaw rad (~8.6 px).
DEFAULT_PERTURBATION = {"x": 0.4, "y": -0.3, "z": 0.2, "psi": 0.02}


def nonlinear_run(report: StabilityReport, duration_s: float = 30.0, k1_scale: float = 1.0,
                  delay_s: float = 0.0, perturbation: dict | None = None, out_dir=None,
                  estimate=None) -> dict:
    """Fly the nonlinear FMU loop from the equilibrium plus a perturbation.

    The controller is the one analysed (theta-hat frozen at the report's estimate, K1 x
    ``k1_scale``); ``delay_s`` is the scenario's input delay (whole periods, run_core.direct).
    The FMU is the report's (``report.fmu_path``: the one linearised, FMI 2.0 or 3.0).

    Parameters
    ----------
    report : StabilityReport
    duration_s : float
        Simulated time, s.
    k1_scale : float
    delay_s : float
        Input delay, s (rounded to whole control periods by the co-simulation).
    perturbation : dict, optional
        Offsets of the initial state: keys x, y, z (m), vx, vy, vz (m/s), phi, theta, psi
        (rad), p, q, r (rad/s).  Default :data:`DEFAULT_PERTURBATION`.
    out_dir : path, optional
        Where run_direct writes; default a temporary folder (removed).
    estimate : optional
        theta-hat of the run (:func:`estimate_theta`); default the report's.

    Returns
    -------
    dict
        ``summary`` (run_direct's), ``t`` (n,), ``dev`` (n, 14) deviation of the closed-loop
        state (plant states with att = Euler angles - equilibrium, first order equal; u - u*,
        u' from central differences of the applied thrust, valid without delay), ``pixel_err``
        (n, 2) px, ``image_error_px`` (n,).
    """
    import shutil
    import tempfile
    sc, eq = report.scenario, report.equilibrium
    pert = dict(DEFAULT_PERTURBATION if perturbation is None else perturbation)
    names = {"x": "x0", "y": "y0", "z": "z0", "vx": "vx0", "vy": "vy0", "vz": "vz0",
             "phi": "phi0", "theta": "theta0", "psi": "psi0", "p": "p0", "q": "q0", "r": "r0"}
    base = {"x0": eq.x13[0], "y0": eq.x13[1], "z0": eq.x13[2], "vx0": 0.0, "vy0": 0.0,
            "vz0": 0.0, "phi0": eq.euler[0], "theta0": eq.euler[1], "psi0": eq.euler[2],
            "p0": 0.0, "q0": 0.0, "r0": 0.0}
    for k, v in pert.items():
        if k not in names:
            raise ValueError(f"unknown perturbation {k!r}; known: {sorted(names)}")
        base[names[k]] += float(v)
    pp = dict(sc.plant_params)
    pp.update(base)
    cfg = frozen_config(sc, report.estimate if estimate is None else estimate, k1_scale)
    run_sc = dataclasses.replace(sc, plant_params=pp, controller_cfg=cfg, duration_s=duration_s,
                                 input_delay_s=delay_s)
    tmp = None
    if out_dir is None:
        tmp = out_dir = tempfile.mkdtemp(prefix="helivs_stability_")
    try:
        summary = run_direct(run_sc, out_dir, fmu_path=report.fmu_path)
        tr = read_trajectory(Path(out_dir) / "trajectory.csv")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    ok = np.isfinite(tr["u"])
    tr = {c: v[ok] for c, v in tr.items()}
    h = sc.period_s
    dev = np.column_stack([tr["x"] - eq.x13[0], tr["y"] - eq.x13[1], tr["z"] - eq.x13[2],
                           tr["vx"], tr["vy"], tr["vz"], tr["phi"] - eq.euler[0],
                           tr["theta"] - eq.euler[1], tr["psi"] - eq.euler[2], tr["p"],
                           tr["q"], tr["r"], tr["u"] - eq.u[0],
                           np.gradient(tr["u"], h) if len(tr["t"]) > 2 else np.zeros(len(tr["t"]))])
    perr = np.column_stack([tr["img_u"] - eq.pixel[0], tr["img_v"] - eq.pixel[1]])
    return dict(summary=summary, t=tr["t"], dev=dev, pixel_err=perr,
                image_error_px=np.hypot(perr[:, 0], perr[:, 1]), k1_scale=k1_scale,
                delay_s=summary.get("input_delay_s", delay_s), perturbation=pert)


def modal_decay(report: StabilityReport, run: dict, t_start: float = 3.0) -> dict:
    """Decay rate of the slowest mode measured in a nonlinear run, vs the prediction.

    The modal coordinate eta = w^H dev (w: left eigenvector of the sampled closed loop's slowest
    mode) evolves as exp(s t) in the linear model whatever the other modes do, so the slope of
    log|eta(t)| over [t_start, end] measures Re s and the slope of its phase Im s.  Only valid
    for a run without input delay and with the report's K1 (``run["k1_scale"]``).

    Returns
    -------
    dict
        ``predicted_rate_1_s`` (Re s), ``measured_rate_1_s``, ``predicted_frequency_rad_s``,
        ``measured_frequency_rad_s``, ``rel_error`` |measured - predicted| / |predicted|, and
        ``linear_vs_nonlinear_px`` (max over the run of |pixel error of the nonlinear run -
        that of the linear sampled loop from the same initial state|) with the
        ``initial_image_error_px``.
    """
    sc, eq = report.scenario, report.equilibrium
    if run["delay_s"]:
        raise ValueError("modal_decay needs a run without input delay")
    if run["k1_scale"] == 1.0:
        cl = report.closed_loop_sampled
    else:
        lin = linearize_controller(sc, eq, report.estimate, k1_scale=run["k1_scale"])
        cl = closed_loop(report.plant_sampled, lin.discrete)
    lam, V = np.linalg.eig(cl.A)
    W = np.linalg.inv(V)
    s = np.log(lam.astype(complex)) / sc.period_s
    i = int(np.argmax(s.real))
    t, dev = run["t"][1:-1], run["dev"][1:-1]
    # the trajectory holds the plant and (u, u'); a variant with more controller states (the
    # robust reference filter) is projected on those: exact for the slowest mode's decay as long
    # as the left eigenvector's weight on the unlogged states is small (reported)
    n = dev.shape[1]
    unlogged = float(np.linalg.norm(W[i][n:]) / np.linalg.norm(W[i])) if W.shape[1] > n else 0.0
    eta = dev @ W[i][:n]
    m = t >= t_start
    rate = float(np.polyfit(t[m], np.log(np.abs(eta[m])), 1)[0])
    freq = float(abs(np.polyfit(t[m], np.unwrap(np.angle(eta[m])), 1)[0]))
    # the linear sampled loop from the same initial state (controller at its equilibrium)
    x = np.zeros(cl.A.shape[0])
    x[:12] = run["dev"][0, :12]
    ylin = np.empty((len(run["t"]), 2))
    for k in range(len(run["t"])):
        ylin[k] = cl.C[12:14] @ x
        x = cl.A @ x
    diff = float(np.max(np.abs(ylin - run["pixel_err"])))
    return dict(predicted_rate_1_s=float(s[i].real), measured_rate_1_s=rate,
                predicted_frequency_rad_s=float(abs(s[i].imag)), measured_frequency_rad_s=freq,
                rel_error=abs(rate - s[i].real) / abs(s[i].real),
                linear_vs_nonlinear_px=diff, unlogged_state_weight=unlogged,
                initial_image_error_px=float(run["image_error_px"][0]), t_start_s=t_start)


def convergence(run: dict, window_s: float = 5.0) -> dict:
    """Did a nonlinear run converge?  Compares the image error in the first and last windows.

    Returns
    -------
    dict
        ``first_max_px`` (max |Dy| over the first ``window_s``), ``last_max_px`` (over the last),
        ``diverged`` / ``reason`` (run_direct's), ``verdict``: "converges" (not diverged and
        last < first / 2), "diverges" (diverged or last > first) or "inconclusive".
    """
    t, e = run["t"], run["image_error_px"]
    first = float(np.nanmax(e[t <= t[0] + window_s]))
    last = float(np.nanmax(e[t >= t[-1] - window_s]))
    dv = bool(run["summary"]["diverged"])
    v = convergence_verdict(first, last, dv)
    return dict(first_max_px=first, last_max_px=last, diverged=dv,
                reason=run["summary"]["reason"], sim_time_s=float(t[-1]), verdict=v)


def predicted_with_delay(report: StabilityReport, delay_s: float, pade_order: int = 6) -> dict:
    """Slowest (or most unstable) mode of the continuous loop with a Pade input delay."""
    import control
    K = control.series(report.controller.continuous,
                       _rename_inputs_c(pade_delay(delay_s, pade_order)))
    mo = modes(control.feedback(report.plant, K, sign=1))[0]
    return dict(s=mo["s"], stable=mo["stable"], verdict=verdict(mo))


#: longest nonlinear run of a cross-check near a margin, s of simulated time
MAX_CHECK_S = 600.0


def nonlinear_cross_check(report: StabilityReport, duration_s: float = 30.0,
                          delay_factors=(0.7, 1.5), k1_factors=(0.9, 1.1),
                          decay_k1=(1.0,), out_dir=None, progress=None) -> dict:
    """The nonlinear cross-checks of the issue, in the FMU co-simulation.

    1. ``decay``: from :data:`DEFAULT_PERTURBATION`, the slowest mode decays at the predicted
       rate (:func:`modal_decay`; for each K1 factor in ``decay_k1``).
    2. ``delay``: input delays of ``delay_factors`` x the sampled delay margin (rounded to whole
       periods): converge below, not above (:func:`convergence`).
    3. ``k1``: K1 x ``k1_factors`` x the K1 gain margin: converge below, not above (a run
       predicted to converge lasts until the predicted slowest mode has halved twice over,
       ``duration_s`` at least, :data:`MAX_CHECK_S` at most).

    ``progress`` (callable(str) or None) is told each nonlinear run as it starts.

    Returns
    -------
    dict
        ``decay`` (list), ``delay`` (list), ``k1`` (list), each entry with the predicted and the
        nonlinear outcome and ``agrees``; ``all_agree``; ``wall_time_s``.
    """
    t0 = time.perf_counter()
    km0 = report.k1["sampled"]["upper"]
    n_runs = len(decay_k1) + len(delay_factors) + (len(k1_factors) if math.isfinite(km0) else 0)
    done = [0]

    def say(what: str, t_sim: float = duration_s) -> None:
        done[0] += 1
        if progress is not None:
            progress(f"nonlinear cross-check {done[0]}/{n_runs}: {what} ({t_sim:.0f} s simulated)")
    out = dict(duration_s=duration_s, perturbation=dict(DEFAULT_PERTURBATION), decay=[],
               delay=[], k1=[])
    sub = (lambda name: None) if out_dir is None else (lambda name: Path(out_dir) / name)
    for kf in decay_k1:
        say(f"decay of the slowest mode, K1 x {kf:g}")
        run = nonlinear_run(report, duration_s, k1_scale=kf, out_dir=sub(f"decay_k1x{kf:g}"))
        md = modal_decay(report, run)
        md["agrees"] = bool(abs(md["measured_rate_1_s"] - md["predicted_rate_1_s"])
                            <= 0.05 * abs(md["predicted_rate_1_s"]) + 0.002)
        out["decay"].append(dict(k1_factor=kf, **md))
    h = report.scenario.period_s
    dm = report.delay.get("sampled_s", report.delay["continuous_s"])
    for f in delay_factors:
        n = int(round(f * dm / h))
        say(f"input delay {f:g} x the delay margin ({n * h:.3f} s)")
        run = nonlinear_run(report, duration_s, delay_s=n * h, out_dir=sub(f"delay_x{f:g}"))
        c = convergence(run)
        pred = "converges" if n * h < dm else "diverges"
        out["delay"].append(dict(factor=f, delay_s=n * h, periods=n, predicted=pred,
                                 predicted_mode_pade=_jsonable(predicted_with_delay(report,
                                                                                    n * h)),
                                 nonlinear=c, agrees=c["verdict"] == pred))
    km = report.k1["sampled"]["upper"]
    for f in k1_factors:
        if not math.isfinite(km):
            break
        pred = "converges" if f < 1 else "diverges"
        lin = linearize_controller(report.scenario, report.equilibrium, report.estimate,
                                   k1_scale=f * km)
        mo = modes(closed_loop(report.plant_sampled, lin.discrete))[0]
        # below the margin the loop is lightly damped: simulate long enough for the predicted
        # slowest mode to halve twice over (convergence() wants the last window below half the
        # first), at most MAX_CHECK_S
        t_run = duration_s
        if pred == "converges" and mo["s"].real < 0:
            t_run = min(max(duration_s, 2 * math.log(2) / -mo["s"].real + 10.0), MAX_CHECK_S)
        say(f"K1 at {f:g} x its gain margin", t_run)
        run = nonlinear_run(report, t_run, k1_scale=f * km, out_dir=sub(f"k1_x{f:g}"))
        c = convergence(run)
        out["k1"].append(dict(factor=f, k1_scale=f * km, predicted=pred, duration_s=t_run,
                              predicted_mode=_jsonable(dict(s=mo["s"], verdict=verdict(mo))),
                              nonlinear=c, agrees=c["verdict"] == pred))
    out["all_agree"] = all(e["agrees"] for k in ("decay", "delay", "k1") for e in out[k])
    out["wall_time_s"] = time.perf_counter() - t0
    report.cross_check = out
    return out
