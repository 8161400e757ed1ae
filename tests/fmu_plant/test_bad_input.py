"""Bad input to the FMU: non-finite values, bad parameters, divergence, the FMI state machine."""

from __future__ import annotations

import math

import pytest

from fmu_plant import (
    FMUError,
    Plant,
)


from tests.fmu_plant.helpers import *  # noqa: F403 - reference math and constants


@pytest.mark.parametrize(
    "inputs, name",
    [((math.nan, 0, 0, 0), "u"), ((0, math.inf, 0, 0), "tau_x"), ((0, 0, -math.inf, 0), "tau_y"),
     ((0, 0, 0, math.nan), "tau_z")],
)  # fmt: skip
def test_non_finite_inputsrejected(fmu: str, inputs, name: str) -> None:  # noqa: ANN001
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
def test_bad_parametersrejected(fmu: str, params: dict, pattern: str) -> None:
    with pytest.raises(FMUError, match=pattern) as ei:
        Plant(fmu, params=params)
    assert ei.value.function == "fmi2ExitInitializationMode" and ei.value.status == 3


@pytest.mark.parametrize("name, value", [("g", math.nan), ("m", math.inf), ("Rc_33", math.nan), ("feat_x", -math.inf)])
def test_non_finite_parametersrejected(fmu: str, name: str, value: float) -> None:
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
def test_diverging_staterejected(fmu: str, inputs, pattern: str) -> None:  # noqa: ANN001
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


def test_me_non_finite_staterejected(fmu: str) -> None:
    with Plant(fmu, interface="me") as p:
        x = p.continuous_states()
        x[4] = math.nan
        with pytest.raises(FMUError, match=r"state vy = nan is not finite"):
            p.set_continuous_states(x)


# --- FMI state machine ------------------------------------------------------------------------------


def _raw(fmu: str, kind: str = "cs"):  # noqa: ANN202
    """A bare FMPy instance (no driver) and a list collecting its log messages."""
    from fmpy import calloc, extract, free, read_model_description
    from fmpy.fmi2 import (
        FMU2Model,
        FMU2Slave,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )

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






def test_wrong_state_calls_rejected_cs(fmu: str) -> None:
    f, log, vr = _raw(fmu, "cs")
    try:
        assert "illegal call in state Instantiated" in rejected(log, lambda: f.doStep(0.0, 0.002))
        assert "illegal call" in rejected(log, lambda: f.getReal([vr["z"]]))
        assert "illegal call" in rejected(log, f.exitInitializationMode)
        f.setupExperiment(startTime=0.0)
        f.setReal([vr["m"]], [5.0])  # parameters may be set before initialisation
        f.enterInitializationMode()
        assert "illegal call" in rejected(log, f.enterInitializationMode)
        assert "illegal call" in rejected(log, lambda: f.setupExperiment(startTime=0.0))
        assert "illegal call in state InitializationMode" in rejected(log, lambda: f.doStep(0.0, 0.002))
        f.setReal([vr["m"]], [4.5])  # ... and in initialization mode
        f.exitInitializationMode()
        assert "m is fixed" in rejected(log, lambda: f.setReal([vr["m"]], [5.0]))
        assert "read only" in rejected(log, lambda: f.setReal([vr["z"]], [0.0]))
        assert "read only" in rejected(log, lambda: f.setBoolean([vr["visible"]], [True]))
        assert "not the value reference" in rejected(log, lambda: f.getReal([99999]))
        # an ME function on a CS instance: StepComplete is no ME state
        assert "illegal call in state StepComplete" in rejected(log, lambda: call_symbol(f, "fmi2EnterEventMode"))
        assert "currentCommunicationPoint" in rejected(log, lambda: f.doStep(1.0, 0.002))
        assert "invalid" in rejected(log, lambda: f.doStep(0.0, -0.002))
        f.doStep(0.0, 0.002)
        assert f.getReal([vr["m"]]) == [4.5]
        f.terminate()
        assert "illegal call in state Terminated" in rejected(log, lambda: f.doStep(0.002, 0.002))
        assert f.getReal([vr["z"]])[0] > -55.0  # getting is still allowed
        f.reset()
        assert "illegal call" in rejected(log, lambda: f.getReal([vr["z"]]))  # back to Instantiated
    finally:
        f.freeInstance()


def test_wrong_state_calls_rejected_me(fmu: str) -> None:
    import ctypes

    f, log, vr = _raw(fmu, "me")
    try:
        x = (ctypes.c_double * 13)()
        f.setupExperiment(startTime=0.0)
        assert "illegal call" in rejected(log, f.enterContinuousTimeMode)
        f.enterInitializationMode()
        f.exitInitializationMode()  # -> EventMode
        assert "illegal call in state EventMode" in rejected(log, lambda: f.setContinuousStates(x, 13))
        assert "illegal call" in rejected(log, lambda: f.completedIntegratorStep())
        assert "illegal call in state EventMode" in rejected(
            log, lambda: call_symbol(f, "fmi2DoStep", ctypes.c_double(0.0), ctypes.c_double(0.1), ctypes.c_int(1))
        )
        f.newDiscreteStates()
        f.enterContinuousTimeMode()
        assert "illegal call in state ContinuousTimeMode" in rejected(log, f.newDiscreteStates)
        assert "m is fixed" in rejected(log, lambda: f.setReal([vr["m"]], [1.0]))
        f.getContinuousStates(x, 13)
        assert x[2] == -55.0 and x[6] == 1.0
        f.setContinuousStates(x, 13)
        assert "nx = 12" in rejected(log, lambda: f.setContinuousStates(x, 12))
        f.terminate()
    finally:
        f.freeInstance()
