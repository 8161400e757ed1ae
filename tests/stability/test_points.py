"""stability.points: the several-point loop linearised as a whole, against the nonlinear FMU loop."""
from __future__ import annotations

import numpy as np
import pytest

from run_core.scenario import load_scenario
from stability.common import StabilityError
from stability.points import analyse_points
from stability.points_loop import STATE_LABELS


@pytest.fixture(scope="module")
def partitioned():
    """The analysis of scenario partitioned, with its margins and their nonlinear checks."""
    return analyse_points(load_scenario("partitioned"), settle_s=120.0, check_s=30.0, delay_check_s=30.0)


def test_the_partitioned_loop_is_stable_and_its_slowest_mode_is_what_the_fmu_loop_does(partitioned):
    """Scenario partitioned (4 points, +-30 % estimate): the sampled loop linearised at the goal
    is stable, and the nonlinear loop started on its slowest mode decays at that mode's rate."""
    r = partitioned
    A = r["sys"].A
    assert A.shape == (len(STATE_LABELS),) * 2 == (29, 29)
    assert r["stable"] and np.max(np.abs(np.linalg.eigvals(A))) < 1.0
    assert r["equilibrium"]["image_error_rms_px"] < 1e-3            # at the goal
    np.testing.assert_allclose(r["equilibrium"]["position_ned_m"], [16.0, -52.0, -50.0], atol=1e-3)
    c = r["cross_check"]
    assert c["agrees"], c
    assert -0.5 < r["slowest"].real < -0.02                          # the image loops' time scale


def test_the_partitioned_loop_broken_at_the_plant_input_has_the_margins_the_fmu_loop_shows(partitioned):
    """Plant and controller linearised apart compose to the whole loop's A; the delay margin of
    the eigen-loci is the one of the exact delayed loop (to the period); the nonlinear loop with
    8 periods less delay decays and with 8 more grows, each at the predicted rate."""
    r = partitioned
    m = r["margins"]
    assert m["split_error"] < 1e-7 * np.max(np.abs(r["sys"].A))
    d, h = m["delay"], 0.002
    assert d["whole_periods"] * h <= d["eigen_loci_s"] < (d["whole_periods"] + 1) * h
    assert 0.25 < d["delay_margin_s"] < 0.40                          # measured 0.318 s
    g = m["gain"]
    assert 0.1 < g["lower"] < 0.5 and 1.5 < g["upper"] < 5.0           # measured x0.209 .. x2.80
    runs = m["delay_check"]["runs"]
    assert runs[0]["measured_rate_1_s"] < 0 < runs[1]["measured_rate_1_s"]
    assert m["delay_check"]["agrees"], m["delay_check"]
    assert 0.3 < m["mimo"]["disk_margin_multiloop"] < 1.0              # measured 0.571


def test_single_point_scenarios_are_refused():
    with pytest.raises(StabilityError, match="partitioned"):
        analyse_points(load_scenario("robust"), settle_s=1.0)
