"""Controller API: construction rules, commands, state handling, estimator plumbing."""
import dataclasses
import math

import numpy as np

from run_core.scenario import camera_from_params
import pytest

from controller import (
    ControllerConfig,
    EstimatorOptions,
    VehicleModel,
    make_controller,
)
from controller import camera_model as cm
from controller import scenario_camera as sc
from controller.types import Command, Measurement

CAM = camera_from_params()


def meas(t=0.0, pos=(13.0, -55.0, -55.0), vel=(0.0, 0.0, 0.0), eul=(0.0, 0.0, 0.0),
         w=(0.0, 0.0, 0.0), pixel="auto"):
    from controller.backstepping import euler_to_R
    if pixel == "auto":
        pixel, _ = cm.project(CAM.N(), CAM.feature, euler_to_R(*eul), np.array(pos))
    return Measurement(t=t, pos_ned=np.array(pos, float), vel_ned=np.array(vel, float),
                       euler=np.array(eul, float), rates_body=np.array(w, float), pixel=pixel)


def cfg_for(variant, **kw):
    return ControllerConfig(variant=variant, theta0=sc.initial_theta(CAM, "uniform_low"),
                            true_camera=CAM if variant == "ibvs-calibrated" else None, **kw)


def test_vehicle_defaults():
    v = VehicleModel()
    mg = 4.5 * 9.81
    assert v.c1 == pytest.approx(1.5 * 0.00445 * math.sqrt(mg))
    assert v.c2 == pytest.approx(0.00445 * mg ** 1.5 + 0.63 - v.c1 * mg)
    assert np.allclose(v.P, [[0.232, 0, -0.0567], [0, 0.232, 0], [0, 0, 0.735]])


@pytest.mark.parametrize("variant", ["paper", "paper-noadapt", "robust"])
def test_true_camera_refused_except_calibrated(variant):
    with pytest.raises(ValueError):
        make_controller(dataclasses.replace(cfg_for(variant), true_camera=CAM))


def _holds_camera(obj, depth=0):
    if isinstance(obj, sc.Camera):
        return True
    if depth > 3:
        return False
    if isinstance(obj, dict):
        return any(_holds_camera(v, depth + 1) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_holds_camera(v, depth + 1) for v in obj)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return any(_holds_camera(v, depth + 1) for v in vars(obj).values())
    return False


@pytest.mark.parametrize("variant", ["paper", "paper-noadapt", "robust"])
def test_only_theta0_reaches_uncalibrated_controllers(variant):
    c = make_controller(cfg_for(variant))
    c.step(0.0, meas())
    assert not _holds_camera(c)
    assert np.allclose(cm.to39(c.diagnostics()["theta_hat"]),
                       cm.to39(sc.initial_theta(CAM, "uniform_low")))


def test_calibrated_uses_true_theta():
    c = make_controller(cfg_for("ibvs-calibrated"))
    assert np.allclose(c.theta, cm.to39(sc.theta_true(CAM)))
    with pytest.raises(ValueError):
        make_controller(dataclasses.replace(cfg_for("ibvs-calibrated"), true_camera=None))


@pytest.mark.parametrize("variant", ["paper", "paper-noadapt", "ibvs-calibrated", "robust"])
@pytest.mark.parametrize("mode", ["torque", "rate"])
def test_command_finite_and_hover_start(variant, mode):
    c = make_controller(cfg_for(variant, mode=mode))
    cmd = c.step(0.0, meas())
    assert isinstance(cmd, Command)
    assert cmd.u == pytest.approx(4.5 * 9.81)
    assert cmd.tau.shape == (3,) and cmd.rates_sp.shape == (3,)
    for k in range(1, 50):
        cmd = c.step(0.002 * k, meas(t=0.002 * k, vel=(0.1, -0.2, 0.05), eul=(0.02, -0.03, 0.01),
                                     w=(0.01, 0.02, -0.01)))
        assert np.all(np.isfinite(cmd.tau)) and np.all(np.isfinite(cmd.rates_sp))
        assert math.isfinite(cmd.u)
    d = c.diagnostics()
    for key in ("theta_hat", "theta_hat_norm", "e_norm", "image_error_px", "delta4_norm"):
        assert key in d


def test_dynamic_extension_integration_and_reset():
    c = make_controller(cfg_for("paper-noadapt"))
    c.step(0.0, meas())
    u, du, ddu = c.u, c.du, c.ddu
    assert ddu != 0.0
    c.step(0.004, meas(t=0.004))
    assert c.u == pytest.approx(u + du * 0.004 + 0.5 * ddu * 0.004 ** 2)
    assert c.du == pytest.approx(du + ddu * 0.004)
    c.reset()
    a = c.step(0.0, meas())
    b = make_controller(cfg_for("paper-noadapt")).step(0.0, meas())
    assert np.allclose(a.tau, b.tau) and a.u == b.u


def test_adaptation_on_off():
    for variant, moves in (("paper", True), ("paper-noadapt", False)):
        c = make_controller(cfg_for(variant))
        th0 = c.theta.copy()
        for k in range(20):
            c.step(0.002 * k, meas(t=0.002 * k, pos=(13.0 - 0.01 * k, -55.0, -55.0),
                                   vel=(-1.0, 0.0, 0.0)))
        assert (not np.allclose(c.theta, th0)) == moves
        if variant == "paper":
            assert c.theta[cm.I_N33] == 1.0                  # 38 parameters: n33 stays fixed


def test_image_store_policies():
    for policy, expect_first in (("first", 0.0), ("sliding", 0.5)):
        c = make_controller(cfg_for("paper", estimator=EstimatorOptions(
            image_policy=policy, n_images=4, image_period=0.5)))
        for k in range(0, 1001):
            t = 0.002 * k
            c.step(t, meas(t=t, pos=(13.0 - 0.5 * t, -55.0, -55.0), vel=(-0.5, 0.0, 0.0)))
        assert len(c.store.Ws) == 4
        assert c.store.times[0] == pytest.approx(expect_first)


def test_39_parameter_mode_runs():
    th0 = sc.initial_theta(CAM, "uniform_low", n_params=39)
    c = make_controller(ControllerConfig(variant="paper", theta0=th0,
                                         estimator=EstimatorOptions(n_params=39)))
    for k in range(10):
        c.step(0.002 * k, meas(t=0.002 * k, vel=(-1.0, 0.0, 0.0)))
    assert c.diagnostics()["theta_hat"].size == 39


def test_unknown_options_rejected():
    with pytest.raises(ValueError):
        make_controller(dataclasses.replace(cfg_for("paper"), variant="nope"))
    with pytest.raises(ValueError):
        make_controller(cfg_for("paper", estimator=EstimatorOptions(lambda_mode="x")))


def test_warm_up_leaves_the_controller_as_new():
    """warm_up() runs the kernels and resets: the same commands as a controller never warmed."""
    from run_core.direct import measurement_from_outputs
    from run_core.scenario import load_scenario
    from fmu_plant import Plant, ensure_fmu
    for name in ("paper", "robust"):
        sc = load_scenario(name)
        a, b = make_controller(sc.controller_cfg), make_controller(sc.controller_cfg)
        b.warm_up()
        with Plant(ensure_fmu(), sc.plant_params) as p:
            for k in range(600):
                m = measurement_from_outputs(p.outputs(), k * 0.002)
                ca, cb = a.step(k * 0.002, m), b.step(k * 0.002, m)
                assert ca.u == cb.u and (ca.tau == cb.tau).all()
                assert np.array_equal(a.trace(), b.trace(), equal_nan=True)
                p.set_inputs(ca.u, *ca.tau)
                p.do_step(0.002)


def test_warm_up_leaves_the_several_point_controllers_as_new():
    """The several-point laws' warm_up() (run by a controller process before its first state)
    steps and resets: the same commands and targets as a controller never warmed."""
    from controller.types import MEASUREMENT_LAYOUT
    from fmu_plant import Plant, ensure_fmu
    from run_core.scenario import build_scenario, read_document, resolve_path
    for variant in ("partitioned", "paper-points", "ibvs-calibrated-points"):
        d = read_document(resolve_path("partitioned"))
        d["controller"]["variant"] = variant
        sc = build_scenario(d, "partitioned.toml")
        a, b = make_controller(sc.controller_cfg), make_controller(sc.controller_cfg)
        b.warm_up()
        with Plant(ensure_fmu(), sc.plant_params) as p:
            idx = [p.output_vector_names.index(n) for n in MEASUREMENT_LAYOUT]
            for k in range(300):
                z = p.output_vector()[idx]
                px, depth, vis = p.features()
                ca = a.step_points(k * 0.002, z, px, depth, vis)
                cb = b.step_points(k * 0.002, z, px, depth, vis)
                assert ca.u == cb.u and (ca.tau == cb.tau).all(), (variant, k)
                assert (a.z_bar, a.psi_bar) == (b.z_bar, b.psi_bar)
                p.set_inputs(ca.u, *ca.tau)
                p.do_step(0.002)
