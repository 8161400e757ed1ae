"""PX4 simulator MAVLink API: HIL_SENSOR / HIL_GPS contents for a known FMU state, decoded by an
independent parser (pymavlink's common dialect) from the bytes; a fake PX4 written here connects
over TCP, answers HIL_ACTUATOR_CONTROLS and the server applies them in lockstep."""
from __future__ import annotations

import math
import socket
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as px4mav

from fmu_plant import PARAMETER_DEFAULTS
from sitl.heli_servos import decode_px4
from sitl.px4_hil import FIELDS_UPDATED, Px4HilModel, Px4SimConfig, Px4SimulatorServer

STATE = dict(x0=13.0, y0=-55.0, z0=-55.0, vx0=1.0, vy0=-2.0, vz0=0.5, phi0=0.1, theta0=-0.2, psi0=0.7,
             p0=0.3, q0=-0.1, r0=0.05)


def R_zyx(phi, theta, psi):
    cf, sf, ct, st, cp, sp = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), math.sin(psi)
    Rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    Ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    Rx = np.array([[1, 0, 0], [0, cf, -sf], [0, sf, cf]])
    return Rz @ Ry @ Rx


def decode(msg, model):
    data = msg.pack(model_packer())
    parser = px4mav.MAVLink(None)
    out = parser.parse_buffer(data)
    assert len(out) == 1
    return out[0]


def model_packer():
    from mavlink_bridge import dialect
    return dialect.load().MAVLink(None, 1, 51)


@pytest.fixture()
def model():
    m = Px4HilModel({**PARAMETER_DEFAULTS, **STATE}, start="air")
    yield m
    m.close()


def test_hil_sensor_for_a_known_state(model):
    cfg = model.cfg
    s = decode(model.hil_sensor(), model)
    assert s.get_type() == "HIL_SENSOR" and s.id == 0 and s.time_usec == 0
    assert s.fields_updated == FIELDS_UPDATED == 0x1BFF          # accel|gyro|mag|baro (SimulatorMavlink.hpp)
    # gyro: the FMU's body rates; accel: specific force with gravity, R^T (a - g e3), here u = 0
    assert (s.xgyro, s.ygyro, s.zgyro) == pytest.approx((0.3, -0.1, 0.05), abs=1e-6)
    R = R_zyx(0.1, -0.2, 0.7)
    assert np.allclose((s.xacc, s.yacc, s.zacc), 0.0, atol=1e-6)   # free fall (u = 0): no specific force
    # magnetic field: the documented NED vector in body axes
    B = np.array([cfg.mag.north, cfg.mag.east, cfg.mag.down])
    assert np.allclose((s.xmag, s.ymag, s.zmag), R.T @ B, atol=1e-6)
    assert math.isclose(math.hypot(s.xmag, s.ymag, s.zmag), np.linalg.norm(B), rel_tol=1e-6)
    # ISA barometer at 55 m above the origin
    h = cfg.origin.alt_m + 55.0
    assert s.pressure_alt == pytest.approx(h, abs=1e-3)
    assert s.abs_pressure == pytest.approx(1013.25 * (1 - 2.25577e-5 * h) ** 5.25588, rel=1e-6)
    assert s.temperature == pytest.approx(15.0 - 0.0065 * h, abs=1e-4) and s.diff_pressure == 0.0


def test_gravity_is_in_the_accelerometer_at_rest_and_in_hover():
    m = Px4HilModel(dict(PARAMETER_DEFAULTS, x0=0.0, y0=0.0, z0=-10.0), start="ground")
    try:
        s = decode(m.hil_sensor(), m)
        assert (s.xacc, s.yacc, s.zacc) == pytest.approx((0.0, 0.0, -PARAMETER_DEFAULTS["g"]))
        assert (s.xmag, s.ymag, s.zmag) == pytest.approx((m.cfg.mag.north, m.cfg.mag.east, m.cfg.mag.down))
    finally:
        m.close()


def test_hil_gps_for_a_known_state(model):
    o = model.cfg.origin
    g = decode(model.hil_gps(), model)
    assert g.get_type() == "HIL_GPS" and g.fix_type == 3 and g.satellites_visible == 10
    lat = o.lat_deg + math.degrees(13.0 / 6378137.0)
    lon = o.lon_deg + math.degrees(-55.0 / (6378137.0 * math.cos(math.radians(o.lat_deg))))
    assert g.lat == round(lat * 1e7) and g.lon == round(lon * 1e7)
    assert g.alt == round((o.alt_m + 55.0) * 1000)
    assert (g.vn, g.ve, g.vd) == (100, -200, 50)
    assert g.vel == round(math.hypot(1.0, -2.0) * 100)
    assert g.cog == round((math.degrees(math.atan2(-2.0, 1.0)) % 360) * 100)
    assert g.eph == 30 and g.epv == 40


def _fake_px4(port, n_steps, controls, mode, record):
    """Connect like SimulatorMavlink::run, answer every HIL_SENSOR with HIL_ACTUATOR_CONTROLS."""
    sock = socket.create_connection(("127.0.0.1", port))

    class _Writer:
        write = sock.sendall

    px4 = px4mav.MAVLink(_Writer(), 1, 1)
    parser = px4mav.MAVLink(None)
    px4.heartbeat_send(px4mav.MAV_TYPE_HELICOPTER, px4mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
    answered = 0
    sock.settimeout(5.0)
    while answered < n_steps:
        data = sock.recv(4096)
        if not data:
            break
        for m in parser.parse_buffer(data) or ():
            record.append((m.get_type(), getattr(m, "time_usec", None)))
            if m.get_type() == "HIL_SENSOR" and m.id == 0:
                px4.hil_actuator_controls_send(m.time_usec, controls, mode, 1)
                answered += 1
    sock.close()


def test_lockstep_hil_actuator_controls_applied_to_the_fmu():
    model = Px4HilModel({**PARAMETER_DEFAULTS, **STATE}, start="air", cfg=Px4SimConfig(step_s=0.004))
    server = Px4SimulatorServer(model, port=0)
    controls = [1.0, 0.2, 0.3, 0.1, 0.2] + [0.0] * 11          # throttle, tail, three swash servos
    record: list = []
    th = threading.Thread(target=_fake_px4, args=(server.address[1], 30, controls, 128 | 1, record))
    th.start()
    try:
        assert server.accept(5.0)
        for _ in range(30):
            server.run_step()
        th.join(5.0)
        assert server.lockstep and server.heartbeats >= 1 and server.timeouts == 0
        stamps = [t for typ, t in record if typ == "HIL_SENSOR"]
        assert stamps == [4000 * k for k in range(len(stamps))]           # time_usec drives PX4's clock
        assert any(typ == "HIL_GPS" for typ, _ in record) and record[0][0] == "HEARTBEAT"
        assert model.armed and model.controls == pytest.approx(controls)
        # the FMU got exactly what the documented map makes of these controls
        cmd = decode_px4(model.controls)                                    # controls as float32 on the wire
        assert model.actuators.current == cmd                               # (50 ms servo delay elapsed)
        assert cmd.coll_deg == pytest.approx(decode_px4(controls).coll_deg, rel=1e-6)
        u = model.body.plant.get("u")
        assert u == pytest.approx(model.actuators.u) and model.body.plant.get("tau_z") == pytest.approx(model.actuators.tau[2])
        # rotor speed n: 1 from the air start, lower when the first answer came late (the boot
        # steps before it had no controls, rsc 0, and spooled the rotor down)
        n = model.actuators.n
        assert 0.5 < n <= 1.0
        assert u == pytest.approx(n * model.vehicle.m * model.vehicle.g * cmd.coll_deg / 5.0)
    finally:
        server.close()


def test_disarmed_outputs_are_zero(model):
    msg = px4mav.MAVLink_hil_actuator_controls_message(0, [1.0] * 16, 1, 1)
    model.apply_actuators(msg)
    assert not model.armed and model.controls == [0.0] * 16


def test_integer_parameters_travel_as_their_bytes_and_the_echo_is_checked(tmp_path):
    """PX4 reads PARAM_SET.param_value byte for byte for integer types: CA_AIRFRAME 11 sent as
    float(11) arrived as 1093664768 ("Unknown airframe"). The router packs the int32's bytes."""
    import struct

    from sitl.router import INT_PARAM_TYPES, Router, UdpPeer, param_wire_value
    assert px4mav.MAV_PARAM_TYPE_INT32 in INT_PARAM_TYPES
    wire = param_wire_value(11, px4mav.MAV_PARAM_TYPE_INT32)
    assert struct.unpack("<i", struct.pack("<f", wire))[0] == 11
    assert struct.unpack("<i", struct.pack("<f", float(11)))[0] == 1093664768       # the old bug
    assert param_wire_value(0.125, px4mav.MAV_PARAM_TYPE_REAL32) == 0.125
    ap, ctl = UdpPeer("127.0.0.1", 0), UdpPeer("127.0.0.1", 0)
    r = Router(ap, ctl, tmp_path, thrust_map=lambda u: 0.5)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    ap.peer = sink.getsockname()
    try:
        r.set_param("CA_AIRFRAME", 11, px4mav.MAV_PARAM_TYPE_INT32)
        (m,) = px4mav.MAVLink(None).parse_buffer(sink.recv(4096))
        assert m.get_type() == "PARAM_SET" and struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 11
        assert not r.param_confirmed("CA_AIRFRAME", 11, px4mav.MAV_PARAM_TYPE_INT32)     # no echo yet
        r.params["CA_AIRFRAME"] = float(11)                                              # a wrong echo
        assert not r.param_confirmed("CA_AIRFRAME", 11, px4mav.MAV_PARAM_TYPE_INT32)
        r.params["CA_AIRFRAME"] = wire
        assert r.param_confirmed("CA_AIRFRAME", 11, px4mav.MAV_PARAM_TYPE_INT32)
    finally:
        r.close()
        sink.close()


def test_px4_events_are_named_from_the_build_metadata(tmp_path):
    """PX4 reports most pre-arm reasons as EVENT (id 410, not in pymavlink's dialects): the id is
    (component << 24) | sub id of the build's events/all_events.json(.xz)."""
    import json
    import lzma
    import struct

    from sitl.router import decode_event, load_px4_events
    doc = {"components": {"1": {"namespace": "px4", "event_groups": {"health": {"events": {
        "4660": {"name": "x", "message": "Preflight Fail: heading estimate not stable"}}}}}}}
    path = tmp_path / "all_events.json.xz"
    path.write_bytes(lzma.compress(json.dumps(doc).encode()))
    catalog = load_px4_events(path)
    ev_id = (1 << 24) | 4660
    assert catalog == {ev_id: "Preflight Fail: heading estimate not stable"}
    payload = struct.pack("<IIHBBB", ev_id, 1234, 7, 0, 0, 0x44) + bytes(40)
    assert decode_event(payload) == (ev_id, 0x44)
    assert decode_event(payload[:13]) == (ev_id, 0x44)        # MAVLink 2 trailing-zero truncation


def test_sensor_noise_is_optional_and_seeded():
    """PX4 marks a sensor whose value never changes STALE: the runner adds small seeded noise;
    by default the values stay exact (the tests above compare them to closed forms)."""
    def two_samples(cfg):
        m = Px4HilModel(dict(PARAMETER_DEFAULTS, **STATE), cfg=cfg)
        try:
            a, b = m.hil_sensor(), m.hil_sensor()
        finally:
            m.close()
        return [(s.xacc, s.ygyro, s.zmag, s.abs_pressure) for s in (a, b)]
    exact = two_samples(Px4SimConfig())
    assert exact[0] == exact[1]
    noisy = two_samples(Px4SimConfig.for_px4())
    assert noisy[0] != noisy[1] and noisy == two_samples(Px4SimConfig.for_px4())        # reproducible
    assert max(abs(n - e) for n, e in zip(noisy[0], exact[0])) < 0.1                     # small
