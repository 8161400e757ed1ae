"""``helivs campaign``: Monte-Carlo campaigns on Dask (docs/campaign.md)."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from campaign.report import write_report
from campaign.runner import run_campaign
from campaign.spec import load_campaign
from fmu_plant import ensure_fmu
from mavlink_bridge.cosim import run_cosim
from run_core.outdir import fresh_out_dir, prepare_out_dir
from run_core.scenario import build_scenario

from .common import UsageError

EPILOG = """\
campaign file (TOML), see docs/campaign.md and campaigns/robustness.toml:

  name = "robustness"
  scenario = "paper"             # base scenario: name in scenarios/ or a path
  seed = 2026                    # every run follows from (seed, index) alone
  runs = 200                     # per variant and per grid cell
  converged_px = 1.0             # converged = no divergence and final error < this
  [base]                         # fixed overrides, "section.key" = value
  "run.duration_s" = 60.0
  "estimate.error" = "random"
  [[variant]]                    # run side by side, on identical samples
  name = "paper"
  "controller.variant" = "paper"
  [[variant]]
  name = "robust"
  "controller.variant" = "robust"
  [params]                       # distributions over "section.key" fields
  "estimate.magnitude" = { dist = "grid", values = [0.3, 0.5] }
  "estimate.seed" = { dist = "randint", low = 0, high = 2147483647 }
  "plant.x0" = { dist = "uniform", low = 8, high = 18 }
  "plant.psi0" = { dist = "normal", mean = 0, std = 0.05, low = -0.2, high = 0.2 }
  "run.input_delay_s" = { dist = "choice", values = [0.0, 0.01, 0.02] }
  "camera.pitch_deg" = { dist = "uniform", low = -5, high = 5 }   # rotates plant Rc

  dists: uniform(low, high) loguniform(low, high) normal(mean, std[, low, high]: clipped)
         randint(low, high exclusive) choice(values[, weights]) grid(values: full factorial)
  sections: run plant targets controller estimator robust estimate (helivs scenario TOML)
         and the virtual camera.{roll,pitch,yaw}_deg; "targets.y_d[0]" addresses a list item.

outputs in DIR: runs.csv (one fsync'ed row per finished run: an interrupted campaign loses
nothing, --resume runs only what is missing), campaign.json (the resolved spec and its digest;
--resume refuses a DIR of another spec), report.md + PNGs.

examples:
  helivs campaign campaigns/robustness.toml --out runs/robustness
  helivs campaign campaigns/robustness.toml --out runs/robustness --resume
  helivs campaign campaigns/robustness.toml --out /tmp/sample --runs 2 --duration 10 --workers 2
  helivs campaign campaigns/robustness.toml --out runs/robustness --scheduler tcp://10.0.0.5:8786
  helivs campaign campaigns/robustness.toml --out runs/robustness --report-only
  helivs campaign campaigns/robustness.toml --out runs/robustness --only robust/00042
  helivs campaign campaigns/smoke.toml --out runs/smoke-fmi3 --fmi 3   # on the FMI 3.0 FMU
exit status: the table of `helivs --help` (here 1 = some run failed; after an interrupt, 130 or
143, rerun with --resume).
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "campaign", help="Monte-Carlo robustness campaigns on Dask",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Run a Monte-Carlo campaign of co-simulations (a base scenario, distributions over its\n"
                    "fields, several controller variants side by side) on a Dask LocalCluster or an existing\n"
                    "Dask scheduler; stream results to DIR/runs.csv and write DIR/report.md with figures.")
    p.add_argument("campaign", help="campaign TOML file, or the name of a shipped one (robustness, smoke)")
    p.add_argument("--out", required=True, metavar="DIR", help="result folder (created)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="LocalCluster of N single-threaded worker processes (default: CPU count); "
                            "0 = run serially in this process, no Dask")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="use an existing Dask scheduler (it and its workers need helivs and campaign "
                            "installed: the project's package, same versions as here)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign already in DIR: skip recorded runs, run the missing ones")
    p.add_argument("--retry-failed", action="store_true",
                   help="with --resume: also rerun the runs recorded as failed (e.g. after fixing a worker "
                        "environment); their rows are replaced")
    p.add_argument("--runs", type=int, metavar="N", help="override runs per variant and grid cell")
    p.add_argument("--duration", type=float, metavar="S", help="override run.duration_s (simulated seconds)")
    p.add_argument("--seed", type=int, help="override the campaign seed")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--fmu", metavar="PATH", help="FMU (FMI 2.0 or 3.0) to ship to the workers (default: the "
                                                     "--fmi one of the FMU cache, built if needed)")
    which.add_argument("--fmi", type=int, choices=(2, 3), default=None,
                       help="FMI version of the plant FMU shipped to the workers: 2 (Helicopter.fmu) or 3 "
                            "(Helicopter3.fmu), fmu_plant.ensure_fmu(fmi_version=...) (default: 2)")
    p.add_argument("--report-only", action="store_true", help="only (re)write DIR/report.md from DIR/runs.csv")
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    p.add_argument("--only", metavar="VARIANT/INDEX",
                   help="rerun that one run here with full outputs (trajectory.csv, summary.json, figures) "
                        "into a fresh DIR/rerun/VARIANT-INDEX-<timestamp> and print its record; runs.csv "
                        "is not touched")
    p.add_argument("--dry-run", action="store_true", help="print the runs' sampled values as JSON lines and exit")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    p.set_defaults(func=_run)


def _fmu(args: argparse.Namespace) -> Path:
    """--fmu as given, else the cache's FMU of --fmi (built if needed)."""
    return Path(args.fmu) if args.fmu else ensure_fmu(fmi_version=args.fmi or 2)


def _only(spec, out: Path, run_id: str, fmu: Path) -> int:

    try:
        variant, index = run_id.split("/")
        task = spec.task(variant, int(index))
    except (ValueError, KeyError, IndexError) as exc:
        raise UsageError(f"--only {run_id!r}: expected VARIANT/INDEX of this campaign ({exc})") from None
    dest = fresh_out_dir(out / "rerun", f"{task.variant}-{task.index:05d}")
    print(json.dumps({"run_id": task.run_id, "values": task.values}, default=str), file=sys.stderr)
    scenario = build_scenario(task.doc, source=f"campaign {task.run_id}")
    summary = run_cosim(scenario, dest, transport=task.transport, fmu_path=fmu)
    print(json.dumps(summary, indent=2, default=str))
    print(f"results in {dest}/", file=sys.stderr)
    return 0


def _run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    for handler in logging.getLogger().handlers:  # dask sets its loggers to INFO when imported:
        handler.setLevel(logging.DEBUG if args.verbose else logging.WARNING)  # keep the progress line clean

    def info(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    spec = load_campaign(args.campaign, runs=args.runs, duration_s=args.duration, seed=args.seed)
    spec.validate()
    out = Path(args.out)
    if args.dry_run:
        for t in spec.tasks():
            print(json.dumps({"run_id": t.run_id, "cell": t.cell, "replicate": t.replicate,
                              "values": t.values}, default=str))
        return 0
    if args.only:
        return _only(spec, out, args.only, _fmu(args))
    if args.report_only:
        if not (out / "runs.csv").is_file():
            raise UsageError(f"--report-only: {out}/runs.csv does not exist")
        print(write_report(out, spec))
        return 0
    if args.retry_failed and not args.resume:
        raise UsageError("--retry-failed needs --resume")
    if args.workers is not None and args.workers < 0:
        raise UsageError("--workers must be >= 0")
    prepare_out_dir(out, marker=False, allow_existing=True)   # runs.csv and --resume decide what may be there
    try:
        res = run_campaign(spec, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                           fmu_path=_fmu(args), progress=not args.quiet, report=not args.no_report, info=info,
                           retry_failed=args.retry_failed)
    except KeyboardInterrupt:
        print("\nhelivs campaign: every finished run is in runs.csv; rerun with --resume", file=sys.stderr)
        raise
    info(f"{res.recorded}/{res.total} runs recorded ({res.ran} run now, {res.skipped} already done), "
         f"{res.failed} failed, {res.converged} converged, {res.wall_s:.1f} s")
    if res.report:
        info(f"report: {res.report}")
    return 1 if res.failed else 0
