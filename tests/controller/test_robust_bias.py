"""The robust variant's bias rejection (RobustOptions.image_integral_s, derotate_track_s,
bias_gate_px): an autopilot's state estimate is biased (ArduPilot SITL, measured: roll/pitch
+0.06..0.09 deg, velocity 1.5 cm/s), and a proportional image loop with absolute de-rotation then
settles several pixels off y_d. Fed the same constant bias in the FMU loop, the proportional loop
plateaus; the PI loop with a tracked tilt reference converges below 1 px."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller import make_controller
from controller.types import Measurement
from fmu_plant import Plant
from run_core.scenario import load_scenario

#: the biases measured through ArduPilot SITL (docs/sitl.md): EKF minus truth
BIAS_EULER_RAD = np.array([1.1e-3, 1.6e-3, 0.0])
BIAS_VEL_MPS = np.array([-0.015, 0.014, 0.0])


def _fly(fmu: str, bias_rejection: bool, duration_s: float = 60.0) -> np.ndarray:
    sc = load_scenario("robust-autopilot")
    ro = sc.controller_cfg.robust
    if not bias_rejection:
        ro = dataclasses.replace(ro, image_integral_s=0.0, derotate_track_s=0.0)
    ctrl = make_controller(dataclasses.replace(sc.controller_cfg, robust=ro))
    h, yd, errs = sc.period_s, sc.targets.y_d, []
    with Plant(fmu, sc.plant_params) as p:
        for k in range(int(round(duration_s / h)) + 1):
            o = p.outputs()
            errs.append(math.hypot(o["img_u"] - yd[0], o["img_v"] - yd[1]))
            m = Measurement(t=k * h, pos_ned=np.array([o["x"], o["y"], o["z"]]),
                            vel_ned=np.array([o["vx"], o["vy"], o["vz"]]) + BIAS_VEL_MPS,
                            euler=np.array([o["phi"], o["theta"], o["psi"]]) + BIAS_EULER_RAD,
                            rates_body=np.array([o["p"], o["q"], o["r"]]),
                            pixel=np.array([o["img_u"], o["img_v"]]) if o["visible"] > 0.5 else None)
            c = ctrl.step(k * h, m)
            p.set_inputs(c.u, *(float(v) for v in c.tau))
            p.do_step(h)
    return np.array(errs)


def test_robust_scenario_turns_bias_rejection_on():
    ro = load_scenario("robust-autopilot").controller_cfg.robust
    assert ro.image_integral_s > 0 and ro.derotate_track_s > 0 and ro.bias_gate_px > 0
    assert load_scenario("paper").controller_cfg.robust.image_integral_s == 0.0   # default off


@pytest.mark.slow
def test_a_biased_estimate_plateaus_without_and_converges_with_bias_rejection(fmu):
    plain, rejecting = _fly(fmu, False), _fly(fmu, True)
    h = load_scenario("robust-autopilot").period_s
    assert plain[-int(10 / h):].min() > 3.0                 # stuck several pixels off y_d
    assert rejecting[-int(10 / h):].max() < 1.0             # < 1 px over the last 10 s
