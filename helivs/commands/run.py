"""``helivs run``: one co-simulation of a scenario on a chosen transport."""
from __future__ import annotations

import argparse
import json
import sys

from fmu_plant import FMUError
from mavlink_bridge.cosim import run_cosim
from run_core.scenario import load_scenario

from .common import (
    UsageError,
    add_fmi_option,
    add_observer_options,
    add_out_options,
    end_progress,
    fmu_for,
    out_dir_for,
    progress_line,
)

DEFAULT_SCENARIO = "paper"


def add_parser(sub) -> None:
    r = sub.add_parser("run", help="co-simulate a scenario (default: the paper's, over UDP, lockstep)",
                       description="Run SCENARIO (a TOML file or a name in scenarios/; default: paper). "
                                   "Writes summary.json, trajectory.csv and PNG figures to --out.")
    r.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario TOML or name (default: paper)")
    r.add_argument("--transport", choices=("udp", "tcp", "serial", "memory", "direct"), default="udp",
                   help="direct = one process, no MAVLink; others = controller in its own process (memory: "
                        "same process, MAVLink codec, for tests) (default: udp)")
    r.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep", help="default: lockstep")
    r.add_argument("--controller-mode", choices=("torque", "rate"), default="torque",
                   help="thrust+torque setpoints (paper) or body rates+thrust (autopilot style)")
    add_out_options(r, "<scenario>")
    r.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    add_fmi_option(r)
    add_observer_options(r)
    r.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    """Exit 0 completed, 1 diverged; user errors raise (helivs.commands.common.run_command)."""
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    if args.transport == "direct" and args.controller_mode == "rate":
        raise UsageError("rate mode needs the plant node's body-rate loop (an autopilot's job); "
                         "use a MAVLink transport (udp, serial, memory)")
    if args.transport == "direct" and args.mavlink_out:
        raise UsageError("--mavlink-out needs a MAVLink transport (udp, tcp, serial, memory)")
    out = out_dir_for(args, scenario.name)
    fmu = fmu_for(args)
    progress = None if args.quiet else progress_line
    try:
        summary = run_cosim(scenario, out, transport=args.transport, mode=args.mode,
                            controller_mode=args.controller_mode, progress=progress, fmu_path=fmu,
                            mavlink_out=args.mavlink_out, mavlink_out_rate_hz=args.mavlink_out_rate)
    except FMUError as exc:
        raise UsageError(f"the plant refused the scenario: {exc} (summary in {out}/)") from None
    if progress:
        end_progress()
    print(json.dumps(summary, indent=2))
    print(f"results in {out}/", file=sys.stderr)
    return 1 if summary.get("diverged") else 0
