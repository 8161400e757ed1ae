"""SIGINT (Ctrl-C) and SIGTERM stop every long command cleanly: exit 130 / 143, no traceback,
summary.json (and hil_report.json) written with reason "interrupted", every child process ended.

Each command runs as a real `helivs` process in its own session; the signal goes to its whole
process group, as a terminal's Ctrl-C does (so the controller process and Dask workers get it
too, where they share the group)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def _start(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "helivs", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            kids = {int(k) for t in Path(f"/proc/{p}/task").iterdir()
                    for k in (t / "children").read_text().split()}
        except OSError:
            continue
        out |= kids
        todo.extend(kids)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _rows(path: Path) -> int:
    """Rows so far of a .npy (a run's trajectory.npy is valid after every block) or a CSV."""
    try:
        if path.suffix == ".npy":
            return len(np.load(path, mmap_mode="r"))
        return len(path.read_text().splitlines()) - 1
    except (OSError, ValueError, EOFError):           # not there yet / header not yet written
        return 0


def interrupt(argv, sig, ready, timeout_s=120.0):
    """Start ``helivs ARGV``, wait for ``ready()``, signal its group; return (rc, stderr, children)."""
    p = _start(argv)
    deadline = time.monotonic() + timeout_s
    try:
        while not ready():
            assert p.poll() is None, p.communicate()[1]
            assert time.monotonic() < deadline, "never got ready"
            time.sleep(0.1)
        kids = _descendants(p.pid)
        os.killpg(p.pid, sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    left = set()
    for _ in range(50):                    # worker processes may take a moment to finish exiting
        left = {k for k in kids if _alive(k)}
        if not left:
            break
        time.sleep(0.1)
    assert not left, f"processes left running: {left}"
    assert "Traceback" not in err, err
    return p.returncode, err, kids


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("transport, sig, code", [("udp", signal.SIGINT, 130), ("direct", signal.SIGTERM, 143),
                                                  ("serial", signal.SIGTERM, 143)])
def test_run_stops_cleanly(tmp_path, transport, sig, code):
    out = tmp_path / "run"
    rc, err, kids = interrupt(["run", "--transport", transport, "--duration", "30", "--out", str(out), "-q"], sig,
                              lambda: _rows(out / "trajectory.npy") > 200)
    assert rc == code, err
    assert err.strip().endswith("interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)")
    s = _summary(out)
    assert s["reason"] == "interrupted" and 0 < s["steps"] < 15000
    if transport != "direct":
        assert kids, "the controller process should have been a child"


def test_bridge_waiting_for_its_controller_stops_cleanly(tmp_path):
    out = tmp_path / "bridge"
    rc, err, _ = interrupt(["bridge", "--connect", "udpin:127.0.0.1:0", "--out", str(out)], signal.SIGTERM,
                           lambda: (out / "trajectory.npy").exists())
    assert rc == 143, err
    assert _summary(out)["reason"] == "interrupted"


def test_hil_writes_its_report_when_interrupted(tmp_path):
    out = tmp_path / "hil"
    rc, err, kids = interrupt(["hil", "hil", "--out", str(out), "-q"], signal.SIGINT,
                              lambda: _rows(out / "trajectory.npy") > 300)
    assert rc == 130, err
    assert kids
    report = json.loads((out / "hil_report.json").read_text())
    assert report["result"]["reason"] == "interrupted"


def test_stability_stops_cleanly(tmp_path):
    t0 = time.monotonic()
    rc, err, _ = interrupt(["stability", "paper-true"], signal.SIGINT, lambda: time.monotonic() - t0 > 6)
    assert rc == 130 and err.strip().endswith("helivs stability: interrupted"), err


def test_campaign_stops_without_worker_tracebacks(tmp_path):
    out = tmp_path / "campaign"
    rc, err, kids = interrupt(["campaign", str(REPO / "campaigns" / "smoke.toml"), "--out", str(out),
                               "--workers", "2", "--duration", "30"], signal.SIGINT,
                              lambda: _rows(out / "runs.csv") >= 1, timeout_s=180)
    assert rc == 130, err
    assert "rerun with --resume" in err
    assert len(kids) >= 2                   # the two worker processes (and their nannies' helpers)


_FINALIZER_PROBE = """
import argparse, sys, time
from helivs.commands import common

class Finalized:
    def __del__(self):             # as when the signal arrives while a __del__ runs (a Plant collected)
        raise {exc}

def work(args):
    Finalized()                    # collected at once: Python ignores what its __del__ raised
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        pass
    print("not interrupted", file=sys.stderr)
    return 0

sys.exit(common.run_command("probe", work, argparse.Namespace()))
"""


@pytest.mark.parametrize("exc, code, text", [("KeyboardInterrupt", 130, "helivs probe: interrupted"),
                                             ("common.Terminated", 143, "helivs probe: terminated (SIGTERM)")])
def test_an_interrupt_that_lands_in_a_finalizer_is_not_lost(exc, code, text):
    """Python swallows an exception raised in ``__del__`` ("Exception ignored in ..."); a Ctrl-C or
    SIGTERM that arrives while one runs was lost that way, and the command ran on to its end
    (seen once in CI: `helivs stability` interrupted while a Plant was collected). run_command
    raises it again."""
    p = subprocess.run([sys.executable, "-c", _FINALIZER_PROBE.format(exc=exc)], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert p.returncode == code, p.stderr
    assert p.stderr.strip().endswith(text) and "Traceback" not in p.stderr and "not interrupted" not in p.stderr
