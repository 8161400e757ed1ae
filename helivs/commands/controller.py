"""``helivs controller``: the controller process (a MAVLink 2 companion computer).

The co-simulation launcher (mavlink_bridge.cosim) starts it as ``python -m
helivs.commands.controller ...``: the same command line, without loading the other subcommands.
"""
from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
from pathlib import Path

from mavlink_bridge import dialect
from mavlink_bridge.controller_node import (
    ControllerNode,
    ControllerNodeConfig,
    load_factory,
)
from run_core.scenario import load_scenario

from .common import add_link_options, id_pair, open_link, run_command, setup_logging


def add_parser(sub) -> None:
    p = sub.add_parser(
        "controller", help="the controller process (MAVLink)",
        description="The adaptive visual-servoing controller as a MAVLink 2 companion computer: "
                    "consumes ATTITUDE, LOCAL_POSITION_NED and IMAGE_FEATURES, streams setpoints.")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML or name whose controller settings are used (default: paper)")
    p.add_argument("--connect", default="udpout:127.0.0.1:14560", metavar="URL",
                   help="udpout:HOST:PORT, udpin:HOST:PORT or serial:DEVICE:BAUD (default: %(default)s)")
    p.add_argument("--mode", choices=("torque", "rate"), default="torque",
                   help="THRUST_TORQUE_SETPOINT (thrust N, tau N) or SET_ATTITUDE_TARGET (rates + thrust)")
    p.add_argument("--target", type=id_pair, default=(1, 1), metavar="SYS,COMP",
                   help="vehicle ids (default: 1,1)")
    p.add_argument("--silence-timeout", type=float, default=2.0, metavar="S",
                   help="exit with status 3 after S s without a message from the vehicle (default: %(default)s)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="exit with status 3 if the vehicle is not heard within S s (default: %(default)s)")
    p.add_argument("--no-diagnostics", action="store_true", help="do not send IBVS_DIAGNOSTICS diagnostics")
    p.add_argument("--tlog", metavar="PATH", help="also log this end's frames to PATH")
    p.add_argument("--stats", metavar="PATH",
                   help="write timing (compute time per step), link counts and events as JSON to PATH, "
                        "every --stats-interval s and at exit")
    p.add_argument("--stats-interval", type=float, default=0.5, metavar="S",
                   help="wall-clock seconds between two --stats snapshots; 0: at exit only "
                        "(default: %(default)s)")
    p.add_argument("--max-gap", type=float, metavar="S",
                   help="after a gap of more than S s between states (an outage), advance the "
                        "controller's clock by S only (default: off)")
    p.add_argument("--state-window", type=float, default=0.001, metavar="S",
                   help="ATTITUDE, LOCAL_POSITION_NED and IMAGE_FEATURES stamped less than S s apart "
                        "make one state (the plant node stamps them alike; a vehicle's camera and "
                        "autopilot do not: 0.1 through SITL) (default: %(default)s)")
    p.add_argument("--spin", type=float, default=0.0, metavar="S",
                   help="busy-wait up to S s for the next state before blocking (UDP; lockstep "
                        "runs: `helivs run` sets 0.0003; costs CPU, so 0 for real time) (default: %(default)s)")
    p.add_argument("--factory", default="controller:make_controller", metavar="MODULE:FUNC",
                   help="the controller library: FUNC(ControllerConfig) -> object with step(t, meas) "
                        "and diagnostics() (default: %(default)s)")
    p.add_argument("--config-stdin", action="store_true",
                   help="internal (used by `helivs run`): read the pickled (ControllerConfig, period_s) "
                        "from the launcher's pipe on stdin instead of a scenario")
    add_link_options(p, sysid=1, compid=dialect.load().MAV_COMP_ID_ONBOARD_COMPUTER)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    setup_logging()
    if args.config_stdin:
        ctrl_cfg, period_s = pickle.load(sys.stdin.buffer)
    else:
        scenario = load_scenario(args.scenario)
        ctrl_cfg, period_s = scenario.controller_cfg, scenario.period_s
    ctrl = load_factory(args.factory)(dataclasses.replace(ctrl_cfg, mode=args.mode))
    if hasattr(ctrl, "warm_up"):
        ctrl.warm_up()              # load the compiled kernels before the first state arrives
    cfg = ControllerNodeConfig(mode=args.mode, target=args.target,
                               period_s=period_s, silence_timeout_s=args.silence_timeout,
                               startup_timeout_s=args.startup_timeout, diagnostics=not args.no_diagnostics,
                               max_gap_s=args.max_gap, stats_path=Path(args.stats) if args.stats else None,
                               stats_interval_s=args.stats_interval, state_window_s=args.state_window,
                               spin_s=args.spin)
    with open_link(args, Path(args.tlog) if args.tlog else None) as link:
        node = ControllerNode(link, ctrl, cfg)
        status = node.run()
    print(f"helivs controller: {node.message}", file=sys.stderr if status else sys.stdout)
    return status


def main(argv: list[str] | None = None) -> int:
    """``helivs controller ARGS`` as a program of its own."""
    p = argparse.ArgumentParser(prog="helivs")
    add_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["controller", *(sys.argv[1:] if argv is None else argv)])
    return run_command("controller", args.func, args)


if __name__ == "__main__":
    raise SystemExit(main())
