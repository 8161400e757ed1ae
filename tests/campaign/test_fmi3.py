"""A campaign on the FMI 3.0 FMU: the client ships it to the Dask workers, which run it."""
from __future__ import annotations

import pytest

pytest.importorskip("distributed")

from campaign import runner  # noqa: E402
from campaign.runner import run_campaign, run_one  # noqa: E402
from campaign.spec import build_campaign  # noqa: E402
from campaign.store import read_runs  # noqa: E402
from fmu_plant import fmi_version_of  # noqa: E402

TIMING = {"run_wall_s", "task_wall_s", "task_cpu_s", "worker", "reason"}


def run_and_tell_fmi_version(task, fmu_path):
    """run_one, with the FMI version of the FMU the worker really used appended to the reason."""
    rec = run_one(task, fmu_path)
    rec["reason"] = f"{rec['reason']} [FMI {fmi_version_of(fmu_path or runner._WORKER_FMU)}]"
    return rec


def test_dask_worker_runs_the_shipped_fmi3_fmu(tmp_path, fmu: str, fmu3: str) -> None:
    spec = build_campaign({
        "name": "fmi3", "scenario": "paper", "seed": 3, "runs": 2,
        "base": {"run.duration_s": 0.5},
        "variant": [{"name": "paper", "controller.variant": "paper"}],
        "params": {"plant.x0": {"dist": "uniform", "low": 11.0, "high": 15.0}},
    })
    par = run_campaign(spec, tmp_path / "dask3", workers=1, fmu_path=fmu3, progress=False, report=False,
                       fn=run_and_tell_fmi_version)
    ser = run_campaign(spec, tmp_path / "serial2", workers=0, fmu_path=fmu, progress=False, report=False,
                       fn=run_and_tell_fmi_version)
    assert par.recorded == ser.recorded == 2 and par.failed == ser.failed == 0
    _, a, _ = read_runs(tmp_path / "dask3" / "runs.csv")
    _, b, _ = read_runs(tmp_path / "serial2" / "runs.csv")
    assert {r["reason"] for r in a} == {"completed [FMI 3]"}
    assert {r["reason"] for r in b} == {"completed [FMI 2]"}
    strip = lambda r: {k: v for k, v in r.items() if k not in TIMING}  # noqa: E731
    assert sorted(map(str, map(strip, a))) == sorted(map(str, map(strip, b)))
