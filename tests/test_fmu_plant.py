"""Tests of the helicopter plant FMU (fmu_plant): build, FMI compliance, physics, camera, state
handling, robustness. The FMU is built once per session into a temporary directory.

Everything the tests compare against (rotation matrices, the pinhole camera, closed forms) is
written here, independently of the package's C code.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import fmu_plant
from fmu_plant import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    PARAMETER_DEFAULTS,
    FMUError,
    Plant,
    build_fmu,
    ensure_fmu,
)

P = PARAMETER_DEFAULTS
M, G = P["m"], P["g"]
I_DIAG = np.array([P["Ixx"], P["Iyy"], P["Izz"]])
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def fmu(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(build_fmu(tmp_path_factory.mktemp("fmu")))


# --- independent reference math -----------------------------------------------------------------


def rot_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R (body -> NED) = Rz(psi) Ry(theta) Rx(phi)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    rx = np.array([[1, 0, 0], [0, cf, -sf], [0, sf, cf]])
    ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rot_quat(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion via the Rodrigues form R = I + 2w[v]x + 2[v]x^2."""
    v = np.array([qx, qy, qz])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + 2 * qw * vx + 2 * vx @ vx


def pinhole(pos, R, feat, Rc, tc, a_u, a_v, u0, v0, W, H):  # noqa: ANN001, ANN201
    """Independent pinhole: homogeneous camera matrix N = K [Rc^T, -Rc^T tc] applied to the
    feature in body coordinates (T_h^-1 applied to the NED point), as in eq. 5."""
    Th = np.eye(4)
    Th[:3, :3] = R
    Th[:3, 3] = pos
    K = np.array([[a_u, 0, u0], [0, a_v, v0], [0, 0, 1.0]])
    N = K @ np.hstack([Rc.T, (-Rc.T @ tc)[:, None]])
    h = N @ np.linalg.solve(Th, np.append(feat, 1.0))
    depth = h[2]
    u, v = h[0] / depth, h[1] / depth
    visible = depth > 0 and 0 <= u < W and 0 <= v < H
    return u, v, depth, visible


def reaction_cancel_tau(u: float, p: dict[str, float] = P) -> tuple[float, float, float]:
    """tau with P tau = (c1 u + c2) e3: cancels the main-rotor reaction torque of eq. 4."""
    tz = (p["c1"] * u + p["c2"]) / p["l2"]
    return p["l3"] * tz / p["l1"], 0.0, tz


def run(plant: Plant, n: int, h: float, inputs=None) -> np.ndarray:  # noqa: ANN001
    """n steps; inputs(k) -> 4-tuple or a constant 4-tuple; returns the Real outputs per step."""
    rows = []
    for k in range(n):
        if inputs is not None:
            plant.set_inputs(*(inputs(k) if callable(inputs) else inputs))
        plant.do_step(h)
        rows.append(plant.outputs_array())
    return np.array(rows)


REAL_OUT = [n for n in OUTPUT_NAMES if n != "visible"]
IX = {n: i for i, n in enumerate(REAL_OUT)}


def wiggle(k: int) -> tuple[float, float, float, float]:
    """Inputs that change every step, like a controller's."""
    t = 0.002 * k
    return (M * G * (1 + 0.05 * math.sin(3 * t)), 0.02 * math.sin(5 * t), 0.03 * math.cos(4 * t), 2.7 + 0.1 * math.sin(t))


# --- build, packaging, FMI compliance -----------------------------------------------------------


def test_package_api() -> None:
    assert INPUT_NAMES == ("u", "tau_x", "tau_y", "tau_z")
    assert OUTPUT_NAMES == tuple(
        "x y z vx vy vz phi theta psi p q r qw qx qy qz img_u img_v depth visible acc_x acc_y acc_z".split()
    )
    expected_params = (
        "m g Ixx Iyy Izz l1 l2 l3 c1 c2 a_u a_v u0 v0 img_width img_height "
        + " ".join(f"Rc_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
        + " tc_x tc_y tc_z feat_x feat_y feat_z x0 y0 z0 vx0 vy0 vz0 phi0 theta0 psi0 p0 q0 r0 h_max"
    ).split()
    assert list(PARAMETER_DEFAULTS) == expected_params
    # Section IV values
    assert (P["m"], P["Ixx"], P["Iyy"], P["Izz"]) == (4.5, 0.17, 0.15, 0.1)
    assert (P["l1"], P["l2"], P["l3"]) == (0.232, 0.735, 0.0567)
    assert (P["a_u"], P["a_v"], P["u0"], P["v0"]) == (871, 882, 382, 280)
    assert (P["feat_x"], P["feat_y"], P["feat_z"]) == (50, -50, -10)
    assert (P["x0"], P["y0"], P["z0"]) == (13, -55, -55)
    assert (P["tc_x"], P["tc_y"], P["tc_z"]) == (0.4, 0, 0.2)
    cq, dq = 0.00445, 0.63
    assert P["c1"] == pytest.approx(1.5 * cq * math.sqrt(M * G), rel=1e-15)
    assert P["c2"] == pytest.approx(cq * (M * G) ** 1.5 + dq - P["c1"] * M * G, rel=1e-12)
    Rc = np.array([[P[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    assert np.abs(Rc.T @ Rc - np.eye(3)).max() < 1e-12
    assert np.linalg.det(Rc) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(Rc, [[-0.7071, 0, 0.7071], [0, -1, 0], [0.7071, 0, 0.7071]], atol=1e-4)
    for name in ("build_fmu", "ensure_fmu", "Plant", "FMUError"):
        assert hasattr(fmu_plant, name)


def test_validate_fmu(fmu: str) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(fmu) == []


def test_fmu_contents_and_model_description(fmu: str) -> None:
    from fmpy import read_model_description

    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", "binaries/linux64/Helicopter.so", "sources/model.c",
            "sources/fmi2_glue.c", "sources/variables_gen.h"} <= names  # fmt: skip
    md = read_model_description(fmu)
    for kind in (md.coSimulation, md.modelExchange):
        assert kind.canGetAndSetFMUstate and kind.canSerializeFMUstate
        assert kind.providesDirectionalDerivative
    v = {x.name: x for x in md.modelVariables}
    assert all(v[n].causality == "input" for n in INPUT_NAMES)
    assert all(v[n].causality == "output" for n in OUTPUT_NAMES)
    assert v["visible"].type == "Boolean"
    for n, start in PARAMETER_DEFAULTS.items():
        assert v[n].causality == "parameter" and v[n].variability == "fixed"
        assert float(v[n].start) == start
    assert len(md.derivatives) == 13 and md.numberOfEventIndicators == 5
    assert [d.variable.derivative.name for d in md.derivatives] == list(fmu_plant.STATE_NAMES)


def test_ensure_fmu_rebuilds_only_when_stale(tmp_path: Path) -> None:
    p = ensure_fmu(tmp_path)
    t0 = p.stat().st_mtime_ns
    assert ensure_fmu(tmp_path) == p and p.stat().st_mtime_ns == t0  # up to date: no rebuild
    os.utime(p, ns=(1_000_000_000, 1_000_000_000))  # pretend the FMU is older than the sources
    assert ensure_fmu(tmp_path) == p and p.stat().st_mtime_ns > 1_000_000_000


def test_cli_build(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    h = subprocess.run([sys.executable, "-m", "fmu_plant", "--help"], capture_output=True, text=True, env=env)
    assert h.returncode == 0 and "build" in h.stdout
    r = subprocess.run(
        [sys.executable, "-m", "fmu_plant", "build", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == (tmp_path / "o" / "Helicopter.fmu").resolve()
    assert zipfile.is_zipfile(r.stdout.strip())


def test_docs_table_is_current() -> None:
    from fmu_plant.codegen import variables_markdown

    doc = REPO / "docs" / "fmu_variables.md"
    assert doc.read_text() == variables_markdown(), "regenerate: python -m fmu_plant docs"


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


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_camera_matches_independent_pinhole(fmu: str) -> None:
    rng = np.random.default_rng(1234)
    n_vis = n_behind = n_off = 0
    for i in range(24):
        eul = (rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi))
        pos = rng.uniform(-30, 30, size=3)
        feat = pos + rng.uniform(-40, 40, size=3)
        Rc = random_rotation(rng) if i % 2 else np.array([[P[f"Rc_{a}{b}"] for b in (1, 2, 3)] for a in (1, 2, 3)])
        tc = rng.uniform(-0.5, 0.5, size=3)
        cam = dict(a_u=rng.uniform(500, 1200), a_v=rng.uniform(500, 1200), u0=rng.uniform(300, 400),
                   v0=rng.uniform(200, 300), img_width=768.0, img_height=576.0)  # fmt: skip
        params = {
            "x0": pos[0], "y0": pos[1], "z0": pos[2], "phi0": eul[0], "theta0": eul[1], "psi0": eul[2],
            "feat_x": feat[0], "feat_y": feat[1], "feat_z": feat[2],
            "tc_x": tc[0], "tc_y": tc[1], "tc_z": tc[2], **cam,
            **{f"Rc_{a + 1}{b + 1}": Rc[a, b] for a in range(3) for b in range(3)},
        }  # fmt: skip
        u, v, d, vis = pinhole(pos, rot_zyx(*eul), feat, Rc, tc, cam["a_u"], cam["a_v"], cam["u0"],
                               cam["v0"], cam["img_width"], cam["img_height"])  # fmt: skip
        with Plant(fmu, params=params) as p:
            y = p.outputs()
        assert y["depth"] == pytest.approx(d, rel=1e-12, abs=1e-12)
        assert y["img_u"] == pytest.approx(u, rel=1e-10, abs=1e-9)
        assert y["img_v"] == pytest.approx(v, rel=1e-10, abs=1e-9)
        assert y["visible"] == float(vis)
        n_vis += vis
        n_behind += d <= 0
        n_off += d > 0 and not vis
    assert n_vis and n_behind and n_off  # all three cases exercised


def test_visible_behind_camera_and_off_image(fmu: str) -> None:
    # feature straight above the helicopter: behind the forward-down camera
    with Plant(fmu, params={"feat_x": 13.0, "feat_y": -55.0, "feat_z": -100.0}) as p:
        y = p.outputs()
        assert y["depth"] < 0 and y["visible"] == 0.0
        Rc = np.array([[P[f"Rc_{a}{b}"] for b in (1, 2, 3)] for a in (1, 2, 3)])
        u, v, d, _ = pinhole(np.array([13.0, -55, -55]), np.eye(3), np.array([13.0, -55, -100]), Rc,
                             np.array([0.4, 0, 0.2]), 871, 882, 382, 280, 768, 576)  # fmt: skip
        assert (y["img_u"], y["img_v"], y["depth"]) == pytest.approx((u, v, d), rel=1e-12)
    # yawed away: in front of the camera but outside the image
    with Plant(fmu, params={"psi0": -0.6}) as p:
        y = p.outputs()
        assert y["depth"] > 0 and y["visible"] == 0.0 and y["img_v"] < 0 and 0 <= y["img_u"] < 768
    with Plant(fmu, params={"psi0": -1.2}) as p:
        y = p.outputs()
        assert y["depth"] > 0 and y["visible"] == 0.0 and y["img_u"] >= 768
    # narrowing the image so that the paper's pixel (469.7, 203.4) falls just outside
    for par in ({"img_width": 469.0}, {"img_height": 203.0}):
        with Plant(fmu, params=par) as p:
            assert p.get("visible") == 0.0
    with Plant(fmu, params={"img_width": 470.0, "img_height": 204.0}) as p:
        assert p.get("visible") == 1.0
    # camera exactly at the feature depth plane: depth == 0 -> img = 0, not visible
    with Plant(fmu, params={"feat_x": 13.0 + 0.4 + 1.0, "feat_y": -55.0, "feat_z": -55.0 + 0.2 - 1.0}) as p:
        y = p.outputs()
        assert y["depth"] == pytest.approx(0.0, abs=1e-12)
        if y["depth"] == 0.0:
            assert (y["img_u"], y["img_v"], y["visible"]) == (0.0, 0.0, 0.0)
        else:
            assert y["visible"] == 0.0 or y["depth"] > 0


def test_visible_changes_during_flight_cs_and_me(fmu: str) -> None:
    # yaw spin: the feature leaves and re-enters the image; ME latches visible at state events
    params = {"r0": 1.5, "c1": 0.0, "c2": 0.0}
    with Plant(fmu, params=params) as cs, Plant(fmu, params=params, interface="me") as me:
        seen_cs, seen_me = [], []
        for _ in range(400):
            cs.set_inputs(M * G, 0, 0, 0)
            me.set_inputs(M * G, 0, 0, 0)
            cs.do_step(0.01)
            me.do_step(0.01)
            seen_cs.append(cs.get("visible"))
            seen_me.append(me.get("visible"))
        assert 0.0 in seen_cs and 1.0 in seen_cs
        assert seen_cs == seen_me


# --- state handling, instances -------------------------------------------------------------------


def test_get_set_state_reproduces_trajectory_bit_for_bit(fmu: str) -> None:
    with Plant(fmu) as p:
        run(p, 100, 0.002, wiggle)
        s = p.get_state()
        t_s = p.time
        a = run(p, 200, 0.002, lambda k: wiggle(k + 100))
        p.set_state(s)
        assert p.time == t_s
        b = run(p, 200, 0.002, lambda k: wiggle(k + 100))
        assert a.tobytes() == b.tobytes()
        # serialized, restored into a different instance
        p.set_state(s)
        blob = p.serialize_state()
        assert isinstance(blob, bytes)
    with Plant(fmu, instance_name="other") as q:
        run(q, 7, 0.003, (10.0, 0, 0, 0))  # somewhere else entirely
        q.deserialize_state(blob)
        assert q.time == t_s
        c = run(q, 200, 0.002, lambda k: wiggle(k + 100))
        assert a.tobytes() == c.tobytes()
        with pytest.raises(FMUError):
            q.deserialize_state(blob[:-8])  # truncated
        with pytest.raises(FMUError):
            q.deserialize_state(b"HVP1" + bytes(8) + b"garbage" * 100)


def test_me_state_round_trip(fmu: str) -> None:
    with Plant(fmu, interface="me") as p:
        run(p, 50, 0.002, wiggle)
        s = p.get_state()
        a = run(p, 50, 0.002, wiggle)
        p.set_state(s)
        b = run(p, 50, 0.002, wiggle)
        assert a.tobytes() == b.tobytes()
        with Plant(fmu, interface="cs") as cs:
            with pytest.raises(FMUError, match="Model Exchange"):
                cs.deserialize_state(p.serialize_state())  # an ME state into a CS instance


def test_reset(fmu: str) -> None:
    with Plant(fmu, params={"x0": 1.0}) as p:
        y0 = p.outputs()
        run(p, 100, 0.002, wiggle)
        p.reset()
        assert p.time == 0.0 and p.outputs() == y0 and p.get("x0") == 1.0
        assert p.get("u") == 0.0


def test_two_instances_do_not_interfere(fmu: str) -> None:
    def alone(params: dict, inputs) -> np.ndarray:  # noqa: ANN001
        with Plant(fmu, params=params) as p:
            return run(p, 200, 0.002, inputs)

    pa, pb = {"m": 4.5}, {"m": 6.0, "x0": 0.0, "r0": 0.5}
    ia, ib = wiggle, (lambda k: (60.0, 0.01, -0.01, 3.0))
    ra, rb = alone(pa, ia), alone(pb, ib)
    with Plant(fmu, params=pa, instance_name="a") as a, Plant(fmu, params=pb, instance_name="b") as b:
        ya, yb = [], []
        for k in range(200):
            a.set_inputs(*ia(k))
            b.set_inputs(*ib(k))
            b.do_step(0.002)
            a.do_step(0.002)
            yb.append(b.outputs_array())
            ya.append(a.outputs_array())
        assert np.array(ya).tobytes() == ra.tobytes()
        assert np.array(yb).tobytes() == rb.tobytes()


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "inputs, name",
    [((math.nan, 0, 0, 0), "u"), ((0, math.inf, 0, 0), "tau_x"), ((0, 0, -math.inf, 0), "tau_y"),
     ((0, 0, 0, math.nan), "tau_z")],
)  # fmt: skip
def test_non_finite_inputs_rejected(fmu: str, inputs, name: str) -> None:  # noqa: ANN001
    with Plant(fmu) as p:
        p.set_inputs(1.0, 0.1, 0.2, 0.3)
        with pytest.raises(FMUError, match=rf"\b{name}\b.*not finite") as ei:
            p.set_inputs(*inputs)
        assert ei.value.status == 3  # fmi2Error
        # not applied, instance still usable
        assert (p.get("u"), p.get("tau_x"), p.get("tau_y"), p.get("tau_z")) == (1.0, 0.1, 0.2, 0.3)
        p.do_step(0.002)
        assert all(math.isfinite(v) for v in p.outputs().values())


S2 = math.sqrt(0.5)


@pytest.mark.parametrize(
    "params, pattern",
    [
        ({"m": 0.0}, r"\bm = 0\b.*mass"),
        ({"m": -4.5}, r"\bm = -4.5\b"),
        ({"Ixx": 0.0}, r"\bIxx\b.*positive definite"),
        ({"Iyy": -0.15}, r"\bIyy\b.*positive definite"),
        ({"Izz": -1e-9}, r"\bIzz\b.*positive definite"),
        ({"h_max": 0.0}, r"\bh_max\b"),
        ({"h_max": -1e-3}, r"\bh_max\b"),
        ({"a_u": 0.0}, r"\ba_u\b"),
        ({"a_v": -871.0}, r"\ba_v\b"),
        ({"img_width": 0.0}, r"\bimg_width\b"),
        ({f"Rc_{a}{b}": 1.01 * P[f"Rc_{a}{b}"] for a in (1, 2, 3) for b in (1, 2, 3)}, r"\bRc\b.*orthonormal"),
        ({"Rc_12": 0.01}, r"\bRc\b.*orthonormal"),  # sheared
        ({"Rc_11": -S2 + 1e-5}, r"\bRc\b.*orthonormal"),  # off by far more than 1e-6
        ({"Rc_22": 1.0}, r"\bRc\b.*det = -1"),  # a reflection: orthonormal but det -1
        ({"vx0": 2e4}, r"speed"),
        ({"r0": 2e3}, r"body rate"),
    ],
)
def test_bad_parameters_rejected(fmu: str, params: dict, pattern: str) -> None:
    with pytest.raises(FMUError, match=pattern) as ei:
        Plant(fmu, params=params)
    assert ei.value.function == "fmi2ExitInitializationMode" and ei.value.status == 3


@pytest.mark.parametrize("name, value", [("g", math.nan), ("m", math.inf), ("Rc_33", math.nan), ("feat_x", -math.inf)])
def test_non_finite_parameters_rejected(fmu: str, name: str, value: float) -> None:
    with pytest.raises(FMUError, match=rf"\b{name}\b.*not finite") as ei:
        Plant(fmu, params={name: value})
    assert ei.value.function == "fmi2SetReal"


def test_inertia_triangle_inequality_warns(fmu: str) -> None:
    with pytest.warns(RuntimeWarning, match="triangle inequality"):
        with Plant(fmu, params={"Izz": 0.5}) as p:
            p.do_step(0.002)


def test_rc_within_tolerance_accepted(fmu: str) -> None:
    # the paper's 4-digit 0.7071 is not orthonormal to 1e-6 and is rejected; exact values pass
    with pytest.raises(FMUError, match="orthonormal"):
        Plant(fmu, params={"Rc_11": -0.7071, "Rc_13": 0.7071, "Rc_31": 0.7071, "Rc_33": 0.7071})
    with Plant(fmu, params={"Rc_11": -S2 * (1 + 1e-8)}) as p:
        assert p.get("visible") == 1.0


@pytest.mark.parametrize(
    "inputs, pattern",
    [((0.0, 5e4, 0.0, 0.0), r"body rate \|\(p, q, r\)\|"), ((2e6, 0.0, 0.0, 0.0), r"speed \|\(vx, vy, vz\)\|")],
)
def test_diverging_state_rejected(fmu: str, inputs, pattern: str) -> None:  # noqa: ANN001
    with Plant(fmu, params={"c1": 0.0, "c2": 0.0}) as p:
        run(p, 3, 0.002, (M * G, 0, 0, 0))
        before = p.outputs()
        saved = p.get_state()
        p.set_inputs(*inputs)
        with pytest.raises(FMUError, match=pattern) as ei:
            for _ in range(2000):
                p.do_step(0.01)
        assert ei.value.function == "fmi2DoStep" and ei.value.status == 3
        y = p.outputs()  # still readable: the last valid state, never garbage
        assert all(math.isfinite(v) for v in y.values())
        assert abs(y["vz"]) <= 1e4 and abs(y["p"]) <= 1e3
        with pytest.raises(FMUError, match="illegal call in state Error"):
            p.do_step(0.01)
        p.set_state(saved)  # a state saved before the error makes the instance usable again
        assert p.outputs() == before
        p.set_inputs(M * G, 0, 0, 0)
        p.do_step(0.01)
        p.reset()
        assert p.outputs()["z"] == P["z0"] and p.time == 0.0
        p.do_step(0.01)


def test_me_non_finite_state_rejected(fmu: str) -> None:
    with Plant(fmu, interface="me") as p:
        x = p.continuous_states()
        x[4] = math.nan
        with pytest.raises(FMUError, match=r"state vy = nan is not finite"):
            p.set_continuous_states(x)


# --- FMI state machine ------------------------------------------------------------------------------


def _raw(fmu: str, kind: str = "cs"):  # noqa: ANN202
    """A bare FMPy instance (no driver) and a list collecting its log messages."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model, FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
    from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
    from fmpy import calloc, free

    md = read_model_description(fmu)
    log: list[str] = []
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log.append(msg.decode()))
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    cls = FMU2Slave if kind == "cs" else FMU2Model
    f = cls(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier="Helicopter", instanceName="raw")
    f.instantiate(callbacks=cb)
    f._keep = cb  # keep the callbacks alive
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return f, log, vr


def _rejected(log: list[str], call) -> str:  # noqa: ANN001
    from fmpy.fmi1 import FMICallException

    del log[:]
    try:
        status = call()
    except FMICallException as e:
        status = e.status
    assert status == 3  # fmi2Error
    assert log, "an error must be logged"
    return log[-1]


def _sym(f, name: str, *args):  # noqa: ANN001, ANN002, ANN202
    """Call an FMI function of the binary directly (also one FMPy does not offer for this kind)."""
    import ctypes

    fn = f.dll[name]
    fn.restype = ctypes.c_int
    return fn(ctypes.c_void_p(f.component), *args)


def test_wrong_state_calls_rejected_cs(fmu: str) -> None:
    f, log, vr = _raw(fmu, "cs")
    try:
        assert "illegal call in state Instantiated" in _rejected(log, lambda: f.doStep(0.0, 0.002))
        assert "illegal call" in _rejected(log, lambda: f.getReal([vr["z"]]))
        assert "illegal call" in _rejected(log, f.exitInitializationMode)
        f.setupExperiment(startTime=0.0)
        f.setReal([vr["m"]], [5.0])  # parameters may be set before initialisation
        f.enterInitializationMode()
        assert "illegal call" in _rejected(log, f.enterInitializationMode)
        assert "illegal call" in _rejected(log, lambda: f.setupExperiment(startTime=0.0))
        assert "illegal call in state InitializationMode" in _rejected(log, lambda: f.doStep(0.0, 0.002))
        f.setReal([vr["m"]], [4.5])  # ... and in initialization mode
        f.exitInitializationMode()
        assert "m is fixed" in _rejected(log, lambda: f.setReal([vr["m"]], [5.0]))
        assert "read only" in _rejected(log, lambda: f.setReal([vr["z"]], [0.0]))
        assert "read only" in _rejected(log, lambda: f.setBoolean([vr["visible"]], [True]))
        assert "not the value reference" in _rejected(log, lambda: f.getReal([99999]))
        # an ME function on a CS instance: StepComplete is no ME state
        assert "illegal call in state StepComplete" in _rejected(log, lambda: _sym(f, "fmi2EnterEventMode"))
        assert "currentCommunicationPoint" in _rejected(log, lambda: f.doStep(1.0, 0.002))
        assert "invalid" in _rejected(log, lambda: f.doStep(0.0, -0.002))
        f.doStep(0.0, 0.002)
        assert f.getReal([vr["m"]]) == [4.5]
        f.terminate()
        assert "illegal call in state Terminated" in _rejected(log, lambda: f.doStep(0.002, 0.002))
        assert f.getReal([vr["z"]])[0] > -55.0  # getting is still allowed
        f.reset()
        assert "illegal call" in _rejected(log, lambda: f.getReal([vr["z"]]))  # back to Instantiated
    finally:
        f.freeInstance()


def test_wrong_state_calls_rejected_me(fmu: str) -> None:
    import ctypes

    f, log, vr = _raw(fmu, "me")
    try:
        x = (ctypes.c_double * 13)()
        f.setupExperiment(startTime=0.0)
        assert "illegal call" in _rejected(log, f.enterContinuousTimeMode)
        f.enterInitializationMode()
        f.exitInitializationMode()  # -> EventMode
        assert "illegal call in state EventMode" in _rejected(log, lambda: f.setContinuousStates(x, 13))
        assert "illegal call" in _rejected(log, lambda: f.completedIntegratorStep())
        assert "illegal call in state EventMode" in _rejected(
            log, lambda: _sym(f, "fmi2DoStep", ctypes.c_double(0.0), ctypes.c_double(0.1), ctypes.c_int(1))
        )
        f.newDiscreteStates()
        f.enterContinuousTimeMode()
        assert "illegal call in state ContinuousTimeMode" in _rejected(log, f.newDiscreteStates)
        assert "m is fixed" in _rejected(log, lambda: f.setReal([vr["m"]], [1.0]))
        f.getContinuousStates(x, 13)
        assert x[2] == -55.0 and x[6] == 1.0
        f.setContinuousStates(x, 13)
        assert "nx = 12" in _rejected(log, lambda: f.setContinuousStates(x, 12))
        f.terminate()
    finally:
        f.freeInstance()
