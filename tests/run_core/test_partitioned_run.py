"""Several feature points end to end in the direct loop (scenario "partitioned", issue 18)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from run_core.direct import run_direct
from run_core.scenario import ScenarioError, build_scenario, load_scenario, read_document, resolve_path


def doc(**changes):
    d = read_document(resolve_path("partitioned"))
    for section, values in changes.items():
        d.setdefault(section, {}).update(values)
    return d


def test_the_goal_image_is_the_points_seen_from_the_goal():
    sc = load_scenario("partitioned")
    pts = sc.targets.points_d
    assert pts.shape == (4, 2) and sc.goal == (16.0, -52.0, -50.0, 0.1)
    np.testing.assert_allclose(sc.targets.y_d, pts.mean(axis=0))
    assert sc.controller_cfg.targets.z_bar == -55.0          # the start; the image moves it


@pytest.mark.parametrize("changes, message", [
    ({"plant": {"n_features": 1}}, "at least 2 feature points"),
    ({"controller": {"variant": "robust"}}, "only the several-point variants"),
    ({"targets": {"goal": [16.0, -52.0, -50.0, 2.5]}}, "not in the image from the goal"),
])
def test_bad_partitioned_scenarios_are_refused_with_the_reason(changes, message):
    d = doc(**changes)
    with pytest.raises(ScenarioError, match=message):
        build_scenario(d, "partitioned.toml")


def test_no_goal_is_refused():
    d = doc()
    del d["targets"]["goal"]
    with pytest.raises(ScenarioError, match="needs the goal pose"):
        build_scenario(d, "partitioned.toml")


def test_partitioned_converges_to_the_goal_known_only_by_its_image(tmp_path):
    """From the paper's start, a +-30 % (random) camera estimate: the four points' RMS error
    falls below 1 px (it starts at 100 px), yaw and height follow the image to the goal."""
    s = run_direct(load_scenario("partitioned", duration_s=36.0), tmp_path, plots=True)
    assert s["reason"] == "completed" and not s["diverged"]
    assert s["final_image_error_px"] < 1.0 and s["time_to_1px_s"] < 36.0
    err = s["final_pose_error"]
    assert np.max(np.abs(err["position_m"])) < 0.1 and abs(err["yaw_rad"]) < 1e-3
    pts = np.load(tmp_path / "points.npy")
    assert pts.shape == (36 * 50 + 1, 4, 2)
    first_rms = np.sqrt(np.mean(np.sum((pts[0] - s["desired_points_px"]) ** 2, axis=1)))
    assert first_rms > 90.0
    assert (tmp_path / "fig_points_image.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["n_points"] == 4


def test_over_mavlink_the_points_travel_in_image_features_and_the_run_matches_direct(tmp_path):
    """UDP lockstep, controller in its own process: IMAGE_FEATURES carries the four points
    (count 4, visible bits 0..3); the run equals the direct one up to the float32 of the fields."""
    from mavlink_bridge.cosim import run_cosim

    sc = load_scenario("partitioned", duration_s=4.0)
    a = run_direct(sc, tmp_path / "direct", plots=False)
    b = run_cosim(sc, tmp_path / "udp", transport="udp")
    assert b["reason"] == "completed" and b["controller_exit_code"] == 0 and b["rejected_messages"] == 0
    assert b["n_points"] == 4
    pa, pb = np.load(tmp_path / "direct" / "points.npy"), np.load(tmp_path / "udp" / "points.npy")
    assert pa.shape == pb.shape == (4 * 50 + 1, 4, 2)
    assert np.max(np.abs(pa - pb)) < 1e-3                     # px
    assert abs(a["final_image_error_px"] - b["final_image_error_px"]) < 1e-3
    assert a["final_image_error_px"] < 0.9 * float(np.sqrt(np.mean(np.sum(
        (pa[0] - a["desired_points_px"]) ** 2, axis=1))))   # it is servoing


def test_the_calibrated_baseline_is_refused_over_mavlink(tmp_path):
    """It needs every point's true depth, which IMAGE_FEATURES does not carry."""
    from mavlink_bridge.cosim import run_cosim

    sc = build_scenario(doc(controller={"variant": "ibvs-calibrated-points"}, run={"duration_s": 1.0}))
    with pytest.raises(ScenarioError, match="true depth"):
        run_cosim(sc, tmp_path, transport="memory")


def test_the_calibrated_baseline_converges_faster_and_closer(tmp_path):
    """ibvs-calibrated-points (stacked interaction matrix, true camera and depths) on the same
    scenario: below 1 px sooner than the uncalibrated partitioned law (28.2 s; 23.5 s here), 0.33 px
    at 30 s (0.0013 px and 2e-6 m at 60 s)."""
    d = doc(controller={"variant": "ibvs-calibrated-points"}, run={"duration_s": 30.0})
    sc = build_scenario(d, "partitioned.toml")
    assert sc.controller_cfg.true_camera is not None
    s = run_direct(sc, tmp_path, plots=False)
    assert s["reason"] == "completed"
    assert s["final_image_error_px"] < 0.6 and s["time_to_1px_s"] < 26.0
    assert np.max(np.abs(s["final_pose_error"]["position_m"])) < 0.05


def test_two_points_fix_yaw_and_height_too(tmp_path):
    """n = 2 (the similarity exactly determined), the scenario's +-30 % estimate: below 1 px for
    good from 41.2 s (0.25 px and 15 mm at 60 s)."""
    sc = load_scenario("partitioned", overrides={"plant": {"n_features": 2}}, duration_s=50.0)
    assert sc.targets.points_d.shape == (2, 2)
    s = run_direct(sc, tmp_path, plots=False)
    assert s["final_image_error_px"] < 1.0 and s["time_to_1px_s"] < 50.0 and s["n_points"] == 2
    assert np.max(np.abs(s["final_pose_error"]["position_m"])) < 0.1
    assert abs(s["final_pose_error"]["yaw_rad"]) < 1e-3
