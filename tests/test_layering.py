"""The package floors of docs/INTERFACES.md hold in the code: every project import (read with
ast from the sources, including imports inside functions) goes to an allowed package, no project
import sits inside a function, and argparse is imported only by the CLI package."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _table() -> dict[str, set[str]]:
    text = (REPO / "docs" / "INTERFACES.md").read_text()
    block = text.split("<!-- layering:begin -->")[1].split("<!-- layering:end -->")[0]
    allowed: dict[str, set[str]] = {}
    for row in block.strip().splitlines()[2:]:
        cells = [c.strip() for c in row.strip("|").split("|")]
        pkg = cells[1].strip("`")
        deps = cells[3]
        allowed[pkg] = set() if deps == "-" else ({"*"} if deps == "all of the above" else
                                                   {d.strip() for d in deps.split(",")})
    return allowed


ALLOWED = _table()
PACKAGES = set(ALLOWED)


def _imports(path: Path):
    """(line, target package, inside a function?, module) for each project import of ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    own = path.relative_to(REPO).parts[0]
    out = []

    def visit(node, in_func):
        for ch in ast.iter_child_nodes(node):
            f = in_func or isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(ch, ast.Import):
                for a in ch.names:
                    out.append((ch.lineno, a.name.split(".")[0], f, a.name))
            elif isinstance(ch, ast.ImportFrom):
                mod = own if ch.level else ch.module
                out.append((ch.lineno, mod.split(".")[0], f, mod))
            visit(ch, f)
    visit(tree, False)
    return out


SOURCES = sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


def test_the_table_names_every_package_and_floor():
    assert PACKAGES == {"fmu_plant", "controller", "run_core", "mavlink_bridge", "sitl", "stability", "hil",
                        "campaign", "helivs"}
    assert len(SOURCES) > 50


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(REPO)))
def test_imports_follow_the_floors(path: Path):
    own = path.relative_to(REPO).parts[0]
    bad = []
    for line, target, in_func, mod in _imports(path):
        if target == "argparse" and own != "helivs":
            bad.append(f"{line}: argparse outside the CLI package")
        if target not in PACKAGES:
            continue
        if in_func:
            bad.append(f"{line}: project import inside a function: {mod}")
        if target != own and "*" not in ALLOWED[own] and target not in ALLOWED[own]:
            bad.append(f"{line}: {own} may not import {mod}")
    assert not bad, "\n".join(bad)


def test_the_checker_catches_a_climbing_import(tmp_path):
    """The check itself can fail: a synthetic controller module importing run_core is caught."""
    fake = REPO / "controller" / "_layering_probe.py"
    fake.write_text("def f():\n    from run_core import scenario\n")
    try:
        found = _imports(fake)
    finally:
        fake.unlink()
    assert found == [(2, "run_core", True, "run_core")]
    assert "run_core" not in ALLOWED["controller"]


def test_no_file_cites_documents_outside_the_repository():
    pattern = re.compile(r"DESIGN\.md|PAPER-NOTES|\.\./shared")
    hits = []
    for p in sorted(REPO.rglob("*")):
        if p.suffix not in (".py", ".md", ".c", ".h", ".toml") or any(
                part in (".venv", ".git", "runs", "build") for part in p.relative_to(REPO).parts):
            continue
        if p == Path(__file__):
            continue
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{p.relative_to(REPO)}:{i}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits[:40]) + f"\n({len(hits)} in all)"
