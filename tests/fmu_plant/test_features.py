"""Several feature points (issue #18, FMU part): a fixed maximum of MAX_FEATURES = 8 points, the
active count ``n_features``, point k's ``feat_k_x/y/z`` -> ``img_u_k``, ``img_v_k``, ``depth_k``,
``visible_k`` (point 1 keeps the single-point names), in the FMI 2.0 and the FMI 3.0 FMU.

Every active point is checked against the independent pinhole of helpers.py (N = K [Rc^T,
-Rc^T tc] applied to T_h^-1 of the NED point, docs/model.md) computed from the state the FMU
outputs; the single-point outputs against a reference recorded from main's FMU before the change
(data/single_point_reference.json, data/record_single_point_reference.py).
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path

import numpy as np
import pytest

from fmu_plant import PARAMETER_DEFAULTS, FMUError, Plant
from fmu_plant.codegen import N_EVENT_INDICATORS, c_header
from fmu_plant.variables import (
    FEATURE_OUTPUT_NAMES,
    FEATURE_POSITION_NAMES,
    FEATURE_VISIBLE_NAMES,
    MAX_FEATURES,
    OUTPUT_NAMES,
    by_name,
    feature_names,
)
from tests.fmu_plant.data import record_single_point_reference as ref
from tests.fmu_plant.helpers import P, pinhole, rot_quat, wiggle

REFERENCE = Path(__file__).resolve().parent / "data" / "single_point_reference.json"
RC = np.array([[P[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
TC = np.array([P["tc_x"], P["tc_y"], P["tc_z"]])


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def fmu_any(request: pytest.FixtureRequest) -> str:
    return request.getfixturevalue("fmu" if request.param == 2 else "fmu3")


def _expected(plant: Plant, feats: np.ndarray) -> list[tuple[float, float, float, bool]]:
    """The pinhole of helpers.py for each point, from the state the FMU outputs."""
    y = plant.outputs()
    q = np.array([y["qw"], y["qx"], y["qy"], y["qz"]])
    R = rot_quat(*(q / np.linalg.norm(q)))
    pos = np.array([y["x"], y["y"], y["z"]])
    return [
        pinhole(pos, R, f, RC, TC, P["a_u"], P["a_v"], P["u0"], P["v0"], P["img_width"], P["img_height"])
        for f in feats
    ]


# --- the variable table ---------------------------------------------------------------------------


def test_names_convention_and_one_home_of_the_maximum() -> None:
    assert MAX_FEATURES == 8
    assert "#define HV_MAX_FEATURES 8\n" in c_header()
    assert N_EVENT_INDICATORS == 5 * MAX_FEATURES
    # point 1: the single-point names, unchanged; points 2..8: suffixed, 1-based
    assert feature_names(1) == {n: n for n in ("feat_x", "feat_y", "feat_z", "img_u", "img_v", "depth", "visible")}
    assert feature_names(8) == {"feat_x": "feat_8_x", "feat_y": "feat_8_y", "feat_z": "feat_8_z",
                                "img_u": "img_u_8", "img_v": "img_v_8", "depth": "depth_8", "visible": "visible_8"}
    for bad in (0, MAX_FEATURES + 1, 1.0, "2"):
        with pytest.raises(ValueError):
            feature_names(bad)  # type: ignore[arg-type]
    assert len(FEATURE_POSITION_NAMES) == len(FEATURE_OUTPUT_NAMES) == len(FEATURE_VISIBLE_NAMES) == 8
    assert PARAMETER_DEFAULTS["n_features"] == 1.0 and by_name("n_features").causality == "parameter"
    # OUTPUT_NAMES (what the loops read every step) is still the single-point set
    assert "img_u_2" not in OUTPUT_NAMES and {"img_u", "img_v", "depth", "visible"} <= set(OUTPUT_NAMES)
    # the visible flags are the Booleans, in point order, with consecutive value references
    vrs = [by_name(n).vr for n in FEATURE_VISIBLE_NAMES]
    assert vrs == list(range(vrs[0], vrs[0] + 8)) and by_name("visible").type == "Boolean"


def test_both_fmus_declare_every_point(fmu_any: str) -> None:
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert validate_fmu(fmu_any) == []
    md = read_model_description(fmu_any)
    v = {x.name: x for x in md.modelVariables}
    assert v["n_features"].causality == "parameter" and float(v["n_features"].start) == 1.0
    for k in range(1, 9):
        f = feature_names(k)
        for c in "xyz":
            assert v[f[f"feat_{c}"]].causality == "parameter" and v[f[f"feat_{c}"]].variability == "fixed"
        for r in ("img_u", "img_v", "depth"):
            assert v[f[r]].causality == "output" and v[f[r]].variability == "continuous"
        assert v[f["visible"]].type == "Boolean" and v[f["visible"]].variability == "discrete"
    assert md.numberOfEventIndicators == 40
    outs = {u.variable.name: u for u in md.outputs}
    assert {d.name for d in outs["img_u_8"].dependencies} == {"x", "y", "z", "qw", "qx", "qy", "qz"}


# --- projection of every active point -------------------------------------------------------------


@pytest.mark.parametrize("interface", ["cs", "me"])
def test_every_active_point_is_the_pinhole_projection(fmu_any: str, interface: str) -> None:
    """8 active points (in the image, out of it, one behind the camera) while the helicopter
    sways: pixels and depths to 1e-9 relative, visibility exact, at every check."""
    rng = np.random.default_rng(18)
    f1 = np.array([P["feat_x"], P["feat_y"], P["feat_z"]])
    feats = np.vstack([
        f1,
        f1 + [3.0, -2.0, 0.0],
        f1 + rng.normal(0, 4, 3),
        f1 + rng.normal(0, 4, 3),
        f1 + [0.0, 40.0, 0.0],  # outside the image
        f1 + rng.normal(0, 8, 3),
        [20.0, -60.0, -60.0],  # behind the camera (depth < 0)
        f1 + [-12.0, 9.0, 5.0],
    ])
    params = {"n_features": 8.0}
    for (nx, ny, nz), f in zip(FEATURE_POSITION_NAMES, feats):
        params.update({nx: f[0], ny: f[1], nz: f[2]})
    seen = np.zeros((8, 2), bool)  # (visible ever, invisible ever) per point
    with Plant(fmu_any, params=params, interface=interface) as p:
        assert p.n_features == 8
        for k in range(1500):
            if k % 50 == 0:
                pix, depth, vis = p.features()
                assert pix.shape == (8, 2) and depth.shape == (8,) and vis.shape == (8,) and vis.dtype == bool
                for i, (u, v, d, visible) in enumerate(_expected(p, feats)):
                    assert pix[i] == pytest.approx([u, v], rel=1e-9, abs=1e-9), (k, i)
                    assert depth[i] == pytest.approx(d, rel=1e-9, abs=1e-12), (k, i)
                    assert vis[i] == visible, (k, i)
                    seen[i, 0 if visible else 1] = True
                    names = FEATURE_OUTPUT_NAMES[i]
                    # the arrays are the named outputs, bit for bit
                    assert [p.get(n) for n in names] == [pix[i, 0], pix[i, 1], depth[i]]
                    assert p.get(FEATURE_VISIBLE_NAMES[i]) == float(vis[i])
            p.set_inputs(*wiggle(k))
            p.do_step(0.002)
    assert seen[:, 0].sum() >= 3 and seen[:, 1].all()  # visible points, and each point invisible
    assert not seen[6, 0]  # the point behind the camera never is
    assert (seen[:4, 0] & seen[:4, 1]).any()  # some point left (or entered) the image


def test_point_1_does_not_depend_on_n_features(fmu_any: str) -> None:
    """Point 1 and the state are bit-identical with 1 or 8 active points; features() row 0 is
    outputs()' img_u, img_v, depth, visible."""
    runs = {}
    for n in (1, 8):
        with Plant(fmu_any, params={"n_features": float(n)}) as p:
            rows = []
            for k in range(3000):
                p.set_inputs(*wiggle(k))
                p.do_step(0.002)
                rows.append(p.output_vector().copy())
                if k % 500 == 0:
                    pix, depth, vis = p.features()
                    y = p.outputs()
                    assert (pix[0, 0], pix[0, 1], depth[0], float(vis[0])) == (y["img_u"], y["img_v"], y["depth"], y["visible"])
            runs[n] = np.array(rows)
    assert runs[1].tobytes() == runs[8].tobytes()
    assert runs[1][:, -1].min() == 0.0 and runs[1][:, -1].max() == 1.0  # visible changed


# --- inactive points, n_features out of range -----------------------------------------------------


@pytest.mark.parametrize("interface", ["cs", "me"])
def test_inactive_points_output_zero(fmu_any: str, interface: str) -> None:
    with Plant(fmu_any, params={"n_features": 3.0}, interface=interface) as p:
        for k in range(200):
            p.set_inputs(*wiggle(k))
            p.do_step(0.002)
        pix, depth, vis = p.features()
        assert pix.shape == (3, 2) and depth.shape == (3,) and vis.shape == (3,)
        assert (depth > 0).all() and vis.all()  # the default grid around point 1 is in view
        for i in range(3, 8):
            assert [p.get(n) for n in FEATURE_OUTPUT_NAMES[i]] == [0.0, 0.0, 0.0]
            assert p.get(FEATURE_VISIBLE_NAMES[i]) == 0.0
        if interface == "me":
            z = np.array(p._z_buf)
            assert z.shape == (40,) and (z[15:] == 0.0).all() and (z[:15] != 0.0).all()
        if p.fmi_version == 3:
            assert p.get("ei_depth_3") == depth[2] and p.get("ei_depth_4") == 0.0 and p.get("ei_v_max_8") == 0.0
    with Plant(fmu_any) as p:  # default: only point 1
        assert p.n_features == 1
        pix, depth, vis = p.features()
        assert pix.shape == (1, 2) and p.get("img_u_2") == 0.0 and p.get("visible_2") == 0.0


@pytest.mark.parametrize("bad", [0.0, 9.0, -1.0, 2.5, 1e9])
def test_n_features_out_of_range_is_refused_at_initialisation(fmu_any: str, bad: float) -> None:
    with pytest.raises(FMUError) as e:
        Plant(fmu_any, params={"n_features": bad})
    err = e.value
    assert err.function.endswith("ExitInitializationMode") and err.status == 3  # fmi2Error / fmi3Error
    assert f"n_features = {bad:g}" in str(err) and "must be an integer from 1 to 8" in str(err)


def test_n_features_refused_with_the_raw_fmi2_api(fmu: str) -> None:
    """fmi2ExitInitializationMode returns fmi2Error with the message, and the instance stays in
    InitializationMode: a corrected n_features is accepted."""
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(fmu)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier="Helicopter",
                  instanceName="nf", fmiCallLogger=None)
    f.instantiate(callbacks=None)
    try:
        f.setupExperiment(startTime=0.0)
        f.setReal([vr["n_features"]], [0.0])
        f.enterInitializationMode()
        with pytest.raises(FMICallException) as e:
            f.exitInitializationMode()
        assert e.value.status == 3
        f.setReal([vr["n_features"]], [2.0])
        f.exitInitializationMode()
        assert f.getReal([vr["depth_2"]])[0] > 0 and f.getReal([vr["depth_3"]])[0] == 0.0
        assert list(f.getBoolean([vr["visible"], vr["visible_2"], vr["visible_3"]])) == [True, True, False]
    finally:
        f.terminate()
        f.freeInstance()


# --- single point: bit for bit as before ----------------------------------------------------------


@pytest.mark.parametrize("n_features", [1, 8])
def test_single_point_bit_identical_to_reference(fmu_any: str, n_features: int) -> None:
    """60 s of near-hover inputs at the paper's 2 ms period, paper scenario plant: every step's
    output_vector (states, Euler angles, img_u, img_v, depth, acc, visible) has the SHA-256 of
    the run recorded from main's FMU before the change, and the 1 s samples are equal exactly
    (float.hex); with 1 active point (the default) and with 8."""
    data = json.loads(REFERENCE.read_text())
    rec = data["recorded_with"]
    if (rec["machine"], rec["system"]) != (platform.machine(), platform.system()):
        pytest.skip(f"reference recorded on {rec['machine']} {rec['system']}: bit identity is per platform")
    with Plant(fmu_any, params={"x0": 13.0, "y0": -55.0, "z0": -55.0, "n_features": float(n_features)}) as p:
        out = ref.record(p)
    assert out["names"] == data["names"]
    assert out["samples"] == data["samples"]
    assert out["sha256"] == data["sha256"]
    vis = [float.fromhex(r[-1]) for r in data["samples"]]
    assert 0.0 in vis and 1.0 in vis and math.isfinite(float.fromhex(data["samples"][-1][0]))


def test_simulate_fmu_with_eight_points(fmu_any: str) -> None:
    """FMPy's own simulate_fmu (CS loop and CVode ME with the 40 event indicators) carries the
    new variables; ME agrees with CS."""
    from fmpy import simulate_fmu

    out = [n for names in FEATURE_OUTPUT_NAMES for n in names] + list(FEATURE_VISIBLE_NAMES)
    sv = {"n_features": 8, "u": 4.5 * 9.81, "tau_z": 2.63, "r0": 0.3}
    kw = {"stop_time": 1.0, "output_interval": 0.01, "start_values": sv, "output": out}
    cs = simulate_fmu(fmu_any, fmi_type="CoSimulation", **kw)
    me = simulate_fmu(fmu_any, fmi_type="ModelExchange", relative_tolerance=1e-10, **kw)
    assert (cs["depth_8"] > 0).all() and cs["visible_8"].any()
    idx = np.searchsorted(me["time"], cs["time"] + 1e-12, side="right") - 1
    for n in out:
        if n.startswith("visible"):
            continue
        err = np.abs(cs[n] - me[idx][n]) / np.maximum(1.0, np.abs(cs[n]))
        assert err.max() < 1e-5, n
    default = simulate_fmu(fmu_any, stop_time=0.1, output_interval=0.01, output=["img_u_2", "visible_2", "img_u"])
    assert (default["img_u_2"] == 0.0).all() and not default["visible_2"].any() and (default["img_u"] != 0).all()
