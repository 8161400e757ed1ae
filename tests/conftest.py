"""Shared fixtures. The FMUs (FMI 2.0 and 3.0) are built once per test session, into a cache
folder of the session (``HELIVS_CACHE_DIR``, inherited by every process the tests start), so the
suite never depends on, or writes to, the user's cache or the current directory."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

import fmu_plant


@pytest.fixture(scope="session", autouse=True)
def _session_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = tmp_path_factory.mktemp("helivs-cache")
    os.environ[fmu_plant.build.CACHE_ENV] = str(cache)
    return cache


@pytest.fixture(scope="session")
def fmu(_session_cache: Path) -> str:
    """Path of the session's FMU (what every run uses: ``fmu_plant.ensure_fmu()``)."""
    return str(fmu_plant.ensure_fmu())


@pytest.fixture(scope="session")
def fmu3(_session_cache: Path) -> str:
    """Path of the session's FMI 3.0 FMU (``fmu_plant.ensure_fmu(fmi_version=3)``, same cache
    folder as ``fmu``, file Helicopter3.fmu)."""
    return str(fmu_plant.ensure_fmu(fmi_version=3))
