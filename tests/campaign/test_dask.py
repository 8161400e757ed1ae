"""Campaigns on a real 2-worker Dask LocalCluster: same results as serial, failures recorded."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from campaign.runner import run_campaign, run_one  # noqa: E402
from campaign.spec import build_campaign  # noqa: E402
from campaign.store import read_runs  # noqa: E402

TIMING = {"run_wall_s", "task_wall_s", "task_cpu_s", "worker"}


def _tiny(**extra) -> dict:
    doc = {
        "name": "tiny", "scenario": "paper", "seed": 11, "runs": 3,
        "base": {"run.duration_s": 1.0, "estimate.error": "random_uniform", "estimate.magnitude": 0.3},
        "variant": [{"name": "paper", "controller.variant": "paper"},
                    {"name": "robust", "controller.variant": "robust"}],
        "params": {"estimate.seed": {"dist": "randint", "low": 0, "high": 10**6},
                   "plant.x0": {"dist": "uniform", "low": 11.0, "high": 15.0},
                   "run.input_delay_s": {"dist": "choice", "values": [0.0, 0.004]},
                   "camera.pitch_deg": {"dist": "normal", "mean": 0.0, "std": 2.0, "low": -4.0, "high": 4.0}},
    }
    doc.update(extra)
    return doc


def _strip(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in TIMING}


def test_local_cluster_of_two_equals_serial(tmp_path):
    spec = build_campaign(_tiny())
    par = run_campaign(spec, tmp_path / "dask", workers=2, progress=False, report=False)
    ser = run_campaign(spec, tmp_path / "serial", workers=0, progress=False, report=False)
    assert par.recorded == ser.recorded == spec.total_runs == 6
    _, a, dups_a = read_runs(tmp_path / "dask" / "runs.csv")
    _, b, dups_b = read_runs(tmp_path / "serial" / "runs.csv")
    assert dups_a == dups_b == 0
    assert len({r["worker"] for r in a}) == 2, "both workers should have run something"
    assert {r["worker"] for r in b} == {f"{os.uname().nodename}:{os.getpid()}"}
    by_id = {r["run_id"]: _strip(r) for r in b}
    assert sorted(by_id) == sorted(r["run_id"] for r in a)
    for r in a:
        assert _strip(r) == by_id[r["run_id"]], r["run_id"]
    assert all(r["status"] == "ok" and r["steps"] >= 1 for r in a)
    # the sampled values really were applied: different x0 -> different trajectories
    assert len({r["final_image_error_px"] for r in a}) == 6


def test_run_that_raises_is_recorded_as_failed(tmp_path):
    # Rc_11 = 5 is not a rotation: the FMU refuses to initialise, run_direct raises FMUError.
    spec = build_campaign(_tiny(runs=2, variant=[{"name": "paper"}],
                                params={"plant.Rc_11": {"dist": "grid", "values": [-0.7071067812, 5.0]}}))
    out = run_campaign(spec, tmp_path / "c", workers=2, progress=False)
    _, recs, _ = read_runs(tmp_path / "c" / "runs.csv")
    assert out.recorded == len(recs) == 4 and out.failed == 2
    for r in recs:
        if r["plant.Rc_11"] == 5.0:
            assert r["status"] == "failed" and not r["converged"]
            assert "FMUError" in r["reason"] and "orthonormal" in r["reason"]
            assert "run_direct" in r["error"]
        else:
            assert r["status"] == "ok" and r["reason"] == "completed"
    assert "Failed runs (2" in (tmp_path / "c" / "report.md").read_text()


# --- worker deaths -----------------------------------------------------------------------------

def die_once_then_run(task, fmu_path):
    """Kill the worker process the first time each task runs; run normally on the retry."""
    marker = Path(os.environ["CAMPAIGN_TEST_MARKERS"]) / task.run_id.replace("/", "-")
    if task.index == 0:                      # a task that always kills its worker
        marker.touch()
        os._exit(3)
    if not marker.exists():
        marker.touch()
        os._exit(3)
    return run_one(task, fmu_path)


def test_worker_deaths_are_retried_or_recorded(tmp_path, monkeypatch):
    markers = tmp_path / "markers"
    markers.mkdir()
    monkeypatch.setenv("CAMPAIGN_TEST_MARKERS", str(markers))   # inherited by the worker processes
    spec = build_campaign(_tiny(runs=3, retries=1, variant=[{"name": "paper"}]))
    out = run_campaign(spec, tmp_path / "c", workers=2, progress=False, report=False, fn=die_once_then_run)
    _, recs, _ = read_runs(tmp_path / "c" / "runs.csv")
    by = {r["index"]: r for r in recs}
    assert sorted(by) == [0, 1, 2] and out.recorded == 3
    # index 0 kills every worker it lands on: tried 1 + retries times, then recorded as failed
    assert by[0]["status"] == "failed" and "worker failure on all 2 attempt(s)" in by[0]["reason"]
    assert by[0]["attempts"] == 2
    for i in (1, 2):        # died once, retried on a fresh worker, same result as a clean run
        assert by[i]["status"] == "ok" and by[i]["attempts"] == 2
        clean = run_one(spec.task("paper", i))
        clean["attempts"] = 2
        assert _strip(by[i]) == _strip(clean)
