"""The suite's own scheduling (tests/conftest.py): under pytest-xdist a real-time module runs
alone, and no process a test starts (test_wheel's pytest) ever waits for those locks."""
from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: a process that imports the conftest as a worker would, says so, then asks for the shared lock
PROBE = ("import fcntl, tests.conftest as c; print('waiting', flush=True); "
         "c._lock('turnstile', fcntl.LOCK_SH); c._lock('run', fcntl.LOCK_SH); print('got it')")


def _probe(env: dict, timeout: float) -> bool:
    """True when the probe got the lock within ``timeout`` s of asking for it (the import,
    however slow the machine, is not counted)."""
    p = subprocess.Popen([sys.executable, "-c", PROBE], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline() == "waiting\n"
        p.wait(timeout)
        return p.stdout.read() == "got it\n"
    except subprocess.TimeoutExpired:
        return False
    finally:
        p.kill()
        p.wait()
        p.stdout.close()


@pytest.fixture()
def held(tmp_path):
    """Both lock files held exclusively, as by a real-time module of the other worker."""
    fds = [os.open(tmp_path / name, os.O_RDWR | os.O_CREAT, 0o600) for name in ("run", "turnstile")]
    for fd in fds:
        fcntl.flock(fd, fcntl.LOCK_EX)
    yield {k: v for k, v in os.environ.items() if k not in ("HELIVS_TEST_LOCK_PID", "PYTEST_XDIST_WORKER")} | {
        "HELIVS_TEST_LOCKS": str(tmp_path), "PYTEST_XDIST_WORKER": "gw7"}
    for fd in fds:
        os.close(fd)


def test_a_worker_waits_for_a_real_time_module(held):
    assert not _probe(held, timeout=3.0)


def test_a_process_a_test_started_never_waits(held):
    # it inherits its worker's environment, and the worker is the one holding the lock
    assert _probe({**held, "HELIVS_TEST_LOCK_PID": str(os.getpid())}, timeout=60.0)
