"""stability.points: the several-point loop linearised as a whole, against the nonlinear FMU loop."""
from __future__ import annotations

import numpy as np
import pytest

from run_core.scenario import load_scenario
from stability.common import StabilityError
from stability.points import STATE_LABELS, analyse_points


def test_the_partitioned_loop_is_stable_and_its_slowest_mode_is_what_the_fmu_loop_does():
    """Scenario partitioned (4 points, +-30 % estimate): the sampled loop linearised at the goal
    is stable, and the nonlinear loop started on its slowest mode decays at that mode's rate."""
    r = analyse_points(load_scenario("partitioned"), settle_s=120.0, check_s=30.0)
    A = r["sys"].A
    assert A.shape == (len(STATE_LABELS),) * 2 == (29, 29)
    assert r["stable"] and np.max(np.abs(np.linalg.eigvals(A))) < 1.0
    assert r["equilibrium"]["image_error_rms_px"] < 1e-3            # at the goal
    np.testing.assert_allclose(r["equilibrium"]["position_ned_m"], [16.0, -52.0, -50.0], atol=1e-3)
    c = r["cross_check"]
    assert c["agrees"], c
    assert -0.5 < r["slowest"].real < -0.02                          # the image loops' time scale


def test_single_point_scenarios_are_refused():
    with pytest.raises(StabilityError, match="partitioned"):
        analyse_points(load_scenario("robust"), settle_s=1.0)
