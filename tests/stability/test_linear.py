"""Linearised stability analysis (stability/): equilibrium, plant and controller
linearisations, closed loop, margins, delay and K1 margins, the paper reading (docs/model.md) configurations, CLI.

Tolerances are stated next to each assertion; every test compares two independent routes
(FMU directional derivatives vs hand-derived Jacobian vs sympy, eigen-loci vs Pade vs the exact
delayed discrete loop, our margins vs python-control's), so a wrong sign or factor fails.
"""
import json
import math

import control
import numpy as np
import pytest

import stability as st
from helivs import cli
from run_core.scenario import load_scenario


@pytest.fixture(scope="module")
def rep():
    """The paper scenario with the TRUE parameters (the paper reading's (docs/model.md) reference case)."""
    return st.analyse(load_scenario("paper-true"), "true", verify_delay=False, periods=None)


def test_equilibrium_residuals_and_values(rep):
    eq = rep.equilibrium
    r = eq.residuals
    assert r["max_abs_state_derivative"] < 1e-12          # f(x*, u*) = 0 (all 13 states)
    assert r["pixel_error_px"] < 1e-9                      # feature at y_d
    assert r["closed_form_vs_newton_m"] < 1e-9             # pinhole closed form = FMU Newton
    # the controller, given the equilibrium measurement, commands exactly the trim
    assert r["controller_ddu"] < 1e-9 and r["controller_tau_minus_trim_N"] < 1e-9
    assert r["controller_u_minus_trim_N"] < 1e-12
    # the paper reading (docs/model.md): about (4.80, -50.00, -55.00), hover thrust 44.145 N, level, yaw 0
    assert np.allclose(eq.position, [4.80, -50.00, -55.00], atol=5e-3)
    assert eq.u[0] == pytest.approx(4.5 * 9.81, abs=1e-12)
    assert np.allclose(eq.euler, 0.0, atol=1e-14)
    assert np.allclose(eq.pixel, [382.0, 280.0], atol=1e-9)
    assert eq.depth == pytest.approx(63.36, abs=0.01)


def test_equilibrium_holds_in_the_fmu(rep):
    """2 s of co-simulation from the equilibrium with the trim inputs: no drift."""
    from fmu_plant import Plant, ensure_fmu
    eq = rep.equilibrium
    pp = dict(rep.scenario.plant_params, x0=eq.x13[0], y0=eq.x13[1], z0=eq.x13[2])
    with Plant(ensure_fmu(), pp) as p:
        p.set_inputs(*eq.u)
        for _ in range(1000):
            p.do_step(0.002)
        y = p.outputs()
    assert abs(y["x"] - eq.x13[0]) + abs(y["y"] - eq.x13[1]) + abs(y["z"] - eq.x13[2]) < 1e-9
    assert math.hypot(y["img_u"] - 382.0, y["img_v"] - 280.0) < 1e-8


def test_fmu_linearisation_matches_analytic_jacobian(rep):
    """FMU directional derivatives (reduced by the chart) vs the hand-derived eqs. 1-5."""
    P, Pa = rep.plant, rep.plant_analytic
    assert P.state_labels == list(st.PLANT_STATES)
    assert P.input_labels == list(st.PLANT_INPUTS) and P.output_labels == list(st.MEAS_NAMES)
    c = st.compare_plants(P, Pa)
    assert c["max_rel"] < 1e-8, c                         # measured: ~4e-11
    assert c["D_abs"] == 0.0
    # row-wise too (the pixel rows are ~1e2 px/m, the others O(1))
    for X1, X2 in ((P.A, Pa.A), (P.B, Pa.B), (P.C, Pa.C)):
        scale = np.maximum(np.max(np.abs(X2), axis=1, keepdims=True), 1e-300)
        assert np.max(np.abs(X1 - X2) / scale) < 1e-8
    # a few entries by hand: v_z' = -u/m, v_x' = -g theta, v_y' = g phi, ~15 px per degree
    i = {s: k for k, s in enumerate(st.PLANT_STATES)}
    assert P.B[i["vz"], 0] == pytest.approx(-1 / 4.5, rel=1e-9)
    assert P.A[i["vx"], i["att_y"]] == pytest.approx(-9.81, rel=1e-9)
    assert P.A[i["vy"], i["att_x"]] == pytest.approx(9.81, rel=1e-9)
    assert abs(P.C[12, i["att_y"]]) * math.pi / 180 == pytest.approx(15.3, abs=0.1)


def test_fmu_directional_derivatives_vs_own_finite_differences(rep):
    """Independent of the FMU's fmi2GetDirectionalDerivative: central differences of
    fmi2GetDerivatives along the chart (step 1e-6; truncation ~1e-12, rounding ~1e-10)."""
    eq = rep.equilibrium
    E, _ = st.quaternion_chart(eq.x13[6:10])
    T = np.zeros((13, 12))
    T[0:6, 0:6] = np.eye(6)
    T[6:10, 6:9] = E
    T[10:, 9:] = np.eye(3)
    Ti = np.zeros((12, 13))
    Ti[0:6, 0:6] = np.eye(6)
    Ti[6:9, 6:10] = 4 * E.T
    Ti[9:, 10:] = np.eye(3)
    A = np.zeros((12, 12))
    h = 1e-6
    with st.FMUModel(rep.scenario.plant_params) as fmu:
        for j in range(12):
            fp = fmu.derivatives(eq.x13 + h * T[:, j], eq.u)
            fm = fmu.derivatives(eq.x13 - h * T[:, j], eq.u)
            A[:, j] = Ti @ (fp - fm) / (2 * h)
    assert np.max(np.abs(A - rep.plant.A)) < 1e-7 * np.max(np.abs(rep.plant.A))


def test_quaternion_reduction_is_exact(rep):
    eq = rep.equilibrium
    E, Linv = st.quaternion_chart(eq.x13[6:10])
    assert np.allclose(Linv @ E, np.eye(3), atol=1e-15)
    assert np.allclose(Linv @ eq.x13[6:10], 0.0, atol=1e-15)     # norm direction dropped
    A13 = rep.plant13.A
    qdir = np.zeros(13)
    qdir[6:10] = eq.x13[6:10]
    assert np.max(np.abs(A13 @ qdir)) < 1e-12                   # the norm mode: eigenvalue 0
    assert rep.plant_check["eig13_minus_eig12_max"] < 1e-9
    # the chart coordinates equal the Euler angles to first order at level hover
    assert np.allclose(rep.plant.C[6:9, 6:9], np.eye(3), atol=1e-9)


def test_sympy_derivation_of_eqs_1_to_5_agrees(rep):
    """A third route: eqs. 1-5 in ZYX Euler coordinates, differentiated by sympy."""
    sp = pytest.importorskip("sympy")
    p = rep.scenario.plant_params
    X = sp.symbols("x y z vx vy vz phi th psi p q r")
    U = sp.symbols("u tx ty tz")
    x, y, z, vx, vy, vz, ph, th, ps, wp, wq, wr = X
    u, tx, ty, tz = U
    Rx = sp.Matrix([[1, 0, 0], [0, sp.cos(ph), -sp.sin(ph)], [0, sp.sin(ph), sp.cos(ph)]])
    Ry = sp.Matrix([[sp.cos(th), 0, sp.sin(th)], [0, 1, 0], [-sp.sin(th), 0, sp.cos(th)]])
    Rz = sp.Matrix([[sp.cos(ps), -sp.sin(ps), 0], [sp.sin(ps), sp.cos(ps), 0], [0, 0, 1]])
    R = Rz * Ry * Rx
    m, g = p["m"], p["g"]
    I = sp.diag(p["Ixx"], p["Iyy"], p["Izz"])
    P = sp.Matrix([[p["l1"], 0, -p["l3"]], [0, p["l1"], 0], [0, 0, p["l2"]]])
    e3 = sp.Matrix([0, 0, 1])
    w = sp.Matrix([wp, wq, wr])
    dv = -u / m * R * e3 + g * e3                                        # eq. 2
    deta = sp.Matrix([wp + sp.sin(ph) * sp.tan(th) * wq + sp.cos(ph) * sp.tan(th) * wr,
                      sp.cos(ph) * wq - sp.sin(ph) * wr,
                      (sp.sin(ph) * wq + sp.cos(ph) * wr) / sp.cos(th)])   # eq. 3 (Euler)
    dw = I.inv() * (-w.cross(I * w) - (p["c1"] * u + p["c2"]) * e3 + P * sp.Matrix([tx, ty, tz]))
    f = sp.Matrix([vx, vy, vz, *dv, *deta, *dw])
    Rc = sp.Matrix([[p[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    pb = R.T * (sp.Matrix([p["feat_x"], p["feat_y"], p["feat_z"]]) - sp.Matrix([x, y, z]))
    pc = Rc.T * (pb - sp.Matrix([p["tc_x"], p["tc_y"], p["tc_z"]]))
    img = sp.Matrix([p["a_u"] * pc[0] / pc[2] + p["u0"], p["a_v"] * pc[1] / pc[2] + p["v0"]])
    eq = rep.equilibrium
    sub = dict(zip(X, [*eq.x13[:6], *eq.euler, *eq.x13[10:]]))
    sub.update(zip(U, eq.u))
    A = np.array(f.jacobian(X).subs(sub).evalf(), float)
    B = np.array(f.jacobian(U).subs(sub).evalf(), float)
    Cimg = np.array(img.jacobian(X).subs(sub).evalf(), float)
    assert np.allclose(A, rep.plant_analytic.A, atol=1e-12)
    assert np.allclose(B, rep.plant_analytic.B, atol=1e-12)
    assert np.allclose(Cimg, rep.plant_analytic.C[12:], rtol=1e-12, atol=1e-9)
    assert np.allclose(A, rep.plant.A, atol=1e-8)                      # and the FMU
    assert np.allclose(Cimg, rep.plant.C[12:], rtol=1e-8, atol=1e-7)


def test_controller_linearisation_predicts_step(rep):
    """D and C of the linear controller vs step() at a finite small perturbation (O(d^2))."""
    import copy

    from controller import make_controller
    eq, lin = rep.equilibrium, rep.controller
    rng = np.random.default_rng(1)
    d = rng.normal(size=14) * np.array([1e-3] * 6 + [1e-4] * 6 + [1e-2] * 2)
    c = make_controller(lin.cfg)
    c0 = c.step(0.0, st._measurement(0.0, eq.meas))
    c1 = copy.deepcopy(c).step(0.0, st._measurement(0.0, eq.meas + d))
    dy = st._cmd(c1) - st._cmd(c0)
    pred = lin.continuous.D @ d
    assert np.max(np.abs(dy - pred)) < 1e-4 * np.max(np.abs(pred)) + 1e-12


def test_discrete_controller_is_the_zoh_of_the_continuous_one(rep):
    """step() integrates u'' exactly over a period: A_d = Phi + Gamma F_x, B_d = Gamma F_m, and
    (A_d - I)/dt -> A_c as dt -> 0 (first order in dt)."""
    Kc, Kd = rep.controller.continuous, rep.controller.discrete
    h = Kd.dt
    Phi = np.array([[1.0, h], [0.0, 1.0]])
    Gam = np.array([[h * h / 2], [h]])
    assert np.allclose(Kd.A, Phi + Gam @ Kc.A[1:2], rtol=1e-7, atol=1e-10)
    # FD of the integrated u (~44 N): rounding ~1e-14 * 44 / step ~ 1e-11 absolute
    assert np.allclose(Kd.B, Gam @ Kc.B[1:2], rtol=1e-5, atol=1e-10)
    assert np.allclose(Kd.C, Kc.C) and np.allclose(Kd.D, Kc.D)
    errs = []
    for dt in (1e-3, 1e-4):
        lin = st.linearize_controller(rep.scenario, rep.equilibrium, "true", dt=dt)
        errs.append(np.max(np.abs((lin.discrete.A - np.eye(2)) / dt - Kc.A)))
    assert errs[1] < 0.2 * errs[0] and errs[1] < 1e-3


def test_closed_loop_continuous_vs_sampled(rep):
    """At 2 ms the sampled loop's eigenvalues (ln z / h) are close to the continuous ones."""
    from scipy.optimize import linear_sum_assignment
    sc = np.array([m["s"] for m in rep.modes])
    sd = np.array([m["s"] for m in rep.modes_sampled])
    cost = np.abs(sc[:, None] - sd[None, :])
    i, j = linear_sum_assignment(cost)
    assert np.max(cost[i, j]) < 1e-2
    assert rep.stable
    sl = rep.slowest
    # slowest mode: the lightly damped image/pitch pair ~ -0.090 +- 1.018j (tau ~ 11.1 s)
    assert sl["s"].real == pytest.approx(-0.0903, abs=5e-4)
    assert abs(sl["s"].imag) == pytest.approx(1.018, abs=2e-3)
    assert sl["time_constant_s"] == pytest.approx(11.08, abs=0.05)


def test_k1_enters_the_closed_loop_affinely(rep):
    lin2 = st.linearize_controller(rep.scenario, rep.equilibrium, "true", k1_scale=2.0)
    A0 = st.closed_loop(rep.plant, rep.controller_k1_zero.continuous).A
    A1 = rep.closed_loop.A
    A2 = st.closed_loop(rep.plant, lin2.continuous).A
    assert np.max(np.abs(A2 - (2 * A1 - A0))) < 1e-8 * np.max(np.abs(A1))


def test_k1_margin_is_a_stability_boundary(rep):
    km = rep.k1["continuous"]["upper"]
    ks = rep.k1["sampled"]["upper"]
    assert abs(km - ks) < 1e-3
    for f, stable in ((0.99, True), (1.01, False)):
        lin = st.linearize_controller(rep.scenario, rep.equilibrium, "true", k1_scale=f * km)
        assert (st.spectral_abscissa(st.closed_loop(rep.plant, lin.continuous)) < 0) == stable


def test_paper_notes_configurations_are_flagged(rep):
    """the paper reading (docs/model.md): K1 x 1.15 oscillated, x 1.3 diverged, estimates +30 % diverged, -30 % and
    the true parameters converged (slowly).  The linear analysis must say the same."""
    v = {n["configuration"]: n for n in rep.paper_notes}
    assert v["true parameters, paper gains"]["verdict"] == "converges"
    assert v["true parameters, K1 x 1.15"]["verdict"] == "oscillates"
    assert v["true parameters, K1 x 1.15"]["zeta"] < 0.01           # nearly undamped
    assert v["true parameters, K1 x 1.3"]["verdict"] == "diverges"
    assert v["estimates uniformly 30 % low"]["verdict"] == "converges"
    assert v["estimates uniformly 30 % high"]["verdict"] == "diverges"
    # the K1 margin lies between what oscillated and what diverged
    assert 1.15 < rep.k1["sampled"]["upper"] < 1.3
    # and the lightly damped mode at the margin is the ~1 rad/s one the notes saw oscillate
    assert rep.k1["sampled"]["frequency_rad_s"] == pytest.approx(1.0, abs=0.05)


def test_delay_margin_eigenloci_pade_and_sampled_agree(rep):
    d = st.delay_margin(rep.plant, rep.controller.continuous, rep.controller.discrete,
                        rep.scenario.period_s, verify=False)
    assert d["pade_check"]["confirms"]                   # stable at 0.98x, unstable at 1.02x
    h = rep.scenario.period_s
    # sampling (ZOH) costs about half a period of delay
    assert d["sampled_s"] == pytest.approx(d["continuous_s"] - h / 2, abs=0.05 * h)
    assert 0.3 < d["continuous_s"] < 0.5
    assert d["sampled_whole_periods"] == int(math.ceil(d["sampled_s"] / h)) - 1


def test_sampled_delay_margin_against_the_exact_delayed_loop(rep):
    """At a coarse period (h = 20 ms, ~20 periods of margin: small matrices) the eigen-loci
    margin brackets the exact delayed loop: n periods stable, n + 1 not; and the exact
    fractional-delay model changes stability within +-1 % of the margin."""
    h = 0.02
    lin = st.linearize_controller(rep.scenario, rep.equilibrium, "true", dt=h)
    d = st.delay_margin(rep.plant, rep.controller.continuous, lin.discrete, h, verify=True)
    assert d["sampled_check"]["confirms"], d["sampled_check"]
    ts = d["sampled_s"]
    r_lo = st._rho_delayed(rep.plant, lin.discrete, h, 0.99 * ts)
    r_hi = st._rho_delayed(rep.plant, lin.discrete, h, 1.01 * ts)
    assert r_lo < 0 < r_hi
    # the same whole-period delay as a z^-n block in the interconnection: same eigenvalues
    n = d["sampled_whole_periods"]
    Pd = st.discretize_plant(rep.plant, h)
    e1 = np.linalg.eigvals(st.closed_loop(Pd, lin.discrete, st.input_delay_discrete(n, h)).A)
    e2 = np.linalg.eigvals(st.closed_loop(st.plant_discrete_delayed(rep.plant, h, n * h),
                                          lin.discrete).A)
    assert np.max(np.abs(e1)) == pytest.approx(np.max(np.abs(e2)), abs=1e-9) and max(abs(e1)) < 1


@pytest.mark.filterwarnings("ignore:overflow encountered")  # python-control polynomials
def test_loop_margins_match_python_control(rep):
    w = st.default_omega(None)
    for i, name in enumerate(st.PLANT_INPUTS):
        Li = st.loop_channel(rep.plant, rep.controller.continuous, i)
        ours = rep.margins["channels"][name]
        gm, pm, sm, wpc, wgc, wms = control.stability_margins(Li)
        assert ours["phase_margin_deg"] == pytest.approx(pm, abs=1e-3)
        assert ours["crossover_rad_s"] == pytest.approx(wgc, rel=1e-4)
        dm, dgm, dpm = control.disk_margins(Li, w)
        assert ours["disk_margin"] == pytest.approx(dm, rel=1e-6)
    # the thrust channel has a finite upper gain margin (python-control agrees)
    gm = control.stability_margins(st.loop_channel(rep.plant, rep.controller.continuous, 0))[0]
    assert rep.margins["channels"]["u"]["gain_margin"] == pytest.approx(gm, rel=1e-4)
    mm = rep.margins["mimo"]
    # mu upper bound with D-scales: between the unstructured bound and the worst SISO margin
    siso = min(c["disk_margin"] for c in rep.margins["channels"].values())
    assert mm["disk_margin_unstructured"] <= mm["disk_margin_multiloop"] + 1e-9
    assert mm["disk_margin_multiloop"] <= siso + 1e-6
    assert 0 < mm["return_difference_min"] < 1


def test_margins_are_loop_properties():
    """A loop with known margins: L = 2/(s (s + 1)): PM = 38.7 deg at 1.25 rad/s, GM = inf."""
    L = control.ss(control.tf([2.0], [1.0, 1.0, 0.0]))
    m = st.siso_margins(L)
    assert m["phase_margin_deg"] == pytest.approx(38.668, abs=1e-2)
    assert m["crossover_rad_s"] == pytest.approx(1.2496, abs=1e-3)
    assert m["delay_margin_s"] == pytest.approx(math.radians(38.668) / 1.2496, rel=1e-3)
    assert math.isinf(m["gain_margin"])
    dm = st.delay_margin_continuous(L)
    assert dm["delay_margin_s"] == pytest.approx(m["delay_margin_s"], rel=1e-6)


def test_effect_of_the_period(rep):
    rows = st.period_sweep(rep.scenario, rep.equilibrium, rep.plant, "true", (0.002, 0.05))
    d2, d50 = rows[0]["delay_margin_s"], rows[1]["delay_margin_s"]
    # a ZOH at period h costs ~h/2 of delay margin
    assert d2 - d50 == pytest.approx((0.05 - 0.002) / 2, rel=0.1)
    assert all(r["stable"] for r in rows)


def test_variants_and_modes():
    sc = load_scenario("paper", overrides={"controller": {"variant": "robust"}})
    r = st.analyse(sc, "scenario", verify_delay=False, paper_notes=False, periods=None)
    assert r.controller.state_names[:2] == ("u", "du") and len(r.controller.state_names) == 11
    assert r.stable and r.equilibrium.residuals["controller_rate_at_eq"] < 1e-9
    assert 1.5 < r.k1["sampled"]["upper"] < 10      # image gain k_img of the robust law
    with pytest.raises(st.StabilityError, match="torque mode"):
        st.analyse(load_scenario("paper", overrides={"controller": {"mode": "rate"}}))


def test_cli_json_and_plots(tmp_path, capsys):
    js, figs = tmp_path / "s.json", tmp_path / "figs"
    rc = cli.main(["stability", "paper-true", "--no-cross-check", "--no-verify-delay", "--json", str(js),
                  "--plots", str(figs)])
    assert rc == 0
    doc = json.loads(js.read_text())
    for key in ("equilibrium", "eigenvalues", "stable", "slowest_time_constant_s",
                "delay_margin_s", "k1_gain_margin", "cross_check"):
        assert key in doc
    assert doc["stable"] is True
    assert len(doc["eigenvalues"]) == 14 and all(len(e) == 2 for e in doc["eigenvalues"])
    assert doc["equilibrium"]["input"]["u_N"] == pytest.approx(44.145)
    assert doc["slowest_time_constant_s"] == pytest.approx(11.08, abs=0.05)
    assert 1.15 < doc["k1_gain_margin"] < 1.3
    assert 0.3 < doc["delay_margin_s"] < 0.5
    for f in ("eigenvalues.png", "k1_locus.png", "singular_values.png", "bode_channels.png"):
        assert (figs / f).stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "K1 gain margin" in out and "delay margin" in out
    with pytest.raises(SystemExit) as e:
        cli.main(["stability", "--help"])
    assert e.value.code == 0
    assert "--json FILE" in capsys.readouterr().out
    assert cli.main(["stability", "no-such-scenario", "--no-cross-check"]) == 2
