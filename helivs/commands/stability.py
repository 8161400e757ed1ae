"""``helivs stability``: linearised stability analysis of a scenario's loop (python-control)."""
from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

from controller.config import POINT_VARIANTS
from run_core.jsonio import write_json
from run_core.outdir import prepare_out_dir
from run_core.scenario import load_scenario
from stability import analyse, nonlinear_cross_check, summary_text, write_plots
from stability.points import analyse_points, points_json, points_summary_text

from .common import UsageError, add_fmi_option, fmu_for, phase_printer


def _parse_estimate(text: str):
    if text in ("scenario", "true"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("estimate must be 'scenario', 'true' or a factor "
                                         "(e.g. 0.7 = 30 %% low)") from None


def add_parser(sub) -> None:
    desc = textwrap.fill(
        "Linearised stability analysis of a scenario's visual-servo loop (python-control). "
        "Finds the hover equilibrium (feature at y_d, height and yaw held), linearises the "
        "plant from the FMU's Model Exchange interface (checked against an analytic Jacobian) "
        "and the controller with theta-hat frozen, and reports the closed-loop eigenvalues "
        "(continuous and sampled at the scenario period), loop margins at the plant input, the "
        "delay margin and the K1 gain margin.  Then, unless --no-cross-check, flies the "
        "nonlinear FMU loop to check the predictions (slowest-mode decay rate; input delay and "
        "K1 below/above their margins).", 90)
    p = sub.add_parser(
        "stability", help="linearised stability checks (python-control)",
        formatter_class=argparse.RawDescriptionHelpFormatter, description=desc,
        epilog="examples:\n"
               "  helivs stability                         # paper scenario, its estimate\n"
               "  helivs stability paper-true --json s.json --plots figs/\n"
               "  helivs stability paper --estimate 1.3 --no-cross-check\n"
               "  helivs stability paper --fmi 3           # the FMI 3.0 FMU\n"
               "  helivs stability partitioned             # several points: the whole loop at once,\n"
               "                                           # its margins at the plant input\n\n"
               "Exit status: the table of `helivs --help` (0 = the sampled closed loop is\n"
               "stable and every cross-check agrees, 1 otherwise).  See docs/stability.md.")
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
                   help="keep the cross-check runs (trajectory.csv, summary.json) in DIR (new or empty)")
    p.add_argument("--force", action="store_true",
                   help="clear a non-empty --runs-dir first (only one helivs made)")
    p.add_argument("--no-verify-delay", action="store_true",
                   help="skip the confirmation of the sampled delay margin by the exact "
                        "delayed loop (the longest phase of the analysis: about 10 s of 17 s on "
                        "an idle 2-core machine, 30 s under load)")
    add_fmi_option(p, "the analysis (linearisation and cross-checks)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines (one per phase, on stderr)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    """Exit 0 if the sampled loop is stable and every cross-check agrees, 1 otherwise, 2 on errors."""
    scenario = load_scenario(args.scenario)
    if scenario.controller_cfg.variant in POINT_VARIANTS:
        return _run_points(args, scenario)
    if args.json:
        json_dir = Path(args.json).parent
        if Path(args.json).is_dir():
            raise UsageError(f"--json {args.json}: is a directory (give a file name)")
        prepare_out_dir(json_dir, "--json", marker=False, allow_existing=True)
    plots = prepare_out_dir(args.plots, "--plots", marker=False, allow_existing=True) if args.plots else None
    runs_dir = prepare_out_dir(args.runs_dir, "--runs-dir", force=args.force) if args.runs_dir else None
    say = None if args.quiet else phase_printer("stability")
    fmu = fmu_for(args)
    rep = analyse(scenario, args.estimate, fmu_path=fmu, verify_delay=not args.no_verify_delay, progress=say)
    if not args.no_cross_check:
        if rep.stable:
            nonlinear_cross_check(rep, args.cross_check_duration, out_dir=runs_dir, progress=say)
        else:
            rep.cross_check = {"ran": False, "why": "the linearised loop is unstable: the "
                               "margins are not defined"}
    files = write_plots(rep, plots) if plots else []
    if say:
        say("done")
    print(summary_text(rep))
    if args.json:
        write_json(args.json, rep.to_json())
        print(f"JSON written to {args.json}")
    for f in files:
        print(f"figure {f}")
    ok = rep.stable and rep.cross_check.get("all_agree", True)
    return 0 if ok else 1


def _run_points(args: argparse.Namespace, scenario) -> int:
    """The several-point loop (stability.points): the whole sampled loop linearised at once."""
    for flag in ("plots", "runs_dir"):
        if getattr(args, flag):
            raise UsageError(f"--{flag.replace('_', '-')} is not available for the several-point "
                             f"variants (stability.points)")
    if args.estimate != "scenario":
        raise UsageError("--estimate: the several-point analysis uses the scenario's estimate "
                         "(set [estimate] in the scenario)")
    if args.json:
        if Path(args.json).is_dir():
            raise UsageError(f"--json {args.json}: is a directory (give a file name)")
        prepare_out_dir(Path(args.json).parent, "--json", marker=False, allow_existing=True)
    say = None if args.quiet else phase_printer("stability")
    r = analyse_points(scenario, fmu_path=fmu_for(args), check_s=args.cross_check_duration + 10.0,
                       delay_check_s=0.0 if args.no_cross_check else args.cross_check_duration + 10.0,
                       progress=say)
    print(points_summary_text(r))
    if args.json:
        write_json(args.json, points_json(r))
        print(f"JSON written to {args.json}")
    checks = [r["cross_check"]["agrees"]]
    if r.get("margins") and r["margins"].get("delay_check"):
        checks.append(r["margins"]["delay_check"]["agrees"])
    return 0 if r["stable"] and all(checks) else 1
