"""The linear predictions of stability/ against the nonlinear FMU co-simulation
(run_core.direct.run_direct), from the hover equilibrium plus a small perturbation (~8.6 px).

* the slowest mode decays at the predicted rate: tolerance 5 % of the rate + 0.002 1/s, its
  frequency within 1 %, and the whole pixel trajectory within 2 % of the initial error of the
  linear sampled loop's;
* input delays of 0.7x / 1.5x the predicted margin converge / do not;
* K1 at 0.9x / 1.1x its predicted gain margin converges / does not;
* the paper reading's (docs/model.md) configurations in the nonlinear loop: K1 x 1.15 keeps oscillating (decays at
  the predicted ~0.003 1/s), estimates +30 % diverge, -30 % converge.

Each run is 30 s of simulated time (~3 s of wall time).
"""
import pytest

import stability as st
from run_core.scenario import load_scenario

DURATION = 30.0


@pytest.fixture(scope="module")
def rep():
    return st.analyse(load_scenario("paper-true"), "true", verify_delay=False,
                      paper_notes=False, periods=None)


@pytest.mark.parametrize("k1", [1.0, 1.15])
def test_perturbation_decays_at_the_predicted_slowest_rate(rep, k1):
    run = st.nonlinear_run(rep, DURATION, k1_scale=k1)
    assert not run["summary"]["diverged"]
    md = st.modal_decay(rep, run)
    pred, meas = md["predicted_rate_1_s"], md["measured_rate_1_s"]
    assert abs(meas - pred) <= 0.05 * abs(pred) + 0.002, md
    assert md["measured_frequency_rad_s"] == pytest.approx(md["predicted_frequency_rad_s"],
                                                           rel=0.01)
    assert md["linear_vs_nonlinear_px"] < 0.02 * md["initial_image_error_px"], md
    if k1 == 1.0:
        assert pred == pytest.approx(-0.0903, abs=5e-4)
    else:                       # the paper reading (docs/model.md) "K1 x 1.15 oscillated": it barely decays
        assert -0.006 < meas < 0.0 and -0.006 < pred < 0.0


@pytest.mark.parametrize("factor, expected", [(0.7, "converges"), (1.5, "diverges")])
def test_input_delay_below_and_above_the_margin(rep, factor, expected):
    h = rep.scenario.period_s
    n = round(factor * rep.delay["sampled_s"] / h)
    run = st.nonlinear_run(rep, DURATION, delay_s=n * h)
    assert run["delay_s"] == pytest.approx(n * h)
    c = st.convergence(run)
    assert c["verdict"] == expected, c


@pytest.mark.parametrize("factor, expected", [(0.9, "converges"), (1.1, "diverges")])
def test_k1_below_and_above_the_gain_margin(rep, factor, expected):
    km = rep.k1["sampled"]["upper"]
    run = st.nonlinear_run(rep, DURATION, k1_scale=factor * km)
    c = st.convergence(run)
    assert c["verdict"] == expected, c


@pytest.mark.parametrize("estimate, expected", [(1.3, "diverges"), (0.7, "converges")])
def test_paper_notes_estimates_in_the_nonlinear_loop(rep, estimate, expected):
    """the paper reading (docs/model.md): estimates uniformly 30 % high diverged, 30 % low converged (theta-hat
    frozen here, as in the linear analysis)."""
    lin = st.linearize_controller(rep.scenario, rep.equilibrium, estimate)
    mo = st.modes(st.closed_loop(rep.plant_sampled, lin.discrete))[0]
    assert st.verdict(mo) == expected
    run = st.nonlinear_run(rep, DURATION, estimate=estimate)
    assert st.convergence(run)["verdict"] == expected
