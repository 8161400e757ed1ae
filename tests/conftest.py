"""Shared fixtures. The FMUs (FMI 2.0 and 3.0) are built once per test session, and the
controller's kernels compiled once, into a cache folder of the session (``HELIVS_CACHE_DIR``,
set here before any test module imports the project, and inherited by every process the tests
start), so the suite never depends on, or writes to, the user's cache or the current directory."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_CACHE = Path(tempfile.mkdtemp(prefix="helivs-test-cache-"))
os.environ["HELIVS_CACHE_DIR"] = str(_CACHE)          # before controller.jit reads it
os.environ.pop("NUMBA_CACHE_DIR", None)

import fmu_plant  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _session_cache() -> Path:
    assert os.environ[fmu_plant.build.CACHE_ENV] == str(_CACHE)
    _compile_controller()
    yield _CACHE
    shutil.rmtree(_CACHE, ignore_errors=True)


def _compile_controller() -> None:
    """Compile the controller's kernels into the session cache once, first (about 30 s cold), so
    that no test's controller process spends its first step compiling, whatever the test order."""
    from controller import ControllerConfig, make_controller
    from controller import scenario_camera as sc
    from run_core.scenario import camera_from_params

    cam = camera_from_params()
    for variant in ("paper", "robust"):
        make_controller(ControllerConfig(variant=variant, theta0=sc.initial_theta(cam))).warm_up()


@pytest.fixture(scope="session")
def fmu(_session_cache: Path) -> str:
    """Path of the session's FMU (what every run uses: ``fmu_plant.ensure_fmu()``)."""
    return str(fmu_plant.ensure_fmu())


@pytest.fixture(scope="session")
def fmu3(_session_cache: Path) -> str:
    """Path of the session's FMI 3.0 FMU (``fmu_plant.ensure_fmu(fmi_version=3)``, same cache
    folder as ``fmu``, file Helicopter3.fmu)."""
    return str(fmu_plant.ensure_fmu(fmi_version=3))
