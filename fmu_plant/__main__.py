"""``python -m fmu_plant build [--out DIR]`` (and ``docs [--out FILE]``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fmu_plant",
        description="Build the helicopter plant FMU (FMI 2.0 CS + ME) from its C sources.",
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="compile the C sources and write DIR/Helicopter.fmu")
    b.add_argument("--out", default="build", metavar="DIR", help="output directory (default: build)")
    b.add_argument("--if-needed", action="store_true", help="only rebuild when a source is newer")
    d = sub.add_parser("docs", help="write the variable table (markdown) generated from variables.py")
    d.add_argument("--out", default="docs/fmu_variables.md", metavar="FILE")
    args = parser.parse_args(argv)

    if args.cmd == "build":
        from .build import BuildError, build_fmu, ensure_fmu

        try:
            path = ensure_fmu(args.out) if args.if_needed else build_fmu(args.out)
        except BuildError as e:
            print(e, file=sys.stderr)
            return 1
        print(path)
        return 0
    from .codegen import variables_markdown

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(variables_markdown())
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
