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
#: a process that imports the conftest as a worker would and asks for the shared lock
PROBE = "import fcntl, tests.conftest as c; c._lock('turnstile', fcntl.LOCK_SH); c._lock('run', fcntl.LOCK_SH); print('got it')"


def _probe(env: dict, timeout: float) -> str | None:
    """The probe's output, or None when it was still waiting after ``timeout`` s."""
    try:
        return subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=timeout, check=True).stdout
    except subprocess.TimeoutExpired:
        return None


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
    assert _probe(held, timeout=3.0) is None


def test_a_process_a_test_started_never_waits(held):
    # it inherits its worker's environment, and the worker is the one holding the lock
    assert _probe({**held, "HELIVS_TEST_LOCK_PID": str(os.getpid())}, timeout=60.0) == "got it\n"
