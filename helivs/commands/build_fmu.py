"""``helivs build-fmu``: compile the plant FMU; ``helivs fmu-docs``: regenerate its variable table."""
from __future__ import annotations

import argparse
from pathlib import Path

from fmu_plant import build_fmu, variables_markdown
from run_core.outdir import prepare_out_dir

from .common import UsageError


def add_parser(sub) -> None:
    b = sub.add_parser("build-fmu", help="compile the C plant and write Helicopter.fmu (or Helicopter3.fmu)",
                       description="Compile fmu_plant/src with the system C compiler into DIR/Helicopter.fmu "
                                   "(FMI 2.0 CS + ME) or, with --fmi 3, DIR/Helicopter3.fmu (FMI 3.0 CS + "
                                   "ME) and print its path. Runs build it on demand into the FMU cache "
                                   "(see docs/INTERFACES.md); this command builds a copy where you want it.")
    b.add_argument("--out", default="build", metavar="DIR", help="output folder (default: build)")
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default: 2)")
    b.set_defaults(func=_build)
    d = sub.add_parser("fmu-docs", help="write the FMU variable table (markdown) generated from variables.py",
                       description="Regenerate docs/fmu_variables.md from fmu_plant/variables.py.")
    d.add_argument("--out", default="docs/fmu_variables.md", metavar="FILE", help="default: %(default)s")
    d.set_defaults(func=_docs)


def _build(args: argparse.Namespace) -> int:
    """BuildError (no compiler, a failed compile) and an unusable --out are user errors (exit 2)."""
    prepare_out_dir(args.out, marker=False, allow_existing=True)
    print(build_fmu(args.out, fmi_version=args.fmi))
    return 0


def _docs(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory (give the markdown file's name)")
    prepare_out_dir(out.parent, marker=False, allow_existing=True)
    out.write_text(variables_markdown())
    print(out)
    return 0
