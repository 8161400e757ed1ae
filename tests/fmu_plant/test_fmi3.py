"""Tests of the FMI 3.0 export of the helicopter plant (Helicopter3.fmu, docs/fmi3.md), against
the FMI 2.0 FMU built from the same model.c, variables.py and fmi_common.c.

Both FMUs are the session's (tests/conftest.py: ``fmu`` and ``fmu3``, built by ``ensure_fmu()``
and ``ensure_fmu(fmi_version=3)`` into the session cache). The 3.0 FMU is driven by
fmu_plant.Plant, by FMPy's simulate_fmu (its own CS loop and CVode ME solver) and by FMPy's
low-level fmpy.fmi3 classes for the state-machine and error tests.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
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
    STATE_NAMES,
    FMUError,
    Plant,
    build_fmu,
    ensure_fmu,
    fmu_file_name,
)
from fmu_plant.codegen import N_EVENT_INDICATORS
from fmu_plant.variables import FMI3_EXTRA_VARIABLES, VARIABLES

from tests.fmu_plant.helpers import REAL_OUT, G, M, P, call_symbol, rejected, wiggle


@pytest.fixture(scope="module")
def fmus(fmu: str, fmu3: str) -> dict[int, str]:
    """The session's two FMUs by FMI version."""
    return {2: fmu, 3: fmu3}


def run(plant: Plant, n: int, inputs, h=lambda k: 0.002) -> np.ndarray:  # noqa: ANN001
    """n steps of length h(k) with inputs(k); rows: Real outputs, visible, der(...), time (the
    FMU's own `time` variable in FMI 3.0, the driver's clock in 2.0, which has no such variable)."""
    rows = []
    for k in range(n):
        plant.set_inputs(*(inputs(k) if callable(inputs) else inputs))
        plant.do_step(h(k))
        t = plant.get("time") if plant.fmi_version == 3 else plant.time
        extra = [plant.get("visible"), *(plant.get(f"der({s})") for s in STATE_NAMES), t]
        rows.append(np.r_[plant.outputs_array(), extra])
    return np.array(rows)


# --- build, packaging, model description ---------------------------------------------------------


def test_build_names_and_contents(fmus: dict[int, str]) -> None:
    assert fmu_file_name(2) == "Helicopter.fmu" and fmu_file_name(3) == "Helicopter3.fmu"
    with pytest.raises(ValueError):
        fmu_file_name(1)
    assert Path(fmus[2]).name == "Helicopter.fmu" and Path(fmus[3]).name == "Helicopter3.fmu"
    assert Path(fmus[2]).parent == Path(fmus[3]).parent  # side by side in the one cache folder
    assert fmu_plant.fmi_version_of(fmus[2]) == 2 and fmu_plant.fmi_version_of(fmus[3]) == 3
    with zipfile.ZipFile(fmus[3]) as zf:
        names = set(zf.namelist())
        bd = zf.read("sources/buildDescription.xml").decode()
    assert {"modelDescription.xml", "binaries/x86_64-linux/Helicopter.so", "sources/model.c",
            "sources/fmi_common.c", "sources/fmi3_glue.c", "sources/fmi_common.h",
            "sources/variables_gen.h", "sources/buildDescription.xml"} <= names  # fmt: skip
    assert not any("fmi2" in n or "linux64" in n for n in names)
    assert re.findall(r'SourceFile name="([^"]+)"', bd) == ["model.c", "fmi_common.c", "fmi3_glue.c"]
    with zipfile.ZipFile(fmus[2]) as zf:
        names2 = set(zf.namelist())
    assert "binaries/linux64/Helicopter.so" in names2 and "sources/fmi3_glue.c" not in names2


@pytest.mark.parametrize("version", [2, 3])
def test_validate_fmu_clean(fmus: dict[int, str], version: int) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(fmus[version]) == []


def test_model_description_matches_fmi2(fmus: dict[int, str]) -> None:
    from fmpy import read_model_description

    md2, md3 = read_model_description(fmus[2]), read_model_description(fmus[3])
    assert md3.fmiVersion == "3.0" and md2.fmiVersion == "2.0"
    assert md3.guid != md2.guid  # instantiationToken vs GUID
    v2 = {v.name: v for v in md2.modelVariables}
    v3 = {v.name: v for v in md3.modelVariables}
    assert len(v2) == len(VARIABLES) and set(v3) == set(v2) | {v.name for v in FMI3_EXTRA_VARIABLES}
    for name, a in v2.items():
        b = v3[name]
        assert b.valueReference == a.valueReference, name
        assert (b.causality, b.variability, b.unit) == (a.causality, a.variability, a.unit), name
        assert (b.start is None) == (a.start is None) and (a.start is None or float(b.start) == float(a.start)), name
        assert b.type == {"Real": "Float64", "Boolean": "Boolean"}[a.type], name
        if a.derivative is not None:
            assert b.derivative.name == a.derivative.name
    assert v3["visible"].type == "Boolean" and v3["visible"].variability == "discrete"
    assert v3["time"].causality == "independent" and v3["time"].unit == "s"
    assert not any(v.type == "Clock" or v.clocks for v in md3.modelVariables)  # no clocks
    # same ModelStructure (by value reference)
    assert [d.variable.derivative.name for d in md3.derivatives] == list(STATE_NAMES)
    assert md3.numberOfContinuousStates == 13 and md3.numberOfEventIndicators == N_EVENT_INDICATORS == 40
    assert [u.variable.name for u in md3.eventIndicators] == [v.name for v in FMI3_EXTRA_VARIABLES[1:]]

    def deps(md, unknowns):  # noqa: ANN001, ANN202
        return {u.variable.name: None if u.dependencies is None else sorted(d.name for d in u.dependencies)
                for u in unknowns}  # fmt: skip

    assert deps(md3, md3.outputs) == deps(md2, md2.outputs)
    assert deps(md3, md3.derivatives) == deps(md2, md2.derivatives)
    assert {u.variable.name for u in md3.initialUnknowns} == {u.variable.name for u in md2.initialUnknowns}
    # capability flags, read from the XML itself (FMPy maps only some of the 3.0 names)
    import xml.etree.ElementTree as ET

    with zipfile.ZipFile(fmus[3]) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    assert root.get("numberOfEventIndicators") is None  # an FMI 2.0 attribute, gone in 3.0
    assert root.find("ScheduledExecution") is None
    for kind in (root.find("CoSimulation"), root.find("ModelExchange")):
        assert kind.get("modelIdentifier") == "Helicopter"
        for flag in ("canGetAndSetFMUState", "canSerializeFMUState", "providesDirectionalDerivatives",
                     "providesAdjointDerivatives"):  # fmt: skip
            assert kind.get(flag) == "true", flag
    cs = root.find("CoSimulation")
    assert cs.get("canHandleVariableCommunicationStepSize") == "true" and cs.get("hasEventMode") == "false"


def _fmi3_function_names() -> list[str]:
    import fmpy

    header = (Path(fmpy.__file__).parent / "c-code" / "fmi3Functions.h").read_text()
    return re.findall(r"FMI3_Export\s+fmi3\w+TYPE\s+(fmi3\w+);", header)


def test_every_fmi3_function_exported_and_nothing_else(fmu3: str, tmp_path: Path) -> None:
    names = _fmi3_function_names()
    assert len(names) == 75
    with zipfile.ZipFile(fmu3) as zf:
        zf.extract("binaries/x86_64-linux/Helicopter.so", tmp_path)
    so = tmp_path / "binaries/x86_64-linux/Helicopter.so"
    lib = ctypes.CDLL(str(so))
    for n in names:
        assert hasattr(lib, n), n
    nm = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True)
    if nm.returncode == 0:  # binutils present: no hv_* (model / shared glue) symbol leaks out
        exported = {line.split()[-1] for line in nm.stdout.splitlines() if line.strip()}
        assert exported == set(names)
    assert lib.fmi3GetVersion and ctypes.cast(lib.fmi3GetVersion, ctypes.c_void_p).value


def test_shipped_sources_compile_with_the_strict_flags(fmu3: str, tmp_path: Path) -> None:
    """sources/ (per buildDescription.xml) are complete: they compile and link on their own."""
    from fmu_plant.build import CFLAGS, _compiler, fmi_headers_dir

    with zipfile.ZipFile(fmu3) as zf:
        zf.extractall(tmp_path)
        bd = zf.read("sources/buildDescription.xml").decode()
    src = tmp_path / "sources"
    files = [str(src / f) for f in re.findall(r'SourceFile name="([^"]+)"', bd)]
    out = tmp_path / "rebuilt.so"
    r = subprocess.run([_compiler(), *CFLAGS, f"-I{src}", f"-I{fmi_headers_dir()}", *files, "-o", str(out), "-lm"],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    lib = ctypes.CDLL(str(out))
    lib.fmi3GetVersion.restype = ctypes.c_char_p
    assert lib.fmi3GetVersion() == b"3.0"


def test_ensure_fmu_fmi3_rebuilds_only_when_stale(tmp_path: Path) -> None:
    p = ensure_fmu(tmp_path, fmi_version=3)
    assert p.name == "Helicopter3.fmu" and not (tmp_path / "Helicopter.fmu").exists()
    t0 = p.stat().st_mtime_ns
    assert ensure_fmu(tmp_path, fmi_version=3) == p and p.stat().st_mtime_ns == t0
    os.utime(p, ns=(1_000_000_000, 1_000_000_000))
    assert ensure_fmu(tmp_path, fmi_version=3) == p and p.stat().st_mtime_ns > 1_000_000_000
    with pytest.raises(ValueError):
        build_fmu(tmp_path, fmi_version=4)


def test_ensure_fmu_fmi3_builds_once_into_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ensure_fmu(fmi_version=3) without out_dir: the cache folder of the sources digest, next to
    the 2.0 FMU (file names differ), built once."""
    monkeypatch.setenv(fmu_plant.build.CACHE_ENV, str(tmp_path / "cache"))
    p3 = ensure_fmu(fmi_version=3)
    folder = tmp_path / "cache" / "fmu" / fmu_plant.build.sources_digest()[:20]
    assert p3 == folder / "Helicopter3.fmu" and not (folder / "Helicopter.fmu").exists()
    t0 = p3.stat().st_mtime_ns
    assert ensure_fmu(fmi_version=3) == p3 and p3.stat().st_mtime_ns == t0  # same sources: no rebuild
    p2 = ensure_fmu()
    assert p2 == folder / "Helicopter.fmu" and p3.stat().st_mtime_ns == t0
    from fmpy import read_model_description

    assert read_model_description(str(p3)).fmiVersion == "3.0"
    assert read_model_description(str(p2)).fmiVersion == "2.0"


def test_sources_digest_covers_the_shared_glue_the_fmi3_glue_and_both_headers(monkeypatch: pytest.MonkeyPatch) -> None:
    from fmu_plant import build

    names = {p.name for p in build.inputs_of_build()}
    assert {"model.c", "model.h", "fmi_common.c", "fmi_common.h", "fmi2_glue.c", "fmi3_glue.c"} <= names
    assert {"fmi2Functions.h", "fmi3Functions.h", "fmi3PlatformTypes.h"} <= {p.name for p in build._fmi_headers()}
    d0 = build.sources_digest()
    for changed in ("fmi3_glue.c", "fmi_common.h", "fmi3Functions.h"):
        real = Path.read_bytes

        def read_bytes(self: Path, _n: str = changed) -> bytes:  # one input edited
            return real(self) + (b"/* edit */" if self.name == _n else b"")

        monkeypatch.setattr(Path, "read_bytes", read_bytes)
        assert build.sources_digest() != d0, changed
        monkeypatch.undo()
    assert build.sources_digest() == d0


def test_cli_build_fmi3(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "helivs", "build-fmu", "--fmi", "3", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == tmp_path / "Helicopter3.fmu"
    from fmpy import read_model_description

    assert read_model_description(r.stdout.strip()).fmiVersion == "3.0"
    bad = subprocess.run([sys.executable, "-m", "helivs", "build-fmu", "--fmi", "4", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


# --- FMPy's simulate_fmu ---------------------------------------------------------------------------

SIM_START = {"u": M * G * 1.01, "tau_x": 0.01, "tau_y": -0.02, "tau_z": 2.72, "vx0": 1.0, "r0": 0.1}
SIM_OUT = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v", "depth"]


def test_simulate_fmu_cs_and_me(fmus: dict[int, str]) -> None:
    from fmpy import simulate_fmu

    kw = dict(stop_time=2.0, output_interval=0.01, start_values=SIM_START, output=SIM_OUT + ["visible"])
    cs3 = simulate_fmu(fmus[3], fmi_type="CoSimulation", **kw)
    cs2 = simulate_fmu(fmus[2], fmi_type="CoSimulation", **kw)
    me3 = simulate_fmu(fmus[3], fmi_type="ModelExchange", relative_tolerance=1e-10, **kw)
    assert len(cs3) == 201 and cs3["time"][-1] == pytest.approx(2.0)
    # CS: the same C step as the 2.0 FMU, bit for bit
    for n in SIM_OUT + ["visible", "time"]:
        assert cs3[n].tobytes() == cs2[n].tobytes(), n
    # ME (CVode with event detection on the 5 event indicators) agrees with the CS RK4
    idx = np.searchsorted(me3["time"], cs3["time"] + 1e-12, side="right") - 1
    assert np.abs(me3["time"][idx] - cs3["time"]).max() < 1e-9
    me = me3[idx]
    for n in SIM_OUT:
        err = np.abs(cs3[n] - me[n]) / np.maximum(1.0, np.abs(cs3[n]))
        assert err.max() < (1e-5 if n.startswith("img") else 1e-7), n
    assert np.array_equal(cs3["visible"], me["visible"])
    assert abs(cs3["x"][-1] - cs3["x"][0]) > 1.0 and abs(cs3["psi"][-1]) > 0.1  # it moved


def test_simulate_fmu_me_visible_events_fmi3_like_fmi2(fmus: dict[int, str]) -> None:
    """A yaw spin: the feature leaves and re-enters the image; both ME FMUs see the same events."""
    from fmpy import simulate_fmu

    kw = dict(stop_time=4.0, output_interval=0.01, fmi_type="ModelExchange", relative_tolerance=1e-10,
              start_values={"u": M * G, "r0": 1.5, "c1": 0.0, "c2": 0.0}, output=["psi", "visible", "img_u"])  # fmt: skip
    r3, r2 = simulate_fmu(fmus[3], **kw), simulate_fmu(fmus[2], **kw)
    assert len(set(r3["visible"])) == 2  # the events really happen
    assert len(r3) == len(r2) and np.array_equal(r3["time"], r2["time"])  # same event rows
    assert np.array_equal(r3["visible"], r2["visible"])
    assert np.abs(r3["psi"] - r2["psi"]).max() < 1e-9


# --- the driver: 3.0 == 2.0 ---------------------------------------------------------------------------


@pytest.mark.parametrize("interface", ["cs", "me"])
def test_same_trajectory_as_fmi2_bit_for_bit(fmus: dict[int, str], interface: str) -> None:
    params = {"r0": 1.5, "p0": 0.3, "vx0": 2.0}
    steps = lambda k: 0.002 if k % 7 else 0.0031  # noqa: E731  (variable communication steps)
    out = {}
    for v in (2, 3):
        with Plant(fmus[v], params=params, interface=interface) as p:
            assert p.fmi_version == v
            out[v] = run(p, 1200, wiggle, steps)
    a, b = out[2], out[3]
    assert len(set(a[:, len(REAL_OUT)])) == 2  # visible switched on the way (events exercised)
    assert np.abs(a[-1, :3] - a[0, :3]).max() > 1.0  # it moved
    assert np.abs(a - b).max() == 0.0
    assert a.tobytes() == b.tobytes()


def test_outputs_and_get_time_and_event_indicator_variables(fmu3: str) -> None:
    with Plant(fmu3, params={"psi0": 0.2}, start_time=1.5) as p:
        y = p.outputs()
        assert set(y) == set(OUTPUT_NAMES) and y["visible"] in (0.0, 1.0)
        assert p.get("time") == 1.5
        p.set_inputs(M * G, 0, 0, 0)
        p.do_step(0.25)
        assert p.get("time") == 1.75 == p.time
        # the event-indicator variables are the C event indicators, and decide `visible`
        z = [p.get(v.name) for v in FMI3_EXTRA_VARIABLES[1:]]
        assert z[0] == p.get("depth")
        assert (z[0] > 0 and z[1] >= 0 and z[2] > 0 and z[3] >= 0 and z[4] > 0) == (p.get("visible") == 1.0)
        with pytest.raises(FMUError, match=r"time is the independent variable \(read only\)"):
            p.set("time", 3.0)
        with pytest.raises(FMUError, match=r"ei_depth is an event indicator \(read only\)"):
            p.set("ei_depth", 3.0)
    with Plant(fmu3, interface="me") as me:
        me._read_event_indicators()
        assert list(me._z_buf) == [me.get(v.name) for v in FMI3_EXTRA_VARIABLES[1:]]


# --- state handling ----------------------------------------------------------------------------------


def test_get_set_serialize_state_round_trip_bit_exact(fmus: dict[int, str]) -> None:
    fmu3 = fmus[3]
    with Plant(fmu3) as p:
        run(p, 100, wiggle)
        s = p.get_state()
        t_s = p.time
        a = run(p, 200, lambda k: wiggle(k + 100))
        p.set_state(s)
        assert p.time == t_s
        b = run(p, 200, lambda k: wiggle(k + 100))
        assert a.tobytes() == b.tobytes()
        p.set_state(s)
        blob = p.serialize_state()
    with Plant(fmu3, instance_name="other") as q:
        run(q, 7, (10.0, 0, 0, 0), lambda k: 0.003)
        q.deserialize_state(blob)
        assert q.time == t_s
        c = run(q, 200, lambda k: wiggle(k + 100))
        assert a.tobytes() == c.tobytes()
        with pytest.raises(FMUError, match="fmi3DeserializeFMUState"):
            q.deserialize_state(blob[:-8])  # truncated
    # the 2.0 FMU's states are not states of the 3.0 FMU (and vice versa), though the layout is shared
    with Plant(fmus[2]) as p2, Plant(fmu3) as p3:
        run(p2, 10, wiggle)
        with pytest.raises(FMUError, match="not a serialized state of this FMU"):
            p3.deserialize_state(p2.serialize_state())
        with pytest.raises(FMUError, match="not a serialized state of this FMU"):
            p2.deserialize_state(p3.serialize_state())


def test_me_state_round_trip_and_no_crossing(fmu3: str) -> None:
    with Plant(fmu3, interface="me") as p:
        run(p, 50, wiggle)
        s = p.get_state()
        a = run(p, 50, wiggle)
        p.set_state(s)
        b = run(p, 50, wiggle)
        assert a.tobytes() == b.tobytes()
        with Plant(fmu3, interface="cs") as cs:
            with pytest.raises(FMUError, match="Model Exchange instance given to a Co-Simulation"):
                cs.deserialize_state(p.serialize_state())


def test_reset(fmu3: str) -> None:
    with Plant(fmu3, params={"x0": 1.0}) as p:
        y0 = p.outputs()
        run(p, 100, wiggle)
        p.reset()
        assert p.time == 0.0 and p.outputs() == y0 and p.get("x0") == 1.0 and p.get("u") == 0.0


# --- bad input: the same behaviour as the 2.0 FMU ---------------------------------------------------


@pytest.mark.parametrize(
    "inputs, name",
    [((math.nan, 0, 0, 0), "u"), ((0, math.inf, 0, 0), "tau_x"), ((0, 0, -math.inf, 0), "tau_y"),
     ((0, 0, 0, math.nan), "tau_z")],
)  # fmt: skip
def test_non_finite_inputs_refused(fmu3: str, inputs, name: str) -> None:  # noqa: ANN001
    with Plant(fmu3) as p:
        p.set_inputs(1.0, 0.1, 0.2, 0.3)
        with pytest.raises(FMUError, match=rf"\b{name}\b.*not finite") as ei:
            p.set_inputs(*inputs)
        assert ei.value.function == "fmi3SetFloat64" and ei.value.status == 3
        assert str(ei.value).startswith("fmi3SetFloat64 -> fmi3Error")
        assert (p.get("u"), p.get("tau_x"), p.get("tau_y"), p.get("tau_z")) == (1.0, 0.1, 0.2, 0.3)  # not applied
        p.do_step(0.002)
        assert all(math.isfinite(v) for v in p.outputs().values())


@pytest.mark.parametrize("name, value", [("g", math.nan), ("m", math.inf), ("Rc_33", math.nan), ("h_max", -math.inf)])
def test_non_finite_parameters_refused(fmu3: str, name: str, value: float) -> None:
    with pytest.raises(FMUError, match=rf"\b{name}\b.*not finite") as ei:
        Plant(fmu3, params={name: value})
    assert ei.value.function == "fmi3SetFloat64" and ei.value.status == 3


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
        ({"a_u": -871.0}, r"\ba_u\b"),
        ({"Rc_12": 0.01}, r"\bRc\b.*orthonormal"),
        ({"Rc_22": 1.0}, r"\bRc\b.*det = -1"),  # improper: a reflection
        ({"vx0": 2e4}, r"speed"),
    ],
)
def test_bad_parameters_fail_exit_initialization_mode(fmus: dict[int, str], params: dict, pattern: str) -> None:
    with pytest.raises(FMUError, match=pattern) as e3:
        Plant(fmus[3], params=params)
    assert e3.value.function == "fmi3ExitInitializationMode" and e3.value.status == 3
    with pytest.raises(FMUError) as e2:
        Plant(fmus[2], params=params)
    assert e3.value.messages == e2.value.messages  # word for word the 2.0 FMU's message


def test_inertia_triangle_inequality_warns(fmu3: str) -> None:
    with pytest.warns(RuntimeWarning, match="triangle inequality"):
        with Plant(fmu3, params={"Izz": 0.5}) as p:
            p.do_step(0.002)


@pytest.mark.parametrize(
    "inputs, pattern",
    [((0.0, 5e4, 0.0, 0.0), r"body rate \|\(p, q, r\)\|"), ((2e6, 0.0, 0.0, 0.0), r"speed \|\(vx, vy, vz\)\|")],
)
def test_divergence_error_state_keeps_step_start(fmu3: str, inputs, pattern: str) -> None:  # noqa: ANN001
    with Plant(fmu3, params={"c1": 0.0, "c2": 0.0}) as p:
        run(p, 3, (M * G, 0, 0, 0))
        saved = p.get_state()
        before = p.outputs()
        p.set_inputs(*inputs)
        with pytest.raises(FMUError, match=pattern) as ei:
            for _ in range(2000):
                last_good = (p.time, p.outputs())
                p.do_step(0.01)
        assert ei.value.function == "fmi3DoStep" and ei.value.status == 3
        # the state of the start of the failed step is kept; lastSuccessfulTime says so
        assert p.outputs() == last_good[1] and p.get("time") == last_good[0]
        assert p._last_time.value == last_good[0]
        with pytest.raises(FMUError, match=r"illegal call in state Error \(FMI 3.0 state machine\)"):
            p.do_step(0.01)
        p.set_state(saved)  # recovers
        assert p.outputs() == before
        p.set_inputs(M * G, 0, 0, 0)
        p.do_step(0.01)
        p.reset()
        assert p.outputs()["z"] == P["z0"] and p.time == 0.0


def test_me_non_finite_state_refused(fmu3: str) -> None:
    with Plant(fmu3, interface="me") as p:
        x = p.continuous_states()
        assert x[2] == P["z0"] and x[6] == 1.0
        x[4] = math.nan
        with pytest.raises(FMUError, match=r"fmi3SetContinuousStates: state vy = nan is not finite"):
            p.set_continuous_states(x)


# --- derivatives -------------------------------------------------------------------------------------


@pytest.mark.parametrize("interface", ["cs", "me"])
def test_directional_derivatives_equal_fmi2(fmus: dict[int, str], interface: str) -> None:
    ders = [f"der({s})" for s in STATE_NAMES]
    unknowns = ders + ["img_u", "img_v", "depth", "acc_z", "phi"]
    knowns = list(INPUT_NAMES) + list(STATE_NAMES)
    params = {"phi0": 0.1, "theta0": -0.2, "p0": 0.3, "r0": -0.4}
    J = {}
    for v in (2, 3):
        with Plant(fmus[v], params=params, interface=interface) as p:
            run(p, 20, wiggle)
            J[v] = p.jacobian(unknowns, knowns)
    assert np.abs(J[3]).max() > 1.0 and np.count_nonzero(J[3]) > 40  # a real Jacobian
    assert J[3].tobytes() == J[2].tobytes()
    i = STATE_NAMES.index("p")
    assert J[3][i, 1] == pytest.approx(P["l1"] / P["Ixx"], rel=1e-8)  # d p' / d tau_x


def _raw3(fmu: str, kind: str = "cs", **instantiate_kw):  # noqa: ANN202
    """A bare FMPy FMI 3.0 instance (no driver) and the list of its log messages."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Model, FMU3Slave

    md = read_model_description(fmu)
    log: list[str] = []
    cls = FMU3Slave if kind == "cs" else FMU3Model
    f = cls(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier="Helicopter", instanceName="raw")
    f.instantiate(logMessage=lambda env, status, cat, msg: log.append(msg.decode()), **instantiate_kw)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return f, log, vr




def test_adjoint_derivatives(fmu3: str) -> None:
    f, log, vr = _raw3(fmu3, "me")
    try:
        f.setFloat64([vr["phi0"], vr["p0"], vr["u"]], [0.2, 0.5, 40.0])
        f.enterInitializationMode()
        f.exitInitializationMode()
        unknowns = [vr[f"der({s})"] for s in STATE_NAMES] + [vr["img_u"], vr["depth"]]
        knowns = [vr[n] for n in INPUT_NAMES] + [vr[s] for s in STATE_NAMES]
        J = np.array([f.getDirectionalDerivative(unknowns, [k], [1.0]) for k in knowns]).T
        rng = np.random.default_rng(3)
        seed = rng.normal(size=len(unknowns))
        adj = np.array(f.getAdjointDerivative(unknowns, knowns, list(seed), nSensitivity=len(knowns)))
        assert np.abs(adj - seed @ J).max() < 1e-12 * max(1.0, np.abs(seed @ J).max())
        for i in range(len(unknowns)):  # unit seeds: exactly the rows of the directional Jacobian
            e = [0.0] * len(unknowns)
            e[i] = 1.0
            assert f.getAdjointDerivative(unknowns, knowns, e, nSensitivity=len(knowns)) == list(J[i])
        assert "nSeed" in rejected(log, lambda: f.getAdjointDerivative(unknowns, knowns, [1.0], nSensitivity=len(knowns)))
        assert "not a Real output" in rejected(log, lambda: f.getAdjointDerivative([vr["m"]], knowns, [1.0], nSensitivity=len(knowns)))
    finally:
        f.freeInstance()


# --- FMI 3.0 state machine and API details -----------------------------------------------------------




def test_state_machine_cs(fmu3: str) -> None:
    f, log, vr = _raw3(fmu3, "cs")
    try:
        assert "illegal call in state Instantiated (FMI 3.0 state machine)" in rejected(log, lambda: f.doStep(0.0, 0.002))
        assert "illegal call" in rejected(log, lambda: f.getFloat64([vr["z"]]))
        assert "illegal call" in rejected(log, f.exitInitializationMode)
        assert "stopTime" in rejected(log, lambda: f.enterInitializationMode(startTime=1.0, stopTime=0.5))
        f.setFloat64([vr["m"]], [5.0])  # parameters may be set before initialisation
        f.enterInitializationMode(startTime=0.0)
        assert "illegal call" in rejected(log, lambda: f.enterInitializationMode(startTime=0.0))
        assert "illegal call in state InitializationMode" in rejected(log, lambda: f.doStep(0.0, 0.002))
        assert f.getFloat64([vr["m"], vr["time"]]) == [5.0, 0.0]
        f.setFloat64([vr["m"]], [4.5])
        f.exitInitializationMode()  # -> StepMode (hasEventMode = false)
        assert "m is fixed" in rejected(log, lambda: f.setFloat64([vr["m"]], [5.0]))
        assert "fmi3ExitInitializationMode" in log[-1]
        assert "read only" in rejected(log, lambda: f.setFloat64([vr["z"]], [0.0]))
        assert "read only" in rejected(log, lambda: f.setBoolean([vr["visible"]], [True]))
        assert "not the value reference of a Float64" in rejected(log, lambda: f.getFloat64([99999]))
        assert "not the value reference of a Boolean" in rejected(log, lambda: f.getBoolean([vr["z"]]))
        assert "nValues" in rejected(log, lambda: f.getFloat64([vr["z"]], nValues=2))
        # ME / event-mode functions on a CS instance
        assert "illegal call in state StepMode" in rejected(log, f.enterEventMode)
        assert "illegal call in state StepMode" in rejected(log, f.enterStepMode)
        assert "illegal call in state StepMode" in rejected(log, f.updateDiscreteStates)
        assert "currentCommunicationPoint" in rejected(log, lambda: f.doStep(1.0, 0.002))
        assert "invalid" in rejected(log, lambda: f.doStep(0.0, -0.002))
        assert f.doStep(0.0, 0.002) == (False, False, False, 0.002)  # no event, no early return
        assert f.getFloat64([vr["time"]]) == [0.002] and f.getFloat64([vr["m"]]) == [4.5]
        # variable types the model has none of, features it does not declare
        assert f.getInt32([]) == [] and "no Int32 variables" in rejected(log, lambda: f.getInt32([vr["z"]]))
        one_vr, one_d, one_q = (ctypes.c_uint * 1)(0), (ctypes.c_double * 1)(), (ctypes.c_int * 1)()
        assert "no clocks" in rejected(log, lambda: f.getIntervalDecimal(one_vr, one_d, one_q))
        assert "structural parameters" in rejected(log, f.enterConfigurationMode)
        n_dep = ctypes.c_size_t()
        assert "providesPerElementDependencies" in rejected(
            log, lambda: call_symbol(f, "fmi3GetNumberOfVariableDependencies", ctypes.c_uint(vr["z"]), ctypes.byref(n_dep)))
        assert "providesEvaluateDiscreteStates" in rejected(log, lambda: f.fmi3EvaluateDiscreteStates(f.component))
        assert "maxOutputDerivativeOrder" in rejected(log, lambda: f.getOutputDerivatives([vr["z"]], [1]))
        assert "only for Model Exchange" in rejected(log, lambda: call_symbol(f, "fmi3GetNumberOfContinuousStates", ctypes.byref(ctypes.c_size_t())))
        f.terminate()
        assert "illegal call in state Terminated" in rejected(log, lambda: f.doStep(0.002, 0.002))
        assert f.getFloat64([vr["z"]])[0] > -55.0  # getting is still allowed
        f.reset()
        assert "illegal call" in rejected(log, lambda: f.getFloat64([vr["z"]]))  # back to Instantiated
    finally:
        f.freeInstance()


def test_state_machine_me(fmu3: str) -> None:
    f, log, vr = _raw3(fmu3, "me")
    try:
        x = (ctypes.c_double * 13)()
        z = (ctypes.c_double * N_EVENT_INDICATORS)()  # 5 per feature point
        assert f.getNumberOfContinuousStates() == 13 and f.getNumberOfEventIndicators() == N_EVENT_INDICATORS
        assert "illegal call" in rejected(log, f.enterContinuousTimeMode)
        f.enterInitializationMode(startTime=2.0)
        f.exitInitializationMode()  # -> EventMode
        assert "illegal call in state EventMode" in rejected(log, lambda: f.setContinuousStates(x, 13))
        assert "illegal call" in rejected(log, lambda: f.completedIntegratorStep())
        assert "illegal call in state EventMode" in rejected(
            log, lambda: call_symbol(f, "fmi3DoStep", ctypes.c_double(0.0), ctypes.c_double(0.1), ctypes.c_bool(True),
                              None, None, None, None))  # fmt: skip
        assert f.updateDiscreteStates() == (False, False, False, False, False, 0.0)
        f.enterContinuousTimeMode()
        assert "illegal call in state ContinuousTimeMode" in rejected(log, f.updateDiscreteStates)
        assert "m is fixed" in rejected(log, lambda: f.setFloat64([vr["m"]], [1.0]))
        f.getContinuousStates(x, 13)
        assert x[2] == -55.0 and x[6] == 1.0 and f.getFloat64([vr["time"]]) == [2.0]
        f.setTime(2.5)
        x[0] = 20.0
        f.setContinuousStates(x, 13)
        assert f.getFloat64([vr["x"], vr["time"]]) == [20.0, 2.5]
        f.getEventIndicators(z, N_EVENT_INDICATORS)
        assert list(z) == f.getFloat64([vr[v.name] for v in FMI3_EXTRA_VARIABLES[1:]])
        assert f.completedIntegratorStep() == (False, False)
        assert "nx = 12" in rejected(log, lambda: f.setContinuousStates(x, 12))
        assert "ni = 4" in rejected(log, lambda: f.getEventIndicators(z, 4))
        f.enterEventMode()
        f.updateDiscreteStates()
        f.terminate()
    finally:
        f.freeInstance()


def test_instantiation_refusals(fmu3: str) -> None:
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3ScheduledExecution, FMU3Slave

    md = read_model_description(fmu3)
    d = extract(fmu3)
    log: list[str] = []

    def logger(env, status, cat, msg):  # noqa: ANN001, ANN202
        log.append(msg.decode())

    with pytest.raises(Exception, match="Failed to instantiate"):  # hasEventMode = false
        FMU3Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="Helicopter", instanceName="a").instantiate(
            eventModeUsed=True, logMessage=logger)  # fmt: skip
    assert "eventModeUsed" in log[-1]
    with pytest.raises(Exception, match="Failed to instantiate"):
        FMU3Slave(guid="{not-the-token}", unzipDirectory=d, modelIdentifier="Helicopter", instanceName="a").instantiate(
            logMessage=logger)  # fmt: skip
    assert "instantiationToken" in log[-1]
    with pytest.raises(Exception, match="Failed to instantiate"):
        FMU3Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="Helicopter", instanceName="a").instantiate(
            requiredIntermediateVariables=[0], logMessage=logger)  # fmt: skip
    assert "intermediate" in log[-1]
    with pytest.raises(Exception, match="Failed to instantiate"):
        FMU3ScheduledExecution(guid=md.guid, unzipDirectory=d, modelIdentifier="Helicopter", instanceName="a").instantiate(
            logMessage=logger)  # fmt: skip
    assert "Model Exchange and Co-Simulation only" in log[-1]


def test_debug_logging(fmu3: str) -> None:
    f, log, vr = _raw3(fmu3, "cs", loggingOn=True)
    try:
        assert any("Co-Simulation instance 'raw' created" in m for m in log)
        f.enterInitializationMode()
        f.exitInitializationMode()
        assert any("left InitializationMode -> StepMode" in m for m in log)
        f.setDebugLogging(False, [])
        del log[:]
        f.reset()
        assert log == []
        assert "unknown log category 'nope'" in rejected(log, lambda: f.setDebugLogging(True, ["nope"]))
        # FMI 3.0 messages are plain text: a '%' is not escaped (FMI 2.0 escapes it)
        f.enterInitializationMode()
        f.exitInitializationMode()
        assert "%" not in rejected(log, lambda: f.setFloat64([vr["u"]], [math.nan]))
    finally:
        f.freeInstance()


def test_two_instances_do_not_interfere(fmu3: str) -> None:
    def alone(params: dict, inputs) -> np.ndarray:  # noqa: ANN001
        with Plant(fmu3, params=params) as p:
            return run(p, 150, inputs)

    pa, pb = {"m": 4.5}, {"m": 6.0, "x0": 0.0, "r0": 0.5}
    ib = lambda k: (60.0, 0.01, -0.01, 3.0)  # noqa: E731
    ra, rb = alone(pa, wiggle), alone(pb, ib)
    with Plant(fmu3, params=pa, instance_name="a") as a, Plant(fmu3, params=pb, instance_name="b") as b:
        ya, yb = [], []
        for k in range(150):
            a.set_inputs(*wiggle(k))
            b.set_inputs(*ib(k))
            b.do_step(0.002)
            a.do_step(0.002)
            ya.append(np.r_[a.outputs_array(), a.get("visible"), *(a.get(f"der({s})") for s in STATE_NAMES), a.time])
            yb.append(np.r_[b.outputs_array(), b.get("visible"), *(b.get(f"der({s})") for s in STATE_NAMES), b.time])
        assert np.array(ya).tobytes() == ra.tobytes()
        assert np.array(yb).tobytes() == rb.tobytes()


def test_package_api(tmp_path: Path) -> None:
    assert fmu_plant.fmu_file_name is fmu_file_name
    not_an_fmu = tmp_path / "x.fmu"
    not_an_fmu.write_bytes(b"PK but not really")
    for bad in (not_an_fmu, tmp_path / "missing.fmu"):
        with pytest.raises(ValueError, match="not an FMU"):
            fmu_plant.fmi_version_of(bad)
    assert [v.vr for v in FMI3_EXTRA_VARIABLES] == list(range(len(VARIABLES), len(VARIABLES) + 1 + N_EVENT_INDICATORS))
