"""Codec and dialect: round trips through real pymavlink frames, setpoint validation, ids."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.types import MEASUREMENT_LAYOUT, Command, pack_measurement
from mavlink_bridge.controller_node import measurement_of
from mavlink_bridge import codec, dialect
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport

mav = codec.mav
LIMITS = codec.SetpointLimits()
VEHICLE = (1, 1)
OUTPUTS = dict(x=13.1, y=-55.2, z=-54.9, vx=0.11, vy=-0.2, vz=0.03, phi=0.01, theta=-0.02, psi=0.3,
               p=0.001, q=-0.002, r=0.003, img_u=301.7, img_v=211.3, visible=1.0)


def f32(v):
    return float(np.float32(v))


@pytest.fixture()
def pair():
    a, b = MemoryTransport.pair()
    with Link(a, LinkConfig(1, 1)) as plant, Link(b, LinkConfig(1, 191)) as ctrl:
        yield plant, ctrl


def test_state_round_trip_is_float32_of_the_outputs(pair):
    plant, ctrl = pair
    plant.send(*codec.state_messages(OUTPUTS, 12.346))
    att, pos, feat = ctrl.poll(1.0)
    m = codec.measurement(att, pos, feat)
    assert m.t == 12.346
    assert att.time_boot_ms == 12346 and feat.time_usec == 12346000
    o = OUTPUTS
    assert list(m.pos_ned) == [f32(o["x"]), f32(o["y"]), f32(o["z"])]
    assert list(m.vel_ned) == [f32(o["vx"]), f32(o["vy"]), f32(o["vz"])]
    assert list(m.euler) == [f32(o["phi"]), f32(o["theta"]), f32(o["psi"])]
    assert list(m.rates_body) == [f32(o["p"]), f32(o["q"]), f32(o["r"])]
    assert list(m.pixel) == [f32(o["img_u"]), f32(o["img_v"])]
    assert plant.rejected == ctrl.rejected == 0


def test_invisible_feature_gives_no_pixel(pair):
    plant, ctrl = pair
    plant.send(*codec.state_messages({**OUTPUTS, "visible": 0.0}, 1.0))
    assert codec.measurement(*ctrl.poll(1.0)).pixel is None


@pytest.mark.parametrize("visible", [1.0, 0.0])
def test_pack_state_is_the_packed_measurement(pair, visible):
    """The controller node's fast path (pack_state) holds what measurement + pack_measurement
    give, NaN pixel and all, and the node's fallback (measurement_of) gives the Measurement back."""
    plant, ctrl = pair
    plant.send(*codec.state_messages({**OUTPUTS, "visible": visible}, 7.5))
    msgs = ctrl.poll(1.0)
    z = np.full(len(MEASUREMENT_LAYOUT), 123.0)
    assert codec.pack_state(codec.STATE_GROUP.values_of(msgs), z) == 7.5
    m = codec.measurement(*msgs)
    ref = pack_measurement(m, np.empty(len(MEASUREMENT_LAYOUT)))
    np.testing.assert_array_equal(z, ref)
    back = measurement_of(7.5, z)
    assert (back.pixel is None) == (m.pixel is None)
    for name in ("pos_ned", "vel_ned", "euler", "rates_body") + (("pixel",) if visible else ()):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))


def test_several_points_round_trip_and_each_visible_point_is_checked(pair):
    """IMAGE_FEATURES with 5 points: count 5, visible bit i = point i + 1; feature_points gives
    the float32 of each pixel back; a NaN in a visible point is rejected, in a hidden one not."""
    plant, ctrl = pair
    pixels = np.array([[10.5, 20.25], [30.1, 40.2], [50.0, 60.0], [70.7, 80.8], [90.0, 99.9]])
    visible = np.array([True, False, True, True, False])
    plant.send_wire(*codec.state_fields(OUTPUTS, 2.0, (pixels, visible)))
    att, pos, feat = ctrl.poll(1.0)
    assert feat.count == 5 and feat.visible == 0b01101
    got, vis = codec.feature_points(codec.STATE_GROUP.values_of((att, pos, feat)))
    np.testing.assert_array_equal(got, pixels.astype(np.float32).astype(float))
    np.testing.assert_array_equal(vis, visible)
    assert codec.state_problem(feat, codec.StateLimits()) is None
    hidden_nan = pixels.copy()
    hidden_nan[1] = np.nan                       # point 2 is not visible: carries no measurement
    plant.send_wire(*codec.state_fields(OUTPUTS, 2.002, (hidden_nan, visible)))
    assert codec.state_problem(ctrl.poll(1.0)[2], codec.StateLimits()) is None
    bad = pixels.copy()
    bad[3, 0] = np.nan                           # point 4 is visible
    plant.send_wire(*codec.state_fields(OUTPUTS, 2.004, (bad, visible)))
    assert codec.state_problem(ctrl.poll(1.0)[2], codec.StateLimits()) == "non_finite_state"


@pytest.mark.parametrize("mode", ["torque", "rate"])
def test_setpoint_round_trip(pair, mode):
    plant, ctrl = pair
    cmd = Command(47.3, np.array([0.5, -0.25, 1.1]), np.array([0.02, -0.01, 0.3]))
    ctrl.send(codec.setpoint_message(cmd, 2_468_000, mode, LIMITS, VEHICLE))
    (msg,) = plant.poll(1.0)
    sp = codec.decode_setpoint(msg, LIMITS, VEHICLE)
    assert sp.stamp_usec == 2_468_000
    if mode == "torque":
        assert sp.u == f32(47.3) and list(sp.tau) == [f32(v) for v in cmd.tau] and sp.rates is None
    else:
        assert msg.type_mask == 128 and list(msg.q) == [1.0, 0.0, 0.0, 0.0]
        assert msg.thrust == f32(47.3 / LIMITS.thrust_max_n)
        assert sp.u == pytest.approx(47.3, rel=1e-7) and sp.tau is None
        assert list(sp.rates) == [f32(v) for v in cmd.rates_sp]


def _torque(u=44.0, tau=(0.1, 0.2, 0.3), target=VEHICLE):
    return mav.MAVLink_thrust_torque_setpoint_message(1000, u, list(tau), *target)


def _rate(thrust=0.44, rates=(0.0, 0.0, 0.0), mask=128, target=VEHICLE):
    return mav.MAVLink_set_attitude_target_message(1, *target, mask, [1, 0, 0, 0], *rates, thrust)


@pytest.mark.parametrize("msg, reason", [
    (_torque(u=math.nan), "non_finite"),
    (_torque(tau=(0.0, math.inf, 0.0)), "non_finite"),
    (_torque(u=-1.0), "thrust_out_of_range"),
    (_torque(u=LIMITS.thrust_max_n * 1.01), "thrust_out_of_range"),
    (_torque(tau=(0.0, 0.0, -LIMITS.tau_max[2] * 1.01)), "tau_out_of_range"),
    (_torque(target=(2, 1)), "wrong_target"),
    (_rate(thrust=math.nan), "non_finite"),
    (_rate(rates=(0.0, -math.inf, 0.0)), "non_finite"),
    (_rate(thrust=1.5), "thrust_out_of_range"),
    (_rate(rates=(0.0, 0.0, 11.0)), "rate_out_of_range"),
    (_rate(mask=0), "bad_type_mask"),
    (_rate(target=(1, 0)), "wrong_target"),
    (mav.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3), "not_a_setpoint"),
])
def test_invalid_setpoints_are_named_rejections(pair, msg, reason):
    plant, ctrl = pair
    ctrl.send(msg)                       # through a real frame: the float32 values of the wire
    (received,) = plant.poll(1.0)
    assert codec.decode_setpoint(received, LIMITS, VEHICLE) == reason


def test_heartbeats_identify_vehicle_and_companion():
    v, c, off = codec.heartbeat("vehicle"), codec.heartbeat("controller"), codec.heartbeat("vehicle", False)
    assert (v.type, v.autopilot) == (mav.MAV_TYPE_HELICOPTER, mav.MAV_AUTOPILOT_GENERIC)
    assert (c.type, c.autopilot) == (mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID)
    assert off.system_status == mav.MAV_STATE_POWEROFF


def test_dialect_ids_are_free_in_every_pymavlink_dialect():
    from pymavlink.dialects.v20 import all as every
    ours = {mav.MAVLINK_MSG_ID_IMAGE_FEATURES, mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT,
            mav.MAVLINK_MSG_ID_IBVS_DIAGNOSTICS}
    assert ours == {44000, 44001, 44002}
    assert not ours & set(every.mavlink_map)
    assert mav.WIRE_PROTOCOL_VERSION == "2.0"


def test_dialect_generation_is_deterministic_and_race_safe(tmp_path):
    code = "from mavlink_bridge import dialect; m = dialect.load(); print(m.__file__)"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    procs = []
    for cache in ("a", "a", "b"):            # two processes race on one fresh cache, one elsewhere
        env_i = {**env, "HELIVS_CACHE_DIR": str(tmp_path / cache)}
        procs.append(subprocess.Popen([sys.executable, "-c", code], env=env_i, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    files = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        files.append(Path(out.strip()))
    assert files[0] == files[1] and files[0].name == files[2].name == Path(mav.__file__).name
    assert files[0].read_bytes() == files[2].read_bytes() == Path(mav.__file__).read_bytes()
    assert not [p for p in (tmp_path / "a" / "mavlink").iterdir() if p.name.startswith(".")]
    assert dialect.cache_dir() != tmp_path
