"""Physics of the FMU against closed forms and invariants; importers agree (FMPy, libcosimpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import fmu_plant
from fmu_plant import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    Plant,
)


from tests.fmu_plant.helpers import *  # noqa: F403 - reference math and constants


# --- importers ------------------------------------------------------------------------------------

SIM_START = {"u": M * G * 1.01, "tau_x": 0.01, "tau_y": -0.02, "tau_z": 2.72, "vx0": 1.0, "r0": 0.1}
SIM_OUT = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v"]


def test_simulate_fmu_cs_and_me_agree(fmu: str) -> None:
    from fmpy import simulate_fmu

    kw = dict(stop_time=2.0, output_interval=0.01, start_values=SIM_START, output=SIM_OUT + ["visible"])
    cs = simulate_fmu(fmu, fmi_type="CoSimulation", **kw)
    me = simulate_fmu(fmu, fmi_type="ModelExchange", relative_tolerance=1e-10, **kw)
    assert len(cs) == 201 and cs["time"][-1] == pytest.approx(2.0)
    # ME has extra rows at state events (visible switching); compare on the output grid
    idx = np.searchsorted(me["time"], cs["time"] + 1e-12, side="right") - 1
    assert np.abs(me["time"][idx] - cs["time"]).max() < 1e-9
    me = me[idx]
    for n in SIM_OUT:
        # per-point relative: img_u/img_v amplify state differences by 1/depth near depth -> 0
        err = np.abs(cs[n] - me[n]) / np.maximum(1.0, np.abs(cs[n]))
        assert err.max() < (1e-5 if n.startswith("img") else 1e-7), n
    assert np.array_equal(cs["visible"], me["visible"])
    # it moved: not a trivially constant trajectory
    assert abs(cs["x"][-1] - cs["x"][0]) > 1.0 and abs(cs["psi"][-1]) > 0.1


def test_driver_cs_and_me_agree(fmu: str) -> None:
    with Plant(fmu, interface="cs") as cs, Plant(fmu, interface="me") as me:
        a = run(cs, 300, 0.002, wiggle)
        b = run(me, 300, 0.002, wiggle)
        assert cs.time == pytest.approx(me.time)
        assert np.abs(a - b).max() < 1e-9 * max(1.0, np.abs(a).max())
        assert cs.get("visible") == me.get("visible")


def test_libcosimpy_agrees_with_fmpy(fmu: str) -> None:
    from libcosimpy.CosimEnums import CosimVariableType  # noqa: F401
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.WARNING)
    h_ns = 2_000_000
    ex = CosimExecution.from_step_size(step_size=h_ns)
    idx = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=fmu, instance_name="heli"))
    vr = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    assert set(INPUT_NAMES + OUTPUT_NAMES) <= set(vr)
    obs = CosimObserver.create_last_value()
    ex.add_observer(observer=obs)
    man = CosimManipulator.create_override()
    ex.add_manipulator(manipulator=man)
    u1 = (M * G * 1.02, 0.01, 0.0, 2.75)
    u2 = (M * G * 0.97, -0.01, 0.02, 2.6)
    assert ex.real_initial_value(idx, vr["vy0"], 0.5)
    for n, val in zip(INPUT_NAMES, u1):
        assert ex.real_initial_value(idx, vr[n], val)
    assert ex.step(250)
    assert man.slave_real_values(idx, [vr[n] for n in INPUT_NAMES], list(u2))
    assert ex.step(250)
    names = [n for n in REAL_OUT]
    cosim = np.array(obs.last_real_values(idx, [vr[n] for n in names]))
    cosim_vis = obs.last_boolean_values(idx, [vr["visible"]])[0]

    with Plant(fmu, params={"vy0": 0.5}) as p:
        run(p, 250, 0.002, u1)
        # libcosim applies a manipulated input at the start of the next step, as here
        y = run(p, 250, 0.002, u2)[-1]
        assert p.time == pytest.approx(1.0)
        assert np.abs(cosim - y).max() < 1e-9 * max(1.0, np.abs(y).max()), dict(zip(names, cosim - y))
        assert bool(cosim_vis) == bool(p.get("visible"))


# --- physics against closed forms --------------------------------------------------------------


def test_free_fall(fmu: str) -> None:
    with Plant(fmu) as p:
        p.set_inputs(0, 0, 0, 0)
        ys = run(p, 500, 0.002)
        t = 0.002 * np.arange(1, 501)
        assert np.abs(ys[:, IX["z"]] - (P["z0"] + 0.5 * G * t**2)).max() < 1e-10
        assert np.abs(ys[:, IX["vz"]] - G * t).max() < 1e-10
        assert np.abs(ys[:, [IX["x"], IX["y"], IX["vx"], IX["vy"]]] - [13, -55, 0, 0]).max() < 1e-12
        y = p.outputs()
        assert (y["acc_x"], y["acc_y"], y["acc_z"]) == (0.0, 0.0, 0.0)  # free fall: no specific force


def test_hover_stays_put(fmu: str) -> None:
    with Plant(fmu) as p:
        u = M * G
        ys = run(p, 2500, 0.002, (u, *reaction_cancel_tau(u)))  # 5 s
        y0 = np.array([P["x0"], P["y0"], P["z0"], 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0])
        assert np.abs(ys[:, :16] - y0).max() < 1e-9
        y = p.outputs()
        assert y["acc_z"] == pytest.approx(-G, rel=1e-15) and y["acc_x"] == 0 and y["acc_y"] == 0
        assert p.get("der(p)") == pytest.approx(0, abs=1e-15) and p.get("der(r)") == pytest.approx(0, abs=1e-15)


@pytest.mark.parametrize("euler", [(0.1, 0.2, 0.3), (-0.3, 0.1, -2.0), (0.5, -0.4, 1.0)])
def test_tilted_thrust_closed_form(fmu: str, euler: tuple[float, float, float]) -> None:
    phi, theta, psi = euler
    u = 50.0
    with Plant(fmu, params={"phi0": phi, "theta0": theta, "psi0": psi}) as p:
        y = p.outputs()
        assert (y["phi"], y["theta"], y["psi"]) == pytest.approx(euler, abs=1e-14)
        R = rot_zyx(phi, theta, psi)
        assert rot_quat(y["qw"], y["qx"], y["qy"], y["qz"]) == pytest.approx(R, abs=1e-14)
        a = -u / M * R[:, 2] + G * np.array([0, 0, 1])
        ys = run(p, 500, 0.002, (u, *reaction_cancel_tau(u)))
        t = 1.0
        pos = np.array([P["x0"], P["y0"], P["z0"]]) + 0.5 * a * t**2
        assert np.abs(ys[-1, :3] - pos).max() < 1e-9
        assert np.abs(ys[-1, 3:6] - a * t).max() < 1e-10
        assert np.abs(ys[-1, 6:9] - euler).max() < 1e-12  # attitude held
        assert p.get("acc_z") == pytest.approx(-u / M)


def test_torque_free_spin_conserves_momentum_and_energy(fmu: str) -> None:
    w0 = (1.0, -0.7, 2.5)  # tumbling about no principal axis
    params = {"c1": 0.0, "c2": 0.0, "p0": w0[0], "q0": w0[1], "r0": w0[2], "phi0": 0.2, "theta0": -0.1}
    with Plant(fmu, params=params) as p:
        p.set_inputs(0, 0, 0, 0)

        def invariants() -> tuple[np.ndarray, float, float]:
            y = p.outputs()
            w = np.array([y["p"], y["q"], y["r"]])
            R = rot_quat(y["qw"], y["qx"], y["qy"], y["qz"])
            qn = math.sqrt(y["qw"] ** 2 + y["qx"] ** 2 + y["qy"] ** 2 + y["qz"] ** 2)
            return R @ (I_DIAG * w), 0.5 * w @ (I_DIAG * w), qn

        L0, E0, _ = invariants()
        wmax_change = 0.0
        for _ in range(50):  # 50 x 0.2 s = 10 s
            for _ in range(100):
                p.do_step(0.002)
            L, E, qn = invariants()
            assert abs(qn - 1.0) < 1e-14  # quaternion kept unit
            wmax_change = max(wmax_change, abs(p.get("p") - w0[0]))
        assert p.time == pytest.approx(10.0)
        assert np.linalg.norm(L - L0) / np.linalg.norm(L0) < 1e-9
        assert abs(E - E0) / E0 < 1e-9
        assert wmax_change > 0.1  # the body rates really did change (not a trivial spin)


def test_quaternion_norm_under_control_inputs(fmu: str) -> None:
    with Plant(fmu, params={"p0": 0.5, "q0": -1.0, "r0": 3.0}) as p:
        ys = run(p, 1000, 0.002, wiggle)
        qn = np.linalg.norm(ys[:, [IX["qw"], IX["qx"], IX["qy"], IX["qz"]]], axis=1)
        assert np.abs(qn - 1).max() < 1e-14


@pytest.mark.parametrize("w0", [(0.0, 0.0, 0.0), (0.4, -1.1, 2.0)])
def test_torque_step_eq4(fmu: str, w0: tuple[float, float, float]) -> None:
    u, tau = 40.0, np.array([0.3, -0.2, 0.1])
    Pm = np.array([[P["l1"], 0, -P["l3"]], [0, P["l1"], 0], [0, 0, P["l2"]]])
    w = np.array(w0)
    Iw = I_DIAG * w
    wdot = (-np.cross(w, Iw) - (P["c1"] * u + P["c2"]) * np.array([0, 0, 1]) + Pm @ tau) / I_DIAG
    with Plant(fmu, params={"p0": w0[0], "q0": w0[1], "r0": w0[2]}) as p:
        p.set_inputs(u, *tau)
        got = np.array([p.get("der(p)"), p.get("der(q)"), p.get("der(r)")])
        assert np.abs(got - wdot).max() < 1e-13 * max(1.0, np.abs(wdot).max())
        # and the integration follows it: (w(h) - w0) / h = w' + O(h)
        h = 1e-5
        p.do_step(h)
        fd = (np.array([p.get("p"), p.get("q"), p.get("r")]) - w) / h
        assert np.abs(fd - wdot).max() < 1e-3 * max(1.0, np.abs(wdot).max())


def test_rk4_order(fmu: str) -> None:
    params = {"p0": 3.0, "q0": -2.0, "r0": 4.0, "vx0": 3.0}

    def final(h_max: float) -> np.ndarray:
        with Plant(fmu, params={**params, "h_max": h_max}) as p:
            ys = run(p, 50, 0.04, (M * G, 0.05, -0.03, 2.7))  # 2 s, sub-steps exactly h_max
        return ys[-1, list(range(16))]

    ref = final(0.04 / 64)
    e1 = np.abs(final(0.02) - ref).max()
    e2 = np.abs(final(0.01) - ref).max()
    assert e1 > 1e-9  # the test is meaningful: the error is far above rounding
    assert 12 <= e1 / e2 <= 20, (e1, e2, e1 / e2)


def test_directional_derivatives(fmu: str) -> None:
    ders = [f"der({s})" for s in fmu_plant.STATE_NAMES]
    with Plant(fmu, params={"phi0": 0.1, "theta0": -0.2, "p0": 0.3}, interface="me") as p:
        p.set_inputs(40.0, 0.1, 0.2, 2.0)
        J = p.jacobian(ders, list(INPUT_NAMES))
        assert J[fmu_plant.STATE_NAMES.index("p"), 1] == pytest.approx(P["l1"] / P["Ixx"], rel=1e-8)
        assert J[fmu_plant.STATE_NAMES.index("p"), 3] == pytest.approx(-P["l3"] / P["Ixx"], rel=1e-8)
        assert J[fmu_plant.STATE_NAMES.index("r"), 0] == pytest.approx(-P["c1"] / P["Izz"], rel=1e-8)
        R = rot_zyx(0.1, -0.2, 0.0)
        assert J[3:6, 0] == pytest.approx(-R[:, 2] / M, rel=1e-8)
        # d f / d x against central differences of fmi2GetDerivatives taken from Python
        x0 = p.continuous_states()
        Jx = p.jacobian(ders, list(fmu_plant.STATE_NAMES))
        Jfd = np.empty_like(Jx)
        for j in range(len(x0)):
            hj = 1e-6
            xp, xm = x0.copy(), x0.copy()
            xp[j] += hj
            xm[j] -= hj
            p.set_continuous_states(xp)
            fp = p.derivatives()
            p.set_continuous_states(xm)
            fm = p.derivatives()
            Jfd[:, j] = (fp - fm) / (2 * hj)
        p.set_continuous_states(x0)
        assert np.abs(Jx - Jfd).max() < 1e-6
        assert Jx[0, 3] == 1.0 or Jx[0, 3] == pytest.approx(1.0, rel=1e-12)  # d x'/d vx
    with Plant(fmu) as cs:  # also declared for Co-Simulation
        cs.set_inputs(40.0, 0, 0, 0)
        assert cs.jacobian(["acc_z"], ["u"])[0, 0] == pytest.approx(-1 / M, rel=1e-8)


# --- camera (eq. 5) ---------------------------------------------------------------------------------


def test_paper_initial_pixel(fmu: str) -> None:
    with Plant(fmu) as p:
        y = p.outputs()
        assert y["img_u"] == pytest.approx(469.7, abs=0.05)
        assert y["img_v"] == pytest.approx(203.4, abs=0.05)
        assert y["visible"] == 1.0 and y["depth"] > 0
