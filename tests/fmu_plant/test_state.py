"""FMU state handling: get/set/serialize, reset, independent instances."""

from __future__ import annotations


import numpy as np
import pytest

from fmu_plant import (
    FMUError,
    Plant,
)


from tests.fmu_plant.helpers import *  # noqa: F403 - reference math and constants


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
