"""``helivs bridge``: the plant node alone (the FMU as a MAVLink vehicle)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mavlink_bridge import dialect
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from run_core.scenario import load_scenario

from .common import (
    add_fmi_option,
    add_link_options,
    add_observer_options,
    fmu_for,
    id_pair,
    open_link,
    open_observer,
    setup_logging,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "bridge", help="the plant node: drives the FMU over MAVLink",
        description="The plant node: drives the helicopter FMU and talks MAVLink 2 to a controller "
                    "(start `helivs controller --connect ...` against it). Writes trajectory.csv, "
                    "summary.json, plots and link.tlog to --out.")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML or name (default: paper)")
    p.add_argument("--connect", default="udpin:127.0.0.1:14560", metavar="URL",
                   help="udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT or "
                        "serial:DEVICE:BAUD (default: %(default)s)")
    p.add_argument("--out", default="runs/bridge", metavar="DIR", help="result folder (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--controller-mode", choices=("torque", "rate"), default="torque",
                   help="setpoints accepted: THRUST_TORQUE_SETPOINT or SET_ATTITUDE_TARGET rates+thrust")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    p.add_argument("--controller-ids", type=id_pair, default=(1, 191), metavar="SYS,COMP",
                   help="ids whose setpoints are accepted (default: 1,191)")
    p.add_argument("--setpoint-timeout", type=float, metavar="S",
                   help="failsafe timeout (default: 1 s wall clock in lockstep; in realtime a setpoint "
                        "age of 3 x the measured schedule disturbance, at least 0.1 s, at most 0.5 s; "
                        "docs/mavlink.md)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="longest wait for the controller's first setpoint (default: %(default)s)")
    add_fmi_option(p, "the plant node")
    add_link_options(p, sysid=1, compid=dialect.load().MAV_COMP_ID_AUTOPILOT1)
    add_observer_options(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    setup_logging()
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    fmu = fmu_for(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = PlantNodeConfig(mode=args.mode, controller_mode=args.controller_mode,
                          controller_ids=args.controller_ids,
                          setpoint_timeout_s=args.setpoint_timeout, startup_timeout_s=args.startup_timeout)
    observer = open_observer(args)
    try:
        with open_link(args, out / "link.tlog") as link:
            node = PlantNode(link, cfg)
            node.observer = observer
            summary = node.run(scenario, out, fmu_path=fmu)
    finally:
        if observer is not None:
            observer.close()
    print(json.dumps(summary, indent=2))
    return 1 if summary["diverged"] else 0
