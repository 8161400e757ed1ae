"""The stability analysis on the FMI 3.0 FMU (fmi3GetDirectionalDerivative of its Model Exchange
interface) equals the analysis on the FMI 2.0 FMU: same equilibrium, same linearisation to the
last bit, same report (``helivs stability --fmi 3``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import stability as st
from helivs import cli
from run_core.scenario import load_scenario


def test_equilibrium_and_plant_linearisation_identical(fmu: str, fmu3: str) -> None:
    sc = load_scenario("paper-true")
    eq2, eq3 = st.find_equilibrium(sc, fmu), st.find_equilibrium(sc, fmu3)
    assert eq2.x13.tobytes() == eq3.x13.tobytes() and eq2.u.tobytes() == eq3.u.tobytes()
    P2, P13_2 = st.linearize_plant(sc, eq2, fmu, full=True)
    P3, P13_3 = st.linearize_plant(sc, eq3, fmu3, full=True)
    for a, b in ((P2, P3), (P13_2, P13_3)):
        for m in ("A", "B", "C", "D"):
            assert getattr(a, m).tobytes() == getattr(b, m).tobytes(), m
    assert np.abs(P3.A).max() > 1.0 and np.count_nonzero(P3.B) >= 4   # a real linearisation
    with st.FMUModel(sc.plant_params, fmu3) as m:
        assert m._plant.fmi_version == 3 and m._plant.interface == "me"


def _stability(tmp_path: Path, fmi: int) -> tuple[int, dict, Path]:
    js, runs = tmp_path / f"s{fmi}.json", tmp_path / f"runs{fmi}"
    rc = cli.main(["stability", "paper-true", "--fmi", str(fmi), "--no-verify-delay", "--json", str(js),
                   "--cross-check-duration", "6", "--runs-dir", str(runs)])  # fmt: skip
    return rc, json.loads(js.read_text()), runs


def _strip_wall(x):
    if isinstance(x, dict):
        return {k: _strip_wall(v) for k, v in x.items() if k not in ("timings_s", "wall_time_s", "fmi_version")}
    if isinstance(x, list):
        return [_strip_wall(v) for v in x]
    return x


def test_cli_fmi3_report_equals_fmi2(tmp_path: Path, fmu: str, fmu3: str) -> None:
    """Linear analysis and the (short) nonlinear cross-checks: every number the same; the
    cross-check runs flew the FMU that was linearised."""
    rc2, d2, runs2 = _stability(tmp_path, 2)
    rc3, d3, runs3 = _stability(tmp_path, 3)
    assert rc2 == rc3
    assert (d2["fmi_version"], d3["fmi_version"]) == (2, 3)
    assert d3["stable"] is True and len(d3["eigenvalues"]) == 14
    assert _strip_wall(d2) == _strip_wall(d3)
    assert d3["cross_check"]["decay"] and d3["cross_check"]["delay"]   # the cross-checks ran
    for runs, v in ((runs2, 2), (runs3, 3)):
        summaries = sorted(runs.glob("*/summary.json"))
        assert len(summaries) >= 3
        assert {json.loads(p.read_text())["fmi_version"] for p in summaries} == {v}
    for p in sorted(runs2.glob("*/trajectory.csv")):
        assert p.read_bytes() == (runs3 / p.parent.name / p.name).read_bytes(), p.parent.name
