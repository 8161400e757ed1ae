"""The whole linear analysis (:func:`analyse`) and the effect of the control period."""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from run_core.direct import resolve_fmu
from run_core.scenario import load_scenario

from .controller_lin import linearize_controller
from .delay import delay_margin, delay_margin_continuous
from .equilibrium import Equilibrium, find_equilibrium
from .loop import closed_loop, discretize_plant, loop_at_plant_input, modes, verdict
from .margins import k1_gain_margin, loop_margins
from .plant import analytic_plant, compare_plants, linearize_plant
from .report import StabilityReport, _estimate_label

# ------------------------------------------------------------------------------------------
# effect of the control period

def period_sweep(scenario, eq: Equilibrium, plant, estimate="scenario",
                 periods=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1)) -> list[dict]:
    """The sampled loop at other control periods (plant ZOH, controller's own discretisation).

    Returns
    -------
    list of dict
        Per period h (s): ``stable``, ``slowest_s`` (continuous equivalent, 1/s),
        ``slowest_time_constant_s``, ``delay_margin_s`` (sampled, eigen-loci) and
        ``k1_gain_margin`` (sampled).
    """
    out = []
    for h in periods:
        lin = linearize_controller(scenario, eq, estimate, dt=h)
        lin0 = linearize_controller(scenario, eq, estimate, k1_scale=0.0, dt=h)
        Pd = discretize_plant(plant, h)
        mo = modes(closed_loop(Pd, lin.discrete))
        row = dict(period_s=h, stable=all(m["stable"] for m in mo), slowest_s=mo[0]["s"],
                   slowest_time_constant_s=mo[0]["time_constant_s"])
        if row["stable"]:
            Ld = loop_at_plant_input(Pd, lin.discrete)
            dd = delay_margin_continuous(Ld, np.logspace(-4, math.log10(0.999 * math.pi / h),
                                                         5000))
            row["delay_margin_s"] = dd["delay_margin_s"]
            sc_h = dataclasses.replace(scenario, period_s=h)
            row["k1_gain_margin"] = k1_gain_margin(sc_h, eq, plant, estimate, lin0=lin0,
                                                   lin1=lin)["sampled"]["upper"]
        else:
            row["delay_margin_s"] = 0.0
            row["k1_gain_margin"] = None
        out.append(row)
    return out


# ------------------------------------------------------------------------------------------
# the whole analysis

#: Configurations docs/model.md reports on ("Warnings worth checking honestly"): (label,
#: estimate, K1 factor, what the prototype saw in the nonlinear loop).
PAPER_NOTES_CONFIGS = (
    ("true parameters, paper gains", "true", 1.0, "converged slowly (0.29 px at 60 s)"),
    ("true parameters, K1 x 1.15", "true", 1.15, "oscillated"),
    ("true parameters, K1 x 1.3", "true", 1.3, "diverged"),
    ("estimates uniformly 30 % low", 0.7, 1.0, "converged (~1.2 px at 60 s)"),
    ("estimates uniformly 30 % high", 1.3, 1.0, "diverged"),
)


def analyse(scenario, estimate="scenario", fmu_path=None, verify_delay: bool = True,
            paper_notes: bool = True,
            periods=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1), progress=None) -> StabilityReport:
    """Run the linear analysis of ``scenario`` (everything but the nonlinear cross-checks).

    Parameters
    ----------
    scenario : run_core.scenario.Scenario or str
        A Scenario or a scenario name / TOML path.
    estimate : see :func:`estimate_theta`
    fmu_path : path, optional
        The plant FMU, FMI 2.0 or 3.0 (linearised through its Model Exchange directional
        derivatives, fmi2GetDirectionalDerivative or fmi3GetDirectionalDerivative; default
        ``fmu_plant.ensure_fmu()``, the FMI 2.0 FMU). Kept in the report (``fmu_path``,
        ``fmi_version``): the nonlinear cross-checks fly the same FMU.
    verify_delay : bool
        Confirm the sampled delay margin with the exact delayed loop (two eigenvalue problems
        of ~4 margin/period states: a few seconds).
    paper_notes : bool
        Evaluate :data:`PAPER_NOTES_CONFIGS`.
    periods : sequence of float or None
        Control periods (s) of :func:`period_sweep` (the scenario's is added); None skips it.
    progress : callable(str) or None
        Told the name of each phase as it starts (``helivs stability`` prints one line each).

    Returns
    -------
    StabilityReport
    """
    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    fmu, fmi_version = resolve_fmu(fmu_path)
    say = progress or (lambda text: None)
    tm = {}
    t0 = time.perf_counter()
    say("equilibrium and plant linearisation (FMU Model Exchange)")
    eq = find_equilibrium(scenario, fmu)
    P, P13 = linearize_plant(scenario, eq, fmu, full=True)
    Pa = analytic_plant(scenario.plant_params, eq)
    chk = compare_plants(P, Pa)
    ev12 = np.linalg.eigvals(P.A)
    ev13 = np.linalg.eigvals(P13.A)
    chk["norm_mode_eigenvalue"] = float(np.min(np.abs(ev13)))
    chk["eig13_minus_eig12_max"] = float(np.max(np.sort(np.abs(ev13))[1:] - np.sort(np.abs(ev12))))
    tm["plant"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("controller linearisation")
    h = scenario.period_s
    lin = linearize_controller(scenario, eq, estimate)
    lin0 = linearize_controller(scenario, eq, estimate, k1_scale=0.0)
    eq.residuals.update({k: v for k, v in lin.residuals.items()})
    tm["controller"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("closed loop, modes and loop margins")
    Pd = discretize_plant(P, h)
    cl = closed_loop(P, lin.continuous)
    cld = closed_loop(Pd, lin.discrete)
    L = loop_at_plant_input(P, lin.continuous)
    Ld = loop_at_plant_input(Pd, lin.discrete)
    mc, md = modes(cl), modes(cld)
    mar = loop_margins(P, lin.continuous)
    mard = loop_margins(Pd, lin.discrete)
    tm["loop_and_margins"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("delay margin" + (" (then its check by the exact delayed loop: the longest phase; "
                          "--no-verify-delay skips it)" if verify_delay else ""))
    dly = delay_margin(P, lin.continuous, lin.discrete, h, verify=verify_delay)
    tm["delay_margin"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("K1 gain margin")
    k1 = k1_gain_margin(scenario, eq, P, estimate, lin0=lin0, lin1=lin)
    tm["k1_margin"] = time.perf_counter() - t0
    notes = []
    if paper_notes:
        t0 = time.perf_counter()
        say("the paper-notes configurations")
        for label, est, k1f, seen in PAPER_NOTES_CONFIGS:
            li = linearize_controller(scenario, eq, est, k1_scale=k1f)
            mo = modes(closed_loop(Pd, li.discrete))[0]
            notes.append(dict(configuration=label, estimate=_estimate_label(est), k1_factor=k1f,
                              prototype_saw=seen, verdict=verdict(mo), slowest_s=mo["s"],
                              zeta=mo["zeta"], period_s=mo["period_s"],
                              time_constant_s=mo["time_constant_s"]))
        tm["paper_notes"] = time.perf_counter() - t0
    sweep = []
    if periods:
        t0 = time.perf_counter()
        say("control-period sweep")
        ps = sorted(set([h, *periods]))
        sweep = period_sweep(scenario, eq, P, estimate, ps)
        tm["period_sweep"] = time.perf_counter() - t0
    return StabilityReport(scenario=scenario, estimate=estimate, equilibrium=eq, plant=P,
                           plant13=P13, plant_analytic=Pa, plant_sampled=Pd, controller=lin,
                           controller_k1_zero=lin0, closed_loop=cl, closed_loop_sampled=cld,
                           loop=L, loop_sampled=Ld, modes=mc, modes_sampled=md, margins=mar,
                           margins_sampled=mard, delay=dly, k1=k1, plant_check=chk,
                           paper_notes=notes, periods=sweep, timings_s=tm, fmu_path=fmu,
                           fmi_version=fmi_version)
