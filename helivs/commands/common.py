"""Pieces shared by the subcommands: link options, the FMI version option, the progress line,
logging, id pairs."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fmu_plant import ensure_fmu
from mavlink_bridge.link import KEY_ENV, Link, LinkConfig, load_key
from mavlink_bridge.observer import Observer
from mavlink_bridge.transport import open_transport

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def setup_logging(level: int = logging.INFO) -> None:
    """Log to stderr with the project's format (once per process)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level, format=LOG_FORMAT)


def progress_line(t: float, err: float) -> None:
    """The one-line progress display of long runs (stderr)."""
    print(f"\r  t = {t:7.2f} s   |dy| = {err:9.3f} px", end="", file=sys.stderr, flush=True)


def add_fmi_option(p: argparse.ArgumentParser, what: str = "the run") -> None:
    """Add ``--fmi 2|3``: which FMU of the plant ``what`` drives (default 2)."""
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                   help=f"FMI version of the plant FMU {what} drives: 2 (Helicopter.fmu) or 3 "
                        f"(Helicopter3.fmu), both built on demand into the FMU cache (default: 2)")


def fmu_for(args: argparse.Namespace) -> Path:
    """The FMU of ``args.fmi`` (``fmu_plant.ensure_fmu(fmi_version=...)``: the cache, built if
    missing). Raises fmu_plant.BuildError when it cannot be built."""
    return ensure_fmu(fmi_version=args.fmi)


def id_pair(text: str) -> tuple[int, int]:
    """``"SYS,COMP"`` -> (sys, comp) (argparse type)."""
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write SYS,COMP (two integers)") from None
    return a, b


def add_observer_options(p: argparse.ArgumentParser) -> None:
    """Add --mavlink-out URL (repeatable) and --mavlink-out-rate HZ (the observer output)."""
    p.add_argument("--mavlink-out", action="append", default=[], metavar="URL",
                   help="observer output for ground stations (QGroundControl, MAVProxy, MAVSDK), outside "
                        "the control loop: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or "
                        "tcpin:HOST:PORT; repeatable; it can never command the vehicle (docs/mavlink.md)")
    p.add_argument("--mavlink-out-rate", type=float, default=10.0, metavar="HZ",
                   help="telemetry rate of --mavlink-out, Hz of wall clock (HEARTBEAT stays 1 Hz; "
                        "default: %(default)s)")


def open_observer(args: argparse.Namespace):
    """The Observer of ``args.mavlink_out`` (None when there is none)."""
    if not args.mavlink_out:
        return None
    return Observer(args.mavlink_out, args.mavlink_out_rate,
                    (getattr(args, "sysid", 1), getattr(args, "compid", 1)))


def add_link_options(p: argparse.ArgumentParser, sysid: int, compid: int) -> None:
    """Add --sysid, --compid, --signing-key-file, --signing-key-env, --allow-mavlink1 to ``p``."""
    p.add_argument("--sysid", type=int, default=sysid, help="our MAVLink system id (default: %(default)s)")
    p.add_argument("--compid", type=int, default=compid, help="our component id (default: %(default)s)")
    add_signing_options(p)
    p.add_argument("--allow-mavlink1", action="store_true",
                   help="also accept MAVLink 1 frames on an unsigned link (default: rejected, counted "
                        "as mavlink1)")


def add_signing_options(p: argparse.ArgumentParser) -> None:
    """Add --signing-key-file and --signing-key-env to ``p``."""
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
    return Link(open_transport(args.connect), LinkConfig(args.sysid, args.compid, key, tlog=tlog,
                                                         allow_mavlink1=getattr(args, "allow_mavlink1", False)))
