"""``helivs``: the command-line entry point, the one place with argparse (one module per
subcommand in :mod:`helivs.commands`). Every command runs through
:func:`helivs.commands.common.run_command`: user errors are one line on stderr and exit 2,
SIGINT/SIGTERM end a run cleanly (exit 130/143), a bug shows its traceback (exit 70)."""
from __future__ import annotations

import argparse
import logging
import sys

from helivs import __version__
from helivs.commands import (
    bridge,
    build_fmu,
    campaign,
    controller,
    dialect,
    hil,
    run,
    sitl,
    stability,
)
from helivs.commands.common import EXIT_CODES_TEXT, LOG_FORMAT, run_command

#: the subcommands in the order ``helivs --help`` lists them
COMMANDS = (run, build_fmu, bridge, controller, stability, hil, sitl, campaign, dialect)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="helivs", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXIT_CODES_TEXT,
        description="Adaptive uncalibrated visual servoing of a small helicopter: FMU plant, "
                    "controller and MAVLink co-simulation.")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    p.add_argument("--version", action="version", version=f"helivs {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format=LOG_FORMAT)
    return run_command(args.command, args.func, args)


if __name__ == "__main__":
    sys.exit(main())
