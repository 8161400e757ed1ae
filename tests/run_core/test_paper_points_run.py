"""The paper's law on several points end to end (scenario "paper-points", issue 18)."""
from __future__ import annotations

import numpy as np
import pytest

from run_core.direct import run_direct
from run_core.scenario import ScenarioError, build_scenario, load_scenario, read_document, resolve_path


def test_one_point_is_refused_by_the_scenario_schema():
    d = read_document(resolve_path("paper-points"))
    d["plant"]["n_features"] = 1
    with pytest.raises(ScenarioError, match="paper-points needs at least 2 feature points"):
        build_scenario(d, "paper-points.toml")


def test_the_scenario_builds_the_stacked_estimate_of_its_four_points():
    sc = load_scenario("paper-points")
    cfg = sc.controller_cfg
    assert cfg.variant == "paper-points" and cfg.theta0.size == 27 * 4 + 11
    assert cfg.targets.points_d.shape == (4, 2)
    part = load_scenario("partitioned").controller_cfg
    np.testing.assert_array_equal(cfg.targets.points_d, part.targets.points_d)
    # N-hat and point 1's products: the partitioned scenario's estimate (seed 1)
    np.testing.assert_array_equal(np.r_[cfg.theta0[:27], cfg.theta0[-11:]], part.theta0)


def test_with_the_true_estimate_it_reaches_the_goal_known_only_by_its_image(tmp_path):
    """True camera estimate, 60 s: measured 0.070 px RMS at 60 s, below 1 px from 39.9 s,
    pose error 6 mm, 1.2e-5 rad (docs/controller.md). Asserted with margins."""
    sc = load_scenario("paper-points", overrides={"estimate": {"error": "true"}})
    s = run_direct(sc, tmp_path, plots=False, trajectory=False)
    assert s["reason"] == "completed" and not s["diverged"]
    assert s["final_image_error_px"] < 0.2 and s["time_to_1px_s"] < 45.0
    err = s["final_pose_error"]
    assert np.max(np.abs(err["position_m"])) < 0.02 and abs(err["yaw_rad"]) < 1e-4
    assert s["n_points"] == 4


def test_over_mavlink_the_run_matches_direct(tmp_path):
    """UDP lockstep, controller in its own process (the node's step_points path): the run
    equals the direct one up to the float32 of the IMAGE_FEATURES fields."""
    from mavlink_bridge.cosim import run_cosim

    sc = load_scenario("paper-points", duration_s=4.0)
    a = run_direct(sc, tmp_path / "direct", plots=False)
    b = run_cosim(sc, tmp_path / "udp", transport="udp")
    assert b["reason"] == "completed" and b["controller_exit_code"] == 0 and b["n_points"] == 4
    pa, pb = np.load(tmp_path / "direct" / "points.npy"), np.load(tmp_path / "udp" / "points.npy")
    assert pa.shape == pb.shape and np.max(np.abs(pa - pb)) < 1e-2        # px
    assert abs(a["final_image_error_px"] - b["final_image_error_px"]) < 1e-2
