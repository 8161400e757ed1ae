"""The FMU package: API, build, cache, modelDescription, generated docs, validation."""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

import fmu_plant
from fmu_plant import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    PARAMETER_DEFAULTS,
    ensure_fmu,
)


from tests.fmu_plant.helpers import *  # noqa: F403 - reference math and constants


def test_package_api() -> None:
    assert INPUT_NAMES == ("u", "tau_x", "tau_y", "tau_z")
    assert OUTPUT_NAMES == tuple(
        "x y z vx vy vz phi theta psi p q r qw qx qy qz img_u img_v depth visible acc_x acc_y acc_z".split()
    )
    expected_params = (
        "m g Ixx Iyy Izz l1 l2 l3 c1 c2 a_u a_v u0 v0 img_width img_height "
        + " ".join(f"Rc_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
        + " tc_x tc_y tc_z feat_x feat_y feat_z n_features "
        + " ".join(f"feat_{k}_{c}" for k in range(2, 9) for c in "xyz")
        + " x0 y0 z0 vx0 vy0 vz0 phi0 theta0 psi0 p0 q0 r0 h_max"
    ).split()
    assert list(PARAMETER_DEFAULTS) == expected_params
    # Section IV values
    assert (P["m"], P["Ixx"], P["Iyy"], P["Izz"]) == (4.5, 0.17, 0.15, 0.1)
    assert (P["l1"], P["l2"], P["l3"]) == (0.232, 0.735, 0.0567)
    assert (P["a_u"], P["a_v"], P["u0"], P["v0"]) == (871, 882, 382, 280)
    assert (P["feat_x"], P["feat_y"], P["feat_z"]) == (50, -50, -10)
    assert (P["x0"], P["y0"], P["z0"]) == (13, -55, -55)
    assert (P["tc_x"], P["tc_y"], P["tc_z"]) == (0.4, 0, 0.2)
    cq, dq = 0.00445, 0.63
    assert P["c1"] == pytest.approx(1.5 * cq * math.sqrt(M * G), rel=1e-15)
    assert P["c2"] == pytest.approx(cq * (M * G) ** 1.5 + dq - P["c1"] * M * G, rel=1e-12)
    Rc = np.array([[P[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    assert np.abs(Rc.T @ Rc - np.eye(3)).max() < 1e-12
    assert np.linalg.det(Rc) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(Rc, [[-0.7071, 0, 0.7071], [0, -1, 0], [0.7071, 0, 0.7071]], atol=1e-4)
    for name in ("build_fmu", "ensure_fmu", "Plant", "FMUError"):
        assert hasattr(fmu_plant, name)


def test_validate_fmu(fmu: str) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(fmu) == []


def test_fmu_contents_and_model_description(fmu: str) -> None:
    from fmpy import read_model_description

    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", "binaries/linux64/Helicopter.so", "sources/model.c",
            "sources/fmi2_glue.c", "sources/variables_gen.h"} <= names  # fmt: skip
    md = read_model_description(fmu)
    for kind in (md.coSimulation, md.modelExchange):
        assert kind.canGetAndSetFMUstate and kind.canSerializeFMUstate
        assert kind.providesDirectionalDerivative
    v = {x.name: x for x in md.modelVariables}
    assert all(v[n].causality == "input" for n in INPUT_NAMES)
    assert all(v[n].causality == "output" for n in OUTPUT_NAMES)
    assert v["visible"].type == "Boolean"
    for n, start in PARAMETER_DEFAULTS.items():
        assert v[n].causality == "parameter" and v[n].variability == "fixed"
        assert float(v[n].start) == start
    assert len(md.derivatives) == 13 and md.numberOfEventIndicators == 40  # 5 per feature point
    assert [d.variable.derivative.name for d in md.derivatives] == list(fmu_plant.STATE_NAMES)


def test_ensure_fmu_rebuilds_only_when_stale(tmp_path: Path) -> None:
    p = ensure_fmu(tmp_path)
    t0 = p.stat().st_mtime_ns
    assert ensure_fmu(tmp_path) == p and p.stat().st_mtime_ns == t0  # up to date: no rebuild
    os.utime(p, ns=(1_000_000_000, 1_000_000_000))  # pretend the FMU is older than the sources
    assert ensure_fmu(tmp_path) == p and p.stat().st_mtime_ns > 1_000_000_000


def test_ensure_fmu_builds_once_into_the_cache_keyed_by_the_sources(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(fmu_plant.build.CACHE_ENV, str(tmp_path / "cache"))
    p = ensure_fmu()
    assert p.is_relative_to(tmp_path / "cache") and p.parent.name == fmu_plant.build.sources_digest()[:20]
    t0 = p.stat().st_mtime_ns
    assert ensure_fmu() == p and p.stat().st_mtime_ns == t0       # same sources: no rebuild
    assert zipfile.is_zipfile(p)


def test_docs_table_is_current() -> None:
    from fmu_plant.codegen import variables_markdown

    doc = REPO / "docs" / "fmu_variables.md"
    assert doc.read_text() == variables_markdown(), "regenerate: helivs fmu-docs"
