"""Campaign files, sampling reproducibility, the CSV store and the report (no co-simulation)."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from campaign.report import wilson, write_report
from campaign.spec import CampaignError, apply_fields, build_campaign, load_campaign
from campaign.store import COLUMNS, StoreError, open_store

REPO = Path(__file__).resolve().parents[2]


def _doc(**extra):
    doc = {"scenario": "paper", "seed": 3, "runs": 50,
           "variant": [{"name": "a", "controller.variant": "paper"}, {"name": "b", "controller": {"variant": "robust"}}],
           "params": {"plant.x0": {"dist": "uniform", "low": 10.0, "high": 16.0},
                      "plant.psi0": {"dist": "normal", "mean": 0.0, "std": 0.1, "low": -0.15, "high": 0.15},
                      "run.period_s": {"dist": "choice", "values": [0.002, 0.004], "weights": [3, 1]},
                      "estimate.seed": {"dist": "randint", "low": 0, "high": 100},
                      "estimator.gamma_scale": {"dist": "loguniform", "low": 0.1, "high": 10.0},
                      "estimate.magnitude": {"dist": "grid", "values": [0.3, 0.5]},
                      "estimate.error": {"dist": "grid", "values": ["random", "uniform_low", "true"]}}}
    doc.update(extra)
    return doc


def test_numbering_grid_and_common_random_numbers():
    spec = build_campaign(_doc())
    assert len(spec.cells) == 6 and spec.runs_per_variant == 300 and spec.total_runs == 600
    assert spec.cells[1] == {"estimate.magnitude": 0.3, "estimate.error": "uniform_low"}   # last varies fastest
    t = spec.task("b", 1 * 50 + 7)
    assert (t.cell, t.replicate, t.run_id) == (1, 7, "b/00057")
    assert t.doc["controller"]["variant"] == "robust" and t.doc["estimate"]["error"] == "uniform_low"
    assert spec.task("a", 57).doc["controller"]["variant"] == "paper"
    # same replicate -> same random draws in every cell and for every variant
    rnd = lambda v: {k: x for k, x in v.items() if k not in ("estimate.magnitude", "estimate.error")}  # noqa: E731
    assert rnd(spec.task("a", 7).values) == rnd(spec.task("b", 57).values) == rnd(spec.task("a", 257).values)
    assert rnd(spec.task("a", 7).values) != rnd(spec.task("a", 8).values)
    tasks = spec.tasks()
    assert len(tasks) == 600 and len({x.run_id for x in tasks}) == 600
    assert {x.replicate for x in tasks[:12]} == {0}          # interleaved: a partial campaign is balanced


def test_reproducible_from_seed_and_index_alone():
    a = build_campaign(_doc())
    # reordered parameters, an extra one, more runs: the existing fields' draws do not change
    d = _doc(runs=80)
    d["params"] = dict(reversed(list(d["params"].items())))
    d["params"]["plant.y0"] = {"dist": "uniform", "low": -60.0, "high": -50.0}
    b = build_campaign(d)
    for i in (0, 13, 49):
        va, vb = a.task("a", i).values, b.task("a", i).values
        assert all(va[k] == vb[k] for k in va)
    c = build_campaign(_doc(seed=4))
    assert a.task("a", 3).values["plant.x0"] != c.task("a", 3).values["plant.x0"]
    assert a.digest() == build_campaign(_doc()).digest() != c.digest()


def test_distributions_respect_their_bounds():
    spec = build_campaign(_doc(runs=400))
    vals = [spec.sample(i) for i in range(400)]
    x0 = np.array([v["plant.x0"] for v in vals])
    psi = np.array([v["plant.psi0"] for v in vals])
    lg = np.array([v["estimator.gamma_scale"] for v in vals])
    per = [v["run.period_s"] for v in vals]
    assert 10 <= x0.min() and x0.max() <= 16 and abs(x0.mean() - 13) < 0.4
    assert psi.min() >= -0.15 and psi.max() <= 0.15 and abs(psi.std() - 0.09) < 0.02
    assert 0.1 <= lg.min() and lg.max() <= 10 and abs(np.log(lg).mean()) < 0.3
    assert 0.65 < per.count(0.002) / 400 < 0.85 and set(per) == {0.002, 0.004}
    assert all(isinstance(v["estimate.seed"], int) and 0 <= v["estimate.seed"] < 100 for v in vals)


@pytest.mark.parametrize("params, msg", [
    ({"plant.x0": {"dist": "gauss", "mean": 0, "std": 1}}, "unknown dist"),
    ({"plant.x0": {"dist": "uniform", "low": 1}}, "missing ['high']"),
    ({"plant.x0": {"dist": "uniform", "low": 2, "high": 1}}, "low < high"),
    ({"plant.x0": 3.0}, "constants in [base]"),
    ({"vehicle.mass": {"dist": "uniform", "low": 1, "high": 2}}, "unknown section"),
    ({"plant.x0": {"dist": "choice", "values": [1, 2], "weights": [1]}}, "weights"),
])
def test_bad_campaigns_are_refused(params, msg):
    with pytest.raises(CampaignError, match=None) as e:
        build_campaign(_doc(params=params))
    assert msg in str(e.value)


def test_unknown_scenario_field_fails_fast():
    spec = build_campaign(_doc(params={"plant.not_a_param": {"dist": "uniform", "low": 0, "high": 1}}))
    with pytest.raises(CampaignError, match="plant.not_a_param: unknown key: not an FMU parameter"):
        spec.validate()
    with pytest.raises(CampaignError, match=r"sead: unknown key \(did you mean seed\?\)"):
        build_campaign(_doc(sead=1))


def test_camera_rotation_fields_keep_a_rotation():
    from fmu_plant import PARAMETER_DEFAULTS
    doc = apply_fields({"plant": {}}, {"camera.pitch_deg": 0.0})
    assert all(math.isclose(doc["plant"][f"Rc_{i}{j}"], PARAMETER_DEFAULTS[f"Rc_{i}{j}"], abs_tol=1e-12)
               for i in (1, 2, 3) for j in (1, 2, 3))
    doc = apply_fields({"plant": {}}, {"camera.roll_deg": 3.0, "camera.pitch_deg": -7.0, "camera.yaw_deg": 11.0})
    rc = np.array([[doc["plant"][f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    assert np.allclose(rc.T @ rc, np.eye(3), atol=1e-12) and math.isclose(np.linalg.det(rc), 1.0)
    assert not np.allclose(rc, np.array([[PARAMETER_DEFAULTS[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)]))
    doc = apply_fields({"targets": {"y_d": [382.0, 280.0]}}, {"targets.y_d[1]": 300.0})
    assert doc["targets"]["y_d"] == [382.0, 300.0]


def test_shipped_campaigns_load_and_build():
    spec = load_campaign("robustness")        # the shipped one, by name (package data)
    assert [v.name for v in spec.variants] == ["paper", "robust"]
    assert spec.cells == [{"estimate.magnitude": 0.3}, {"estimate.magnitude": 0.5}]
    assert spec.runs == 200 and spec.total_runs == 800
    t = spec.task("robust", 250)
    assert t.doc["run"]["duration_s"] == 60.0 and t.doc["estimate"]["error"] == "random"
    assert t.doc["estimate"]["magnitude"] == 0.5 and t.doc["controller"]["variant"] == "robust"
    spec.validate()
    load_campaign("smoke").validate()


def test_wilson_interval():
    lo, hi = wilson(5, 10)
    assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
    lo, hi = wilson(0, 4)
    assert lo == 0.0 and math.isclose(hi, 0.4899, abs_tol=1e-4)
    assert wilson(20, 20)[1] == 1.0 and all(math.isnan(x) for x in wilson(0, 0))


def test_store_round_trip_torn_line_and_no_overwrite(tmp_path):
    cols = list(COLUMNS) + ["plant.x0", "estimate.error"]
    path = tmp_path / "runs.csv"
    store, old = open_store(path, cols, resume=False)
    assert old == []
    recs = [{"run_id": f"a/{i:05d}", "variant": "a", "index": i, "status": "ok", "converged": i % 2 == 0,
             "final_image_error_px": 0.1 * i + 1e-17, "time_to_1px_s": None,
             "reason": 'line one\nline "two", with comma', "plant.x0": 12.5 + i, "estimate.error": "random"}
            for i in range(3)]
    for r in recs:
        store.append(r)
    store.close()
    with open(path, "ab") as f:
        f.write(b"a/00003,a,3,,,ok,fal")                  # a torn last line
    with pytest.raises(StoreError, match="--resume"):
        open_store(path, cols, resume=False)
    with pytest.raises(StoreError, match="columns"):
        open_store(path, cols[:-1], resume=True)
    store, old = open_store(path, cols, resume=True)
    store.close()
    assert not path.read_bytes().endswith(b"fal")
    assert len(old) == 3
    for r, o in zip(recs, old):
        assert o["final_image_error_px"] == r["final_image_error_px"]          # exact float round trip
        assert o["converged"] is r["converged"] and o["time_to_1px_s"] is None and o["index"] == r["index"]
        assert o["reason"] == 'line one | line "two", with comma' and o["plant.x0"] == r["plant.x0"]
    assert len(list(csv.reader(path.open()))) == 4                              # one line per record


def test_report_from_synthetic_results(tmp_path):
    spec = build_campaign({"scenario": "paper", "runs": 30,
                           "variant": [{"name": "paper"}, {"name": "robust"}],
                           "params": {"estimate.magnitude": {"dist": "grid", "values": [0.3, 0.5]},
                                      "plant.x0": {"dist": "uniform", "low": 10, "high": 16},
                                      "estimate.seed": {"dist": "randint", "low": 0, "high": 9}}})
    cols = list(COLUMNS) + [d.field for d in spec.params]
    store, _ = open_store(tmp_path / "runs.csv", cols, resume=False)
    for t in spec.tasks():
        conv = (t.variant == "robust") or t.values["plant.x0"] < 13
        failed = t.index == 3 and t.variant == "paper"
        store.append({"run_id": t.run_id, "variant": t.variant, "index": t.index, "cell": t.cell,
                      "replicate": t.replicate, "status": "failed" if failed else "ok", "converged": conv and not failed,
                      "diverged": not conv, "reason": "raised X: boom" if failed else ("completed" if conv else "feature lost"),
                      "final_image_error_px": 0.01 if conv else 50.0, "time_to_1px_s": 20.0 + t.replicate if conv else None,
                      "task_wall_s": 1.0, **t.values})
    store.close()
    md = write_report(tmp_path, spec).read_text()
    for png in ("convergence.png", "time_to_1px.png", "final_error.png", "convergence_vs_plant_x0.png"):
        assert (tmp_path / png).stat().st_size > 5000 and f"({png})" in md
    assert not (tmp_path / "convergence_vs_estimate_seed.png").exists()      # randint seeds: not plotted
    assert "| robust | estimate.magnitude = 0.5 | 30 | 0 | 0 | 30 | 100.0 % | 88.6 % - 100.0 %" in md
    assert "120 of 120 runs recorded" in md and "Failed runs (1" in md and "only paper" in md


def test_simulate_runs_the_given_fmu_without_figures(tmp_path):
    import fmu_plant
    from campaign.runner import _simulate
    from run_core.scenario import load_scenario

    fmu = fmu_plant.ensure_fmu(tmp_path / "fmu")
    scenario = load_scenario("paper", duration_s=0.1)
    s = _simulate(scenario, tmp_path / "lean", "direct", str(fmu))
    assert s["steps"] == 50 and (tmp_path / "lean" / "summary.json").exists()
    assert not list((tmp_path / "lean").glob("trajectory.*")) and not list((tmp_path / "lean").glob("*.png"))
    _simulate(scenario, tmp_path / "kept", "direct", str(fmu), keep=True)
    assert (tmp_path / "kept" / "trajectory.csv").exists()
    with pytest.raises(Exception):
        _simulate(scenario, tmp_path / "bad", "direct", str(tmp_path / "missing.fmu"))
