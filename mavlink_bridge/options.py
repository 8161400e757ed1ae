"""Command lines of ``helivs bridge`` and ``helivs controller``; their shared ids, signing, tlog."""
from __future__ import annotations

import argparse
from pathlib import Path

from mavlink_bridge import dialect
from mavlink_bridge.link import KEY_ENV, Link, LinkConfig, load_key
from mavlink_bridge.transport import open_transport

_mav = dialect.load()


def add_link_options(p: argparse.ArgumentParser, sysid: int, compid: int) -> None:
    """Add --sysid, --compid, --signing-key-file, --signing-key-env to ``p``."""
    p.add_argument("--sysid", type=int, default=sysid, help="our MAVLink system id (default: %(default)s)")
    p.add_argument("--compid", type=int, default=compid, help="our component id (default: %(default)s)")
    p.add_argument("--signing-key-file", metavar="PATH",
                   help="turn MAVLink 2 signing on with this 32-byte key (raw or 64 hex digits)")
    p.add_argument("--signing-key-env", metavar="VAR", nargs="?", const=KEY_ENV,
                   help=f"turn signing on with the key (64 hex digits) in env variable VAR "
                        f"(default VAR: {KEY_ENV})")


def open_link(args: argparse.Namespace, tlog: Path | None) -> Link:
    """Open ``args.connect`` as a Link with the ids and signing of ``args``; truncates ``tlog``."""
    key = load_key(args.signing_key_file, args.signing_key_env)
    if tlog is not None:
        tlog.unlink(missing_ok=True)
    return Link(open_transport(args.connect), LinkConfig(args.sysid, args.compid, key, tlog=tlog))


def plant_parser() -> argparse.ArgumentParser:
    """Arguments of ``helivs bridge`` (mavlink_bridge.plant_node)."""
    p = argparse.ArgumentParser(
        prog="helivs bridge",
        description="The plant node: drives the helicopter FMU and talks MAVLink 2 to a controller "
                    "(start `helivs controller --connect ...` against it). Writes trajectory.csv, "
                    "summary.json, plots and link.tlog to --out.")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML or name (default: paper)")
    p.add_argument("--connect", default="udpin:127.0.0.1:14560", metavar="URL",
                   help="udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD (default: %(default)s)")
    p.add_argument("--out", default="runs/bridge", metavar="DIR", help="result folder (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--controller-mode", choices=("torque", "rate"), default="torque",
                   help="setpoints accepted: THRUST_TORQUE_SETPOINT or SET_ATTITUDE_TARGET rates+thrust")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    p.add_argument("--controller-ids", default="1,191", metavar="SYS,COMP",
                   help="ids whose setpoints are accepted (default: %(default)s)")
    p.add_argument("--setpoint-timeout", type=float, metavar="S",
                   help="failsafe timeout (default: 1 s wall clock in lockstep, 0.1 s age in realtime)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="longest wait for the controller's first setpoint (default: %(default)s)")
    add_link_options(p, sysid=1, compid=_mav.MAV_COMP_ID_AUTOPILOT1)
    return p


def controller_parser() -> argparse.ArgumentParser:
    """Arguments of ``helivs controller`` (mavlink_bridge.controller_node)."""
    p = argparse.ArgumentParser(
        prog="helivs controller",
        description="The adaptive visual-servoing controller as a MAVLink 2 companion computer: "
                    "consumes ATTITUDE, LOCAL_POSITION_NED and IMAGE_FEATURES, streams setpoints.")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML or name whose controller settings are used (default: paper)")
    p.add_argument("--connect", default="udpout:127.0.0.1:14560", metavar="URL",
                   help="udpout:HOST:PORT, udpin:HOST:PORT or serial:DEVICE:BAUD (default: %(default)s)")
    p.add_argument("--mode", choices=("torque", "rate"), default="torque",
                   help="THRUST_TORQUE_SETPOINT (thrust N, tau N) or SET_ATTITUDE_TARGET (rates + thrust)")
    p.add_argument("--target", default="1,1", metavar="SYS,COMP", help="vehicle ids (default: %(default)s)")
    p.add_argument("--silence-timeout", type=float, default=2.0, metavar="S",
                   help="exit with status 3 after S s without a message from the vehicle (default: %(default)s)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="exit with status 3 if the vehicle is not heard within S s (default: %(default)s)")
    p.add_argument("--no-diagnostics", action="store_true", help="do not send IBVS_DIAGNOSTICS diagnostics")
    p.add_argument("--tlog", metavar="PATH", help="also log this end's frames to PATH")
    p.add_argument("--stats", metavar="PATH",
                   help="write timing (compute time per step), link counts and events as JSON to PATH, "
                        "every 0.5 s and at exit")
    p.add_argument("--max-gap", type=float, metavar="S",
                   help="after a gap of more than S s between states (an outage), advance the "
                        "controller's clock by S only (default: off)")
    p.add_argument("--factory", default="controller:make_controller", metavar="MODULE:FUNC",
                   help="the controller library: FUNC(ControllerConfig) -> object with step(t, meas) "
                        "and diagnostics() (default: %(default)s)")
    p.add_argument("--config-stdin", action="store_true",
                   help="internal (used by `helivs run`): read the pickled (ControllerConfig, period_s) "
                        "from the launcher's pipe on stdin instead of a scenario")
    add_link_options(p, sysid=1, compid=_mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    return p
