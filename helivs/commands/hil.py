"""``helivs hil``: hardware-in-the-loop rehearsal (real time, real links, faults; docs/hil.md)."""
from __future__ import annotations

import argparse
import sys

from hil.config import Fault, HilConfig, HilError, budget_report
from hil.impair import ImpairSpec, SpecError, parse_time
from hil.rehearsal import run_hil
from hil.report import summary_text
from mavlink_bridge.link import load_key
from run_core.scenario import load_scenario

from .common import (
    add_fmi_option,
    add_observer_options,
    add_out_options,
    add_signing_options,
    end_progress,
    fmu_for,
    out_dir_for,
    progress_line,
    setup_logging,
)

EXIT_OK, EXIT_DIVERGED, EXIT_USAGE = 0, 1, 2


def add_parser(sub) -> None:
    p = sub.add_parser(
        "hil", help="hardware-in-the-loop rehearsal: real time, real links, faults",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Hardware-in-the-loop rehearsal: the plant in real time (speed factor K), the\n"
                    "controller in its own process over UDP or a serial pty pair (it opens the slave\n"
                    "device path), the link impaired between them, faults on schedule. Writes what\n"
                    "`helivs run` writes plus hil_report.json and hil_image_error.png to --out.\n"
                    "docs/hil.md explains it all.",
        epilog="""impairment spec (--impair; comma separated; up. / down. prefix = one direction;
all times are simulation time):
  delay=10ms jitter=2ms     per packet, each direction (loop delay ~ 2 x delay + 1 period)
  loss=5% dup=1%            drop / deliver twice
  reorder=1% reorder_gap=5ms  hold a packet back so later ones overtake it
  corrupt=1% ber=1e-6       flip one bit in a packet / every bit with this probability
  rate=20000 | rate=57600bps  bandwidth limit, bytes/s or bit/s (8N1); queue=4096 sender buffer
  outage@10:0.5             nothing either way for 0.5 s from t = 10 s (up./down. for one way)
  occlude@3:1               the camera reports the feature not visible for 1 s
  seed=7                    random impairments are seeded (default 0)

faults (--fault, repeatable): kill@T (SIGKILL to the controller at t = T s), restart@T:D
(killed at T, a new controller process D s later).

failsafes: setpoint older than --setpoint-timeout -> level hover-hold for --failsafe-hold s,
recoverable (control handed back, blended over --resume-blend s) when fresh setpoints return,
then a 1 m/s controlled descent (latched); the run ends --failsafe-duration s after it fired.

examples:
  helivs hil scenarios/hil.toml --link serial --baud 921600 --out runs/hil-serial
  helivs hil hil --link udp --impair delay=10ms,jitter=2ms,loss=5% --speed 2 --out runs/hil-lossy
  helivs hil hil --link udp --impair outage@3:0.5 --out runs/hil-outage
  helivs hil hil --link serial --baud 57600 --budget-only     (refused: the rates do not fit)

exit status: the table of `helivs --help` (1 = diverged or ended in the failsafe, 2 = refused:
options, link budget).""")
    p.add_argument("scenario", nargs="?", default="paper", help="scenario TOML or name (default: paper; "
                   "`hil` is a 10 s run near hover, see docs/hil.md)")
    p.add_argument("--link", choices=("udp", "serial"), default="udp", help="default: udp")
    p.add_argument("--baud", type=int, default=921600, metavar="N",
                   help="serial bit rate, modelled as N/10 bytes/s each way (default: %(default)s)")
    p.add_argument("--impair", default="", metavar="SPEC", help="link impairments (see below)")
    p.add_argument("--speed", type=float, default=1.0, metavar="K", help="speed factor, 1 = real time (default: 1)")
    p.add_argument("--fault", action="append", default=[], metavar="F", help="kill@T or restart@T:D (repeatable)")
    add_out_options(p, "hil-<scenario>")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    p.add_argument("--controller-mode", choices=("torque", "rate"), default="torque")
    p.add_argument("--factory", default="controller:make_controller", metavar="MODULE:FUNC",
                   help="controller library factory (default: %(default)s)")
    p.add_argument("--setpoint-timeout", type=float, default=0.1, metavar="S",
                   help="setpoint age that fires the plant failsafe, s (default: %(default)s)")
    p.add_argument("--failsafe-hold", type=float, default=2.0, metavar="S",
                   help="hover-hold phase (recoverable), s (default: %(default)s)")
    p.add_argument("--failsafe-duration", type=float, default=5.0, metavar="S",
                   help="failsafe flight before the run ends, s (default: %(default)s)")
    p.add_argument("--resume-blend", type=float, default=0.2, metavar="S",
                   help="blend from hover-hold back to the controller over S s (default: %(default)s)")
    p.add_argument("--no-recover", action="store_true", help="latch the failsafe (as `helivs run`)")
    p.add_argument("--max-gap", type=float, default=None, metavar="S",
                   help="controller integrates at most S s across a gap in the states; 0 = off "
                        "(default: the setpoint timeout)")
    p.add_argument("--slip-after", type=float, default=0.02, metavar="S",
                   help="a plant step later than S s (simulation) shifts the schedule instead of being "
                        "caught up back to back; 0 = always catch up (default: %(default)s)")
    p.add_argument("--silence-timeout", type=float, default=2.0, metavar="S",
                   help="controller exits after S s (simulation) without the vehicle (default: %(default)s)")
    p.add_argument("--delay-margin", default="auto", metavar="S|auto|none",
                   help="delay margin to compare the loop delay with; auto = from stability, "
                        "computed after the run (default: auto)")
    p.add_argument("--no-diagnostics", action="store_true", help="the controller sends no IBVS_DIAGNOSTICS")
    p.add_argument("--allow-overload", action="store_true",
                   help="start even if the message rates exceed the link (default: refuse)")
    p.add_argument("--budget-only", action="store_true", help="print the link budget and exit")
    add_fmi_option(p, "the rehearsal (and the auto delay margin)")
    add_signing_options(p)
    add_observer_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_run)


def config_from_args(args: argparse.Namespace) -> HilConfig:
    try:
        spec = ImpairSpec.parse(args.impair)
    except SpecError as exc:
        raise HilError(f"--impair: {exc}") from None
    if args.link == "udp" and args.baud != 921600:
        raise HilError("--baud applies to --link serial only (use --impair rate=... to limit UDP)")
    if args.delay_margin in ("auto", "none"):
        dm = None if args.delay_margin == "none" else "auto"
    else:
        try:
            dm = parse_time(args.delay_margin, "--delay-margin")
        except SpecError as exc:
            raise HilError(str(exc)) from None
    return HilConfig(link=args.link, baud=args.baud, impair=spec, speed=args.speed,
                     faults=tuple(Fault.parse(f) for f in args.fault), controller_mode=args.controller_mode,
                     controller_factory=args.factory, signing_key=load_key(args.signing_key_file, args.signing_key_env),
                     setpoint_timeout_s=args.setpoint_timeout, failsafe_hold_s=args.failsafe_hold,
                     failsafe_duration_s=args.failsafe_duration, recover=not args.no_recover,
                     resume_blend_s=args.resume_blend,
                     max_gap_s="timeout" if args.max_gap is None else (args.max_gap or None),
                     silence_timeout_s=args.silence_timeout, allow_overload=args.allow_overload,
                     slip_after_s=args.slip_after or None,
                     delay_margin_s=dm, diagnostics=not args.no_diagnostics,
                     mavlink_out=tuple(args.mavlink_out), mavlink_out_rate_hz=args.mavlink_out_rate)


def _run(args: argparse.Namespace) -> int:
    """``helivs hil``: see ``--help`` and docs/hil.md; returns the exit status."""
    setup_logging()
    cfg = config_from_args(args)
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    cfg.check(scenario.duration_s)
    if args.budget_only:
        bud = budget_report(scenario, cfg)
        print(bud["table"])
        if bud["verdict"]:
            print(("REFUSED: " if not bud["fits"] else "WARNING: ") + bud["verdict"])
        return EXIT_OK if bud["fits"] else EXIT_USAGE
    out = out_dir_for(args, f"hil-{scenario.name}")
    cfg.fmu_path = str(fmu_for(args))
    print(budget_report(scenario, cfg)["table"], file=sys.stderr)
    report = run_hil(scenario, out, cfg, progress=None if args.quiet else progress_line)
    if not args.quiet:
        end_progress()
    print(summary_text(report))
    print(f"results in {out}/ (hil_report.json, hil_image_error.png)", file=sys.stderr)
    return EXIT_DIVERGED if report["result"]["diverged"] else EXIT_OK

