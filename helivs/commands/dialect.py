"""``helivs dialect``: let stock pymavlink tools (mavlogdump.py, mavloss.py, MAVProxy) decode the
helivs messages by name."""
from __future__ import annotations

import argparse
import sys

from mavlink_bridge import dialect


def add_parser(sub) -> None:
    p = sub.add_parser(
        "dialect", help="install the helivs MAVLink dialect where pymavlink's tools find it",
        description="Without options: print where pymavlink looks for dialects, whether the helivs "
                    "dialect is installed there and the environment that selects it. --install "
                    "writes the generated module there as pymavlink.dialects.v20.helivs; then e.g. "
                    "`MAVLINK20=1 mavlogdump.py --dialect helivs runs/paper/link.tlog` "
                    "(docs/mavlink.md).")
    p.add_argument("--install", action="store_true",
                   help="write helivs.py (+ helivs.xml) into pymavlink's dialects/v20 directory")
    p.add_argument("--target", metavar="DIR", help="install into DIR instead")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.install:
        try:
            path = dialect.install(args.target)
        except OSError as exc:
            print(f"helivs dialect: cannot write there ({exc}); use --target DIR inside a "
                  f"writable copy of pymavlink, or a virtual environment of your own", file=sys.stderr)
            return 2
        print(f"installed {path}")
    else:
        state = "installed" if dialect.installed() else "not installed (helivs dialect --install)"
        print(f"pymavlink dialects: {dialect.install_dir()}  helivs: {state}")
    env = " ".join(f"{k}={v}" for k, v in dialect.ENV_ROUTE.items())
    print(f"use: export {env}   (or: MAVLINK20=1 mavlogdump.py --dialect helivs FILE.tlog; "
          f"mavproxy.py --dialect helivs ...)")
    return 0
