"""The results of the analysis (:class:`StabilityReport`) and their JSON document."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .controller_lin import ControllerLinearisation
from .equilibrium import Equilibrium


@dataclass
class StabilityReport:
    """Everything :func:`analyse` computes (python-control objects and numbers).

    Attributes
    ----------
    scenario : run_core.scenario.Scenario
    estimate : the theta-hat choice (see :func:`estimate_theta`)
    equilibrium : Equilibrium
    plant, plant13, plant_analytic : control.StateSpace
        12-state FMU model, 13-state (quaternion) FMU model, analytic Euler model.
    plant_sampled : control.StateSpace
        ZOH at the scenario period.
    controller : ControllerLinearisation
        ``.continuous`` and ``.discrete`` StateSpace.
    controller_k1_zero : ControllerLinearisation
        The same with K1 = 0 (the K1 margin and locus use A(k) = A(0) + k (A(1) - A(0))).
    closed_loop, closed_loop_sampled : control.StateSpace
        From :func:`closed_loop`; inputs are disturbances at the plant input.
    loop, loop_sampled : control.StateSpace
        L = -K P broken at the plant input.
    modes, modes_sampled : list of dict
        :func:`modes` of the closed loops (slowest first).
    margins, margins_sampled : dict
        :func:`loop_margins`.
    delay : dict
        :func:`delay_margin`.
    k1 : dict
        :func:`k1_gain_margin`.
    plant_check : dict
        FMU vs analytic agreement (:func:`compare_plants`) and the chart check.
    paper_notes : list of dict
        The the paper reading (docs/model.md) configurations and what the linear analysis says about each.
    periods : list of dict
        :func:`period_sweep` (effect of the control period).
    timings_s : dict
        Wall time of each part of the analysis, s.
    cross_check : dict
        Filled by :func:`nonlinear_cross_check` (empty until then).
    fmu_path : path or None
        The plant FMU analysed (the cross-checks fly it too); None = ``fmu_plant.ensure_fmu()``.
    fmi_version : int or None
        Its FMI version, 2 or 3.
    """

    scenario: object
    estimate: object
    equilibrium: Equilibrium
    plant: object
    plant13: object
    plant_analytic: object
    plant_sampled: object
    controller: ControllerLinearisation
    controller_k1_zero: ControllerLinearisation
    closed_loop: object
    closed_loop_sampled: object
    loop: object
    loop_sampled: object
    modes: list
    modes_sampled: list
    margins: dict
    margins_sampled: dict
    delay: dict
    k1: dict
    plant_check: dict
    paper_notes: list
    periods: list
    timings_s: dict
    cross_check: dict = field(default_factory=dict)
    fmu_path: object = None
    fmi_version: int | None = None

    @property
    def stable(self) -> bool:
        """Continuous and sampled closed loops both asymptotically stable."""
        return all(m["stable"] for m in self.modes) and all(m["stable"] for m in
                                                            self.modes_sampled)

    @property
    def slowest(self) -> dict:
        """Slowest mode of the sampled loop (the implemented one), see :func:`modes`."""
        return self.modes_sampled[0]

    def to_json(self) -> dict:
        """The JSON document of ``helivs stability --json`` (see docs/stability.md)."""
        return _report_json(self)


def _estimate_label(est) -> str:
    return est if isinstance(est, str) else (f"{float(est):g} x true" if np.ndim(est) == 0
                                             else "array")


# ------------------------------------------------------------------------------------------
# JSON

def _jsonable(x):
    """Recursively: complex -> [re, im], numpy -> python, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (complex, np.complexfloating)):
        return [_jsonable(float(x.real)), _jsonable(float(x.imag))]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _mode_row(m: dict) -> dict:
    return dict(s=m["s"], eig=m["eig"], wn_rad_s=m["wn_rad_s"], zeta=m["zeta"],
                time_constant_s=m["time_constant_s"], period_s=m["period_s"])


def _report_json(r: StabilityReport) -> dict:
    sl_c, sl_d = r.modes[0], r.modes_sampled[0]
    doc = {
        "scenario": r.scenario.name,
        "source": r.scenario.source,
        "controller_variant": r.scenario.controller_cfg.variant,
        "analysed_as": r.controller.cfg.variant,
        "estimate": _estimate_label(r.estimate),
        "period_s": r.scenario.period_s,
        "fmi_version": r.fmi_version,
        "equilibrium": r.equilibrium.to_dict(),
        "eigenvalues": [[m["s"].real, m["s"].imag] for m in r.modes],
        "eigenvalues_sampled_z": [[m["eig"].real, m["eig"].imag] for m in r.modes_sampled],
        "eigenvalues_sampled_s": [[m["s"].real, m["s"].imag] for m in r.modes_sampled],
        "stable": r.stable,
        "stable_continuous": all(m["stable"] for m in r.modes),
        "stable_sampled": all(m["stable"] for m in r.modes_sampled),
        "slowest_time_constant_s": sl_d["time_constant_s"],
        "slowest_time_constant_continuous_s": sl_c["time_constant_s"],
        "slowest_mode": _mode_row(sl_d),
        "modes_continuous": [_mode_row(m) for m in r.modes],
        "modes_sampled": [_mode_row(m) for m in r.modes_sampled],
        "delay_margin_s": r.delay.get("sampled_s", r.delay["continuous_s"]),
        "delay_margin": {k: v for k, v in r.delay.items() if k != "continuous_crossings"},
        "k1_gain_margin": r.k1["sampled"]["upper"],
        "k1_gain_margin_detail": r.k1,
        "margins_continuous": r.margins,
        "margins_sampled": r.margins_sampled,
        "plant_cross_check": r.plant_check,
        "paper_notes": r.paper_notes,
        "period_sweep": r.periods,
        "cross_check": r.cross_check or {"ran": False},
        "timings_s": r.timings_s,
        "states": {"plant": list(r.plant.state_labels),
                   "controller": list(r.controller.state_names)},
    }
    return _jsonable(doc)


def summary_text(r: StabilityReport) -> str:
    """The report as the lines ``helivs stability`` prints."""
    lines: list[str] = []
    eq = r.equilibrium
    pr = lambda *a: lines.append(" ".join(map(str, a)))  # noqa: E731
    pr(f"scenario {r.scenario.name}: {r.scenario.controller_cfg.variant} analysed as "
       f"{r.controller.cfg.variant}, estimate {_estimate_label(r.estimate)}, "
       f"period {r.scenario.period_s} s")
    pr(f"equilibrium: position {np.round(eq.position, 4).tolist()} m, u = {eq.u[0]:.4f} N, "
       f"tau = {np.round(eq.u[1:], 5).tolist()}, depth {eq.depth:.3f} m; residuals "
       f"|f| = {eq.residuals['max_abs_state_derivative']:.1e}, "
       f"|dy| = {eq.residuals['pixel_error_px']:.1e} px")
    pc = r.plant_check
    fmi = f" (FMI {r.fmi_version}.0)" if r.fmi_version else ""
    pr(f"plant: FMU{fmi} directional derivatives vs analytic Jacobian: max rel. difference "
       f"{pc['max_rel']:.1e}; quaternion norm mode eigenvalue {pc['norm_mode_eigenvalue']:.1e}")
    pr("closed-loop modes (sampled loop, continuous equivalent), slowest first:")
    for m in r.modes_sampled:
        s = m["s"]
        pr(f"  s = {s.real:9.5f} {s.imag:+9.5f}j  zeta {m['zeta']:6.3f}  wn {m['wn_rad_s']:7.4f}"
           f" rad/s  tau {m['time_constant_s']:8.3f} s")
    pr(f"stable: {r.stable}; slowest time constant {r.slowest['time_constant_s']:.3f} s")
    d = r.delay
    pr(f"delay margin: sampled {d.get('sampled_s', float('nan')):.4f} s "
       f"({d.get('sampled_whole_periods')} whole periods), continuous {d['continuous_s']:.4f} s "
       f"at {d['continuous_frequency_rad_s']:.3f} rad/s")
    k = r.k1["sampled"]
    pr(f"K1 gain margin: x {k['upper']:.4f} (lower x {k['lower']:.4g}); critical mode "
       f"{k['frequency_rad_s'] or 0:.3f} rad/s")
    mm = r.margins_sampled["mimo"]
    pr(f"multiloop disk margin {mm['disk_margin_multiloop']:.3f} (gain "
       f"{mm['disk_gain_margin_multiloop'][0]:.3f}..{mm['disk_gain_margin_multiloop'][1]:.3f}, "
       f"phase +-{mm['disk_phase_margin_deg_multiloop']:.1f} deg); min sigma(I+L) "
       f"{mm['return_difference_min']:.3f}")
    for name, c in r.margins_sampled["channels"].items():
        pr(f"  {name:6s} PM {c['phase_margin_deg']:6.1f} deg at {c['crossover_rad_s'] or 0:6.3f}"
           f" rad/s, GM [{c['gain_margin_lower']:.3g}, {c['gain_margin']:.3g}], delay "
           f"{c['delay_margin_s']:.3f} s, disk {c['disk_margin']:.3f}")
    if r.periods:
        pr("effect of the control period (sampled loop):")
        for row in r.periods:
            pr(f"  h = {row['period_s']:6.3f} s: stable {row['stable']!s:5}, slowest "
               f"{row['slowest_s'].real:8.4f} {row['slowest_s'].imag:+.4f}j 1/s, delay margin "
               f"{row['delay_margin_s']:.4f} s, K1 margin x {row['k1_gain_margin'] or 0:.4f}")
    for n in r.paper_notes:
        pr(f"  the paper reading (docs/model.md) '{n['configuration']}' (prototype: {n['prototype_saw']}): "
           f"{n['verdict']}, slowest s = {n['slowest_s'].real:.4f} {n['slowest_s'].imag:+.4f}j")
    cc = r.cross_check
    if cc:
        for e in cc["decay"]:
            pr(f"  nonlinear decay (K1 x {e['k1_factor']:g}): measured "
               f"{e['measured_rate_1_s']:.5f} 1/s vs predicted {e['predicted_rate_1_s']:.5f} "
               f"({'agrees' if e['agrees'] else 'DISAGREES'})")
        for key, lab in (("delay", "delay"), ("k1", "K1")):
            for e in cc[key]:
                pr(f"  nonlinear {lab} x {e['factor']:g} of its margin: predicted "
                   f"{e['predicted']}, nonlinear {e['nonlinear']['verdict']} "
                   f"({'agrees' if e['agrees'] else 'DISAGREES'})")
    return "\n".join(lines)
