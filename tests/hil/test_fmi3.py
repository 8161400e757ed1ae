"""``helivs hil --fmi 3``: the rehearsal drives the FMI 3.0 FMU (a short, fast rehearsal)."""
from __future__ import annotations

import json

import pytest

from hil import config, rehearsal
from run_core.scenario import load_scenario

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)


def test_rehearsal_on_the_fmi3_fmu(tmp_path, fmu3: str) -> None:
    sc = load_scenario("hil", duration_s=1.0)
    cfg = config.HilConfig(speed=4.0, delay_margin_s=None, fmu_path=fmu3)
    r = rehearsal.run_hil(sc, tmp_path, cfg)
    assert r["result"]["reason"] == "completed" and not r["result"]["diverged"]
    assert json.loads((tmp_path / "summary.json").read_text())["fmi_version"] == 3
