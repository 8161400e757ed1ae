"""``helivs bridge``: the plant node alone (the FMU as a MAVLink vehicle)."""
from __future__ import annotations

import argparse
import json
import sys

from mavlink_bridge import dialect
from mavlink_bridge.link import Link, LinkConfig, load_key
from mavlink_bridge.transport import UdpTransport, open_transport
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from run_core.scenario import load_scenario

from .common import (
    add_fmi_option,
    add_link_options,
    add_observer_options,
    add_out_options,
    fmu_for,
    id_pair,
    open_observer,
    out_dir_for,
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
    add_out_options(p, "bridge-<scenario>")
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


def _where(url: str, transport, scenario: str | None) -> str:
    """Where the plant node listens (or sends), and the controller command that talks to it."""
    scen = f" {scenario}" if scenario else ""
    if isinstance(transport, UdpTransport) and transport.listen:
        host, port = transport.address
        return (f"listening on udpin:{host}:{port}; start the controller with: helivs controller{scen} "
                f"--connect udpout:{'127.0.0.1' if host == '0.0.0.0' else host}:{port}")
    if isinstance(transport, UdpTransport):
        host, port = transport.peer
        return (f"sending to udpout:{host}:{port}; start the controller with: helivs controller{scen} "
                f"--connect udpin:{host}:{port}")
    return f"on {url}; start the controller on the other end of the line"


def _run(args: argparse.Namespace) -> int:
    setup_logging()
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    key = load_key(args.signing_key_file, args.signing_key_env)   # key and URL refused before --out is made
    transport = open_transport(args.connect)
    print(f"helivs bridge: {_where(args.connect, transport, args.scenario)}", file=sys.stderr, flush=True)
    try:
        out = out_dir_for(args, f"bridge-{scenario.name}")
        fmu = fmu_for(args)
    except BaseException:
        transport.close()
        raise
    cfg = PlantNodeConfig(mode=args.mode, controller_mode=args.controller_mode,
                          controller_ids=args.controller_ids,
                          setpoint_timeout_s=args.setpoint_timeout, startup_timeout_s=args.startup_timeout)
    observer = open_observer(args)
    try:
        with Link(transport, LinkConfig(args.sysid, args.compid, key, tlog=out / "link.tlog",
                                        tlog_block_s=args.tlog_block_s)) as link:
            node = PlantNode(link, cfg)
            node.observer = observer
            summary = node.run(scenario, out, fmu_path=fmu)
    finally:
        if observer is not None:
            observer.close()
    print(json.dumps(summary, indent=2))
    return 1 if summary["diverged"] else 0
