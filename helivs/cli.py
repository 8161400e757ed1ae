"""``helivs``: the command-line entry point (one subcommand per job)."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

DEFAULT_SCENARIO = "paper"


def _cmd_build_fmu(args: argparse.Namespace) -> int:
    from fmu_plant import build_fmu
    print(build_fmu(args.out))
    return 0


def _progress(t: float, err: float) -> None:
    print(f"\r  t = {t:7.2f} s   |dy| = {err:9.3f} px", end="", file=sys.stderr, flush=True)


def _cmd_run(args: argparse.Namespace) -> int:
    from helivs.scenario import ScenarioError, load_scenario
    try:
        scenario = load_scenario(args.scenario, duration_s=args.duration)
    except ScenarioError as exc:
        print(f"helivs run: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/{scenario.name}")
    progress = None if args.quiet else _progress
    from fmu_plant import FMUError
    try:
        summary = _run(scenario, out, args, progress)
    except FMUError as exc:
        print(f"\nhelivs run: the plant refused the scenario: {exc} (summary in {out}/)", file=sys.stderr)
        return 2
    if summary is None:
        return 2
    if progress:
        print(file=sys.stderr)
    print(json.dumps(summary, indent=2))
    print(f"results in {out}/", file=sys.stderr)
    return 1 if summary.get("diverged") else 0


def _run(scenario, out: Path, args: argparse.Namespace, progress) -> dict | None:
    """Run with the transport of ``args``; None if the options do not go together."""
    if args.transport == "direct":
        if args.controller_mode == "rate":
            print("helivs run: rate mode needs the plant node's body-rate loop (an autopilot's job); "
                  "use a MAVLink transport (udp, serial, memory)", file=sys.stderr)
            return None
        from helivs.cosim import run_direct
        return run_direct(scenario, out, progress=progress)
    from mavlink_bridge.launcher import run_cosim
    return run_cosim(scenario, out, transport=args.transport, mode=args.mode,
                     controller_mode=args.controller_mode, progress=progress)


#: Subcommands that are whole programs of their own: ``helivs NAME ARGS`` = ``NAME`` module's main(ARGS).
FORWARDED = {
    "bridge": ("mavlink_bridge.plant_node", "the plant node: drives the FMU over MAVLink"),
    "controller": ("mavlink_bridge.controller_node", "the controller process (MAVLink)"),
    "stability": ("controller.stability", "linearised stability checks (python-control)"),
    "hil": ("mavlink_bridge.hil", "hardware-in-the-loop rehearsal: real time, real links, faults"),
    "campaign": ("campaign.cli", "Monte-Carlo robustness campaigns on Dask"),
    "sitl": ("mavlink_bridge.sitl.runner", "fly the controller through ArduPilot/PX4 SITL with the FMU as physics"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="helivs",
        description="Adaptive uncalibrated visual servoing of a small helicopter: FMU plant, "
                    "controller and MAVLink co-simulation.")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    b = sub.add_parser("build-fmu", help="compile the C plant and write Helicopter.fmu",
                       description="Compile fmu_plant/src with the system C compiler into DIR/Helicopter.fmu "
                                   "(FMI 2.0 CS + ME) and print its path.")
    b.add_argument("--out", default="build", metavar="DIR", help="output folder (default: build)")
    b.set_defaults(func=_cmd_build_fmu)

    r = sub.add_parser("run", help="co-simulate a scenario (default: the paper's, over UDP, lockstep)",
                       description="Run SCENARIO (a TOML file or a name in scenarios/; default: paper). "
                                   "Writes summary.json, trajectory.csv and PNG figures to --out.")
    r.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario TOML or name (default: paper)")
    r.add_argument("--transport", choices=("udp", "serial", "memory", "direct"), default="udp",
                   help="direct = one process, no MAVLink; others = controller in its own process (memory: "
                        "same process, MAVLink codec, for tests) (default: udp)")
    r.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep", help="default: lockstep")
    r.add_argument("--controller-mode", choices=("torque", "rate"), default="torque",
                   help="thrust+torque setpoints (paper) or body rates+thrust (autopilot style)")
    r.add_argument("--out", metavar="DIR", help="result folder (default: runs/<scenario name>)")
    r.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=_cmd_run)

    for name, (module, text) in FORWARDED.items():
        sub.add_parser(name, help=text, add_help=False, description=f"{text}; see `helivs {name} --help`.")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in FORWARDED:
        import importlib
        return importlib.import_module(FORWARDED[argv[0]][0]).main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
