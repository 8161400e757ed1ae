"""Loss of view as a controlled event (run_core.direct.ViewWatch): the controllers hold while the
feature is out of view, the run goes on, and only an episode longer than the scenario's
max_out_of_view_s ends it; time out of view in summary.json and on fig3a."""
from __future__ import annotations

import numpy as np
import pytest

from controller import camera_model as cm
from mavlink_bridge.cosim import run_cosim
from run_core.direct import ViewWatch, run_direct
from run_core.plots import out_of_view_spans
from run_core.scenario import ScenarioError, build_scenario, camera_from_params, read_document, resolve_path

#: Start positions (NED x0, y0 m, at z0 = -55 m, level) whose first pixel is at the image edge.
EDGE_STARTS = {(740, 300): (30.89991863, -48.98182907), (760, 560): (31.91673339, -35.97385983),
               (400, 25): (6.61417323, -67.94655115)}


def edge_scenario(pixel, name="robust", **run):
    doc = read_document(resolve_path(name))
    doc["plant"]["x0"], doc["plant"]["y0"] = EDGE_STARTS[pixel]
    doc["run"].update(run)
    return build_scenario(doc)


def test_the_edge_starts_are_at_the_edge():
    cam = camera_from_params()
    for pixel, (x0, y0) in EDGE_STARTS.items():
        y, _ = cm.project(cam.N(True), cam.feature, np.eye(3), np.array([x0, y0, -55.0]))
        assert np.allclose(y, pixel, atol=1e-6)


def test_view_watch_counts_episodes_and_calls_a_long_one_lost():
    w = ViewWatch(max_s=0.01, period_s=0.002)
    seq = [1, 0, 0, 1, 1, 0, 0, 0, 0, 0, 1]          # episodes of 2 and 5 samples
    reasons = [w.update(k * 0.002, bool(v)) for k, v in enumerate(seq)]
    assert reasons == [None] * len(seq)                # 5 samples = 0.010 s: not longer than 0.01 s
    assert w.episodes == 2 and w.total_s == pytest.approx(0.014) and w.longest_s == pytest.approx(0.010)
    assert w.update(0.022, False) is None and w.update(0.024, False) is None
    r = [w.update(0.026 + 0.002 * k, False) for k in range(5)]
    assert r[:3] == [None] * 3 and r[3].startswith("feature out of view for longer than 0.01 s (since t = 0.022")


def test_out_of_view_spans():
    t = np.arange(8) * 0.5
    assert out_of_view_spans(t, np.array([1, 0, 0, 1, 1, 0, 1, 0])) == [(0.5, 1.5), (2.5, 3.0), (3.5, 4.0)]
    assert out_of_view_spans(t, np.ones(8)) == []


@pytest.mark.parametrize("pixel", list(EDGE_STARTS))
def test_robust_variant_brings_the_feature_back_from_the_edge(tmp_path, pixel):
    s = run_direct(edge_scenario(pixel), tmp_path, plots=False, trajectory=False)
    assert not s["diverged"], s["reason"]
    assert s["final_image_error_px"] < 1.0 and s["time_to_1px_s"] < 55.0
    assert s["max_abs_height_error_m"] < 0.5 and abs(s["final_yaw_rad"]) < np.radians(1.0)
    assert 0.2 < s["time_out_of_view_s"] < 3.0 and s["out_of_view_episodes"] >= 1
    assert s["longest_out_of_view_s"] <= s["time_out_of_view_s"] <= s["max_out_of_view_s"] * s["out_of_view_episodes"]


def test_an_episode_longer_than_allowed_ends_the_run_as_lost(tmp_path):
    s = run_direct(edge_scenario((760, 560), max_out_of_view_s=0.5, duration_s=10.0), tmp_path,
                   plots=False, trajectory=False)
    assert s["diverged"] and s["reason"].startswith("feature out of view for longer than 0.5 s")
    assert s["longest_out_of_view_s"] == pytest.approx(0.502) and s["sim_time_s"] < 10.0


def test_the_plant_node_applies_the_same_rule(tmp_path):
    """Over MAVLink (memory transport, lockstep) the same episodes are counted as in the direct run."""
    sc = edge_scenario((760, 560), duration_s=6.0)
    d = run_direct(sc, tmp_path / "d", plots=False, trajectory=False)
    m = run_cosim(sc, tmp_path / "m", transport="memory", plots=False, trajectory=False)
    assert not m["diverged"], m["reason"]
    assert m["out_of_view_episodes"] == d["out_of_view_episodes"] >= 2
    assert m["time_out_of_view_s"] == pytest.approx(d["time_out_of_view_s"], abs=0.02)


def test_max_out_of_view_is_checked():
    doc = read_document(resolve_path("robust"))
    doc["run"]["max_out_of_view_s"] = 0
    with pytest.raises(ScenarioError, match="run.max_out_of_view_s: must be a finite number > 0"):
        build_scenario(doc)
