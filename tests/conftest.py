"""Shared fixtures. The FMUs (FMI 2.0 and 3.0) are built once per test session, and the
controller's kernels compiled once, into a cache folder of the session (``HELIVS_CACHE_DIR``,
set here before any test module imports the project, and inherited by every process the tests
start), so the suite never depends on, or writes to, the user's cache or the current directory.

Under pytest-xdist (the README's command: two workers, a test file per worker at a time), a test
module marked ``realtime`` (``pytestmark = pytest.mark.realtime``: it runs the plant against the
wall clock and judges the pace it kept) runs alone: it takes an exclusive lock for the whole
module, fixtures included; every other module, and each worker's compile of the controller's
kernels at its start, a shared one (:func:`_realtime_alone`). So a real-time test meets the
machine's own load, never the other worker's; the rest runs two at a time."""
from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from pathlib import Path

import pytest

_CACHE = Path(tempfile.mkdtemp(prefix="helivs-test-cache-"))
os.environ["HELIVS_CACHE_DIR"] = str(_CACHE)          # before controller.jit reads it
os.environ.pop("NUMBA_CACHE_DIR", None)

import fmu_plant  # noqa: E402

#: the two lock files of one run, shared by its workers (made by the controlling process, which
#: starts the workers after loading this file; removed by it at the end)
_LOCKS_ENV = "HELIVS_TEST_LOCKS"
_CONTROLLER = "PYTEST_XDIST_WORKER" not in os.environ     # this process is no xdist worker
if _CONTROLLER:
    os.environ[_LOCKS_ENV] = tempfile.mkdtemp(prefix="helivs-test-locks-")
#: the worker process that locks: the processes a test starts inherit the environment, and a
#: pytest among them (test_wheel's) must not lock, or it would wait for its own worker's lock
_OWNER_ENV = "HELIVS_TEST_LOCK_PID"
if not _CONTROLLER and _OWNER_ENV not in os.environ:
    os.environ[_OWNER_ENV] = str(os.getpid())
_LOCKING = os.environ.get(_OWNER_ENV) == str(os.getpid())
_lock_files: dict[str, int] = {}


def _lock(name: str, mode: int) -> None:
    """flock this worker's descriptor of lock file ``name`` (one per process, so a new mode
    replaces the old one and a worker never waits for itself); nothing without pytest-xdist,
    nothing in a process a test started."""
    if not _LOCKING:
        return
    fd = _lock_files.get(name)
    if fd is None:
        fd = _lock_files[name] = os.open(os.path.join(os.environ[_LOCKS_ENV], name), os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, mode)


@pytest.fixture(scope="module", autouse=True)
def _realtime_alone(request):
    """Under pytest-xdist: an exclusive lock over a ``realtime`` module, a shared one over any
    other (module docstring). A module waiting for the exclusive lock holds the turnstile, so
    the other worker starts no new module meanwhile and the wait ends with its current one."""
    if request.node.get_closest_marker("realtime") is not None:
        _lock("turnstile", fcntl.LOCK_EX)
        _lock("run", fcntl.LOCK_EX)
        _lock("turnstile", fcntl.LOCK_UN)
    else:
        _lock("turnstile", fcntl.LOCK_SH)
        _lock("turnstile", fcntl.LOCK_UN)
        _lock("run", fcntl.LOCK_SH)
    yield
    _lock("run", fcntl.LOCK_UN)


def pytest_unconfigure(config) -> None:
    if _CONTROLLER:
        shutil.rmtree(os.environ.pop(_LOCKS_ENV), ignore_errors=True)


@pytest.fixture(scope="session", autouse=True)
def _session_cache() -> Path:
    assert os.environ[fmu_plant.build.CACHE_ENV] == str(_CACHE)
    _lock("run", fcntl.LOCK_SH)            # the cold compile is load too: no real-time module meanwhile
    _compile_controller()
    _lock("run", fcntl.LOCK_UN)
    yield _CACHE
    shutil.rmtree(_CACHE, ignore_errors=True)


def _compile_controller() -> None:
    """Compile the controller's kernels and the loop's codec (mavlink_bridge.loopjit) into the
    session cache once, first (about 35 s cold), so that no test's controller or plant process
    spends its first step compiling, whatever the test order."""
    from controller import ControllerConfig, make_controller
    from controller import scenario_camera as sc
    from mavlink_bridge import codec, loopjit
    from run_core.scenario import camera_from_params

    cam = camera_from_params()
    for variant in ("paper", "robust"):
        make_controller(ControllerConfig(variant=variant, theta0=sc.initial_theta(cam))).warm_up()
    for fast in (loopjit.StateReader(codec.StateLimits(), (1, 1)), loopjit.ReplyWriter((1, 1)),
                 loopjit.ReplyReader(codec.SetpointLimits(), (1, 1), (1, 191)),
                 loopjit.StateWriter(fmu_plant.OUTPUT_NAMES)):
        fast.warm_up()


@pytest.fixture(scope="session")
def fmu(_session_cache: Path) -> str:
    """Path of the session's FMU (what every run uses: ``fmu_plant.ensure_fmu()``)."""
    return str(fmu_plant.ensure_fmu())


@pytest.fixture(scope="session")
def fmu3(_session_cache: Path) -> str:
    """Path of the session's FMI 3.0 FMU (``fmu_plant.ensure_fmu(fmi_version=3)``, same cache
    folder as ``fmu``, file Helicopter3.fmu)."""
    return str(fmu_plant.ensure_fmu(fmi_version=3))
