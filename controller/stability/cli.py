"""The command line ``helivs stability`` / ``python -m controller.stability`` (:func:`main`)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .analysis import analyse
from .crosscheck import nonlinear_cross_check
from .plots import write_plots
from .report import StabilityReport, _estimate_label


# ------------------------------------------------------------------------------------------
# command line

def _parse_estimate(text: str):
    if text in ("scenario", "true"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("estimate must be 'scenario', 'true' or a factor "
                                         "(e.g. 0.7 = 30 %% low)") from None


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``helivs stability``."""
    import textwrap
    desc = textwrap.fill(
        "Linearised stability analysis of a scenario's visual-servo loop (python-control). "
        "Finds the hover equilibrium (feature at y_d, height and yaw held), linearises the "
        "plant from the FMU's Model Exchange interface (checked against an analytic Jacobian) "
        "and the controller with theta-hat frozen, and reports the closed-loop eigenvalues "
        "(continuous and sampled at the scenario period), loop margins at the plant input, the "
        "delay margin and the K1 gain margin.  Then, unless --no-cross-check, flies the "
        "nonlinear FMU loop to check the predictions (slowest-mode decay rate; input delay and "
        "K1 below/above their margins).", 90)
    p = argparse.ArgumentParser(
        prog="helivs stability",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=desc,
        epilog="examples:\n"
               "  helivs stability                         # paper scenario, its estimate\n"
               "  helivs stability paper-true --json s.json --plots figs/\n"
               "  helivs stability paper --estimate 1.3 --no-cross-check\n\n"
               "Exit status: 0 if the sampled closed loop is stable and every cross-check\n"
               "agrees, 1 otherwise, 2 on errors.  See docs/stability.md.")
    p.add_argument("scenario", nargs="?", default="paper",
                   help="scenario TOML file or name in scenarios/ (default: paper)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures to DIR")
    p.add_argument("--estimate", type=_parse_estimate, default="scenario", metavar="EST",
                   help="theta-hat the controller is frozen at: 'scenario' (its initial "
                        "estimate, default), 'true', or a factor on the true parameters "
                        "(e.g. 0.7)")
    p.add_argument("--no-cross-check", action="store_true",
                   help="skip the nonlinear co-simulation checks (about 5 runs)")
    p.add_argument("--cross-check-duration", type=float, default=30.0, metavar="S",
                   help="simulated time of each cross-check run, s (default 30)")
    p.add_argument("--runs-dir", metavar="DIR",
                   help="keep the cross-check runs (trajectory.csv, summary.json) in DIR")
    p.add_argument("--no-verify-delay", action="store_true",
                   help="skip the confirmation of the sampled delay margin by the exact "
                        "delayed loop (saves a few seconds)")
    return p


def _print_summary(r: StabilityReport, file=None) -> None:
    file = sys.stdout if file is None else file
    eq = r.equilibrium
    pr = lambda *a: print(*a, file=file)  # noqa: E731
    pr(f"scenario {r.scenario.name}: {r.scenario.controller_cfg.variant} analysed as "
       f"{r.controller.cfg.variant}, estimate {_estimate_label(r.estimate)}, "
       f"period {r.scenario.period_s} s")
    pr(f"equilibrium: position {np.round(eq.position, 4).tolist()} m, u = {eq.u[0]:.4f} N, "
       f"tau = {np.round(eq.u[1:], 5).tolist()}, depth {eq.depth:.3f} m; residuals "
       f"|f| = {eq.residuals['max_abs_state_derivative']:.1e}, "
       f"|dy| = {eq.residuals['pixel_error_px']:.1e} px")
    pc = r.plant_check
    pr(f"plant: FMU directional derivatives vs analytic Jacobian: max rel. difference "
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
        pr(f"  PAPER-NOTES '{n['configuration']}' (prototype: {n['prototype_saw']}): "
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


def main(argv: list[str] | None = None) -> int:
    """``helivs stability [SCENARIO] [--json FILE] [--plots DIR] ...`` (see :func:`build_parser`).

    Returns 0 if the sampled loop is stable and every cross-check agrees, 1 otherwise, 2 on
    errors.
    """
    args = build_parser().parse_args(argv)
    try:
        from helivs.scenario import load_scenario
        scenario = load_scenario(args.scenario)
        rep = analyse(scenario, args.estimate, verify_delay=not args.no_verify_delay)
        if not args.no_cross_check:
            if rep.stable:
                nonlinear_cross_check(rep, args.cross_check_duration, out_dir=args.runs_dir)
            else:
                rep.cross_check = {"ran": False, "why": "the linearised loop is unstable: the "
                                   "margins are not defined"}
        files = write_plots(rep, args.plots) if args.plots else []
    except Exception as exc:  # noqa: BLE001 - report and exit 2
        print(f"helivs stability: error: {exc}", file=sys.stderr)
        return 2
    _print_summary(rep)
    doc = rep.to_json()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        print(f"JSON written to {args.json}")
    for f in files:
        print(f"figure {f}")
    ok = rep.stable and rep.cross_check.get("all_agree", True)
    return 0 if ok else 1
