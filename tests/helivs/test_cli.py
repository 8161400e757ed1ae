"""The `helivs` command: every subcommand is wired and has a helpful --help."""
import subprocess
import sys

import pytest

from helivs.cli import build_parser

COMMANDS = sorted(build_parser()._subparsers._group_actions[0].choices)


def test_the_subcommands_are_all_there():
    assert COMMANDS == sorted(["run", "build-fmu", "fmu-docs", "bridge", "controller", "stability", "hil",
                               "sitl", "campaign", "dialect"])


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command):
    r = subprocess.run([sys.executable, "-m", "helivs", command, "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout and len(r.stdout.splitlines()) > 3


def test_build_fmu_prints_the_path(tmp_path):
    r = subprocess.run([sys.executable, "-m", "helivs", "build-fmu", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == str(tmp_path / "Helicopter.fmu")
    assert (tmp_path / "Helicopter.fmu").stat().st_size > 10_000
