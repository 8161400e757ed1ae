"""Progress where work is long, as whole lines when stderr is not a terminal (a log file keeps one
line per update, no carriage returns): run and hil (once per simulated second), stability (one
line per phase), bridge (where it listens, then while it waits)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def helivs(*argv, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "helivs", *argv], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def test_run_progress_is_one_line_per_simulated_second_in_a_log(tmp_path):
    r = helivs("run", "--transport", "direct", "--duration", "3", "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    ticks = re.findall(r"(?m)^  t = +(\d+\.\d\d) s   \|dy\| = +[\d.]+ px$", r.stderr)
    assert ticks == ["0.00", "1.00", "2.00", "3.00"], r.stderr


def test_stability_prints_each_phase(tmp_path):
    r = helivs("stability", "paper-true", "--no-cross-check", "--no-verify-delay")
    assert r.returncode == 0, r.stderr
    phases = re.findall(r"(?m)^helivs stability: \[ *[\d.]+ s\] (.*)$", r.stderr)
    assert phases[0].startswith("equilibrium and plant linearisation") and phases[-1] == "done"
    assert any(p.startswith("delay margin") for p in phases) and len(phases) >= 7


def test_bridge_says_where_it_listens(tmp_path):
    r = helivs("bridge", "--connect", "udpin:127.0.0.1:0", "--startup-timeout", "6", "--out", str(tmp_path / "b"))
    first = r.stderr.splitlines()[0]
    assert re.fullmatch(r"helivs bridge: listening on udpin:127\.0\.0\.1:\d+; start the controller with: "
                        r"helivs controller --connect udpout:127\.0\.0\.1:\d+", first), r.stderr
    assert "waiting for the controller's first setpoint: 5 s of at most 6 s" in r.stderr
    assert r.returncode == 1 and "no setpoint from controller" in r.stdout
