"""``helivs sitl ardupilot|px4``: fly the controller through a SITL autopilot (docs/sitl.md)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from run_core.scenario import load_scenario
from sitl.runner import ARDUPILOT_ENV, PX4_ENV, fly, resolve_binary

from .common import add_out_options, out_dir_for, setup_logging


def add_parser(sub) -> None:
    p = sub.add_parser("sitl", help="fly the controller through ArduPilot/PX4 SITL with the FMU as physics",
                       description="Fly the controller through a SITL autopilot with the helicopter FMU "
                                   "as its physics (docs/sitl.md).")
    autopilots = p.add_subparsers(dest="autopilot", required=True, metavar="AUTOPILOT")
    for name, env in (("ardupilot", ARDUPILOT_ENV), ("px4", PX4_ENV)):
        s = autopilots.add_parser(name, help=f"{name} SITL", description=f"Fly through {name} SITL "
                                  f"(the binary: --binary or ${env}).")
        s.add_argument("scenario", nargs="?", default="paper", help="scenario TOML or name (default: paper)")
        s.add_argument("--binary", help=f"the SITL binary (default: ${env})")
        add_out_options(s, f"sitl-{name}-<scenario>")
        s.add_argument("--duration", type=float, help="vehicle-time seconds to fly after engagement")
        s.add_argument("--speedup", type=float, default=1.0,
                       help="vehicle seconds per wall second (ArduPilot: SITL's --speedup; PX4: our lockstep "
                            "pacing, 0 = as fast as PX4 answers) (default 1)")
        s.add_argument("--camera-rate", type=float, default=50.0, help="image features and state streams, Hz")
        s.add_argument("--ready-timeout", type=float, default=180.0, help="vehicle s to wait for arming readiness")
        s.add_argument("--climb-timeout", type=float, default=120.0, help="vehicle s to wait for the climb")
        s.add_argument("--factory", default="controller:make_controller", help="controller library MODULE:FUNC")
        if name == "ardupilot":
            s.add_argument("--defaults", help="parameter file instead of the built-in copter-heli + helivs one")
            s.add_argument("--ideal-ahrs", action="store_true",
                           help="analysis: ArduPilot uses the simulator's true state instead of EKF3 "
                                "(AHRS_EKF_TYPE 10), isolating the estimator's errors")
        else:
            s.add_argument("--rootfs", metavar="DATA", help="PX4's data directory with init.d-posix/ (default: BINARY/../../etc); each run gets a fresh working directory in --out")
            s.add_argument("--autostart", type=int, default=10016, help="PX4_SYS_AUTOSTART airframe id")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    """Exit 0 completed, 1 diverged, 2 could not fly (the reason on stderr)."""
    setup_logging()
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    env = ARDUPILOT_ENV if args.autopilot == "ardupilot" else PX4_ENV
    binary = resolve_binary(args.binary, env, "ArduPilot" if args.autopilot == "ardupilot" else "PX4")
    out = out_dir_for(args, f"sitl-{args.autopilot}-{scenario.name}")
    extra = ({"defaults": Path(args.defaults) if args.defaults else None, "ideal_ahrs": args.ideal_ahrs}
             if args.autopilot == "ardupilot"
             else {"rootfs": Path(args.rootfs) if args.rootfs else None, "autostart": args.autostart})
    summary = fly(args.autopilot, scenario, out, binary, camera_rate_hz=args.camera_rate,
                  speedup=args.speedup, ready_timeout_s=args.ready_timeout,
                  climb_timeout_s=args.climb_timeout, factory=args.factory, **extra)
    print(json.dumps(summary, indent=2, default=float))
    return 1 if summary.get("diverged") else 0
