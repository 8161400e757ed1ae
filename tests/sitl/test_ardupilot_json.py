"""ArduPilot JSON physics backend: a peer written here sends servo packets byte for byte as
SIM_JSON.cpp does (``<HHI16H>`` magic 18458 / ``<HHI32H>`` magic 29569) over real UDP and parses
the replies with a strict JSON parser and the rules of SIM_JSON's own parser."""
from __future__ import annotations

import json
import math
import socket
import struct

import pytest

from run_core.scenario import load_scenario
from sitl.ardupilot_json import ArduPilotJsonPhysics, JsonPhysicsServer

G = 9.81


def packet16(pwm, rate=1200, count=0, magic=18458):
    pwm = list(pwm) + [0] * (16 - len(pwm))
    return struct.pack("<HHI16H", magic, rate, count, *pwm)


def packet32(pwm, rate=1200, count=0):
    pwm = list(pwm) + [0] * (32 - len(pwm))
    return struct.pack("<HHI32H", 29569, rate, count, *pwm)


def _reject(const):
    raise ValueError(f"non-standard JSON constant {const}")


def _no_dupes(pairs):
    keys = [k for k, _ in pairs]
    assert len(keys) == len(set(keys)), f"duplicate keys {keys}"
    return dict(pairs)


def strict_parse(datagram: bytes) -> dict:
    """One reply: '\\n' + compact JSON object + '\\n', ASCII, parsed strictly, required fields."""
    assert datagram.startswith(b"\n") and datagram.endswith(b"\n"), datagram[:40]
    body = datagram[1:-1]
    assert b"\n" not in body and body.isascii()
    text = body.decode("ascii")
    doc = json.loads(text, parse_constant=_reject, object_pairs_hook=_no_dupes)
    # compact: SIM_JSON reads the value right after '"key":' and sscanf("[%f, %f, %f]")
    assert json.dumps(doc, separators=(",", ":")) == text
    assert ": " not in text and " " not in text
    assert set(doc) == {"timestamp", "imu", "position", "quaternion", "velocity"}
    assert set(doc["imu"]) == {"gyro", "accel_body"}
    for vec, n in ((doc["imu"]["gyro"], 3), (doc["imu"]["accel_body"], 3), (doc["position"], 3),
                   (doc["velocity"], 3), (doc["quaternion"], 4)):
        assert isinstance(vec, list) and len(vec) == n and all(isinstance(v, float) and math.isfinite(v) for v in vec)
    assert isinstance(doc["timestamp"], float)
    q = doc["quaternion"]
    assert abs(math.fsum(v * v for v in q) - 1.0) < 1e-9
    return doc


def sim_json_like_parse(text: str) -> dict:
    """What SIM_JSON::parse_sensors extracts: strstr(section), strstr(key), skip '"key":', parse."""
    out = {}
    for section, key in (("", "timestamp"), ("imu", "gyro"), ("imu", "accel_body"), ("", "position"),
                         ("", "quaternion"), ("", "velocity")):
        p = text.find(section) + len(section) + 1 if section else 1
        p = text.find(key, p)
        assert p >= 0
        p += len(key) + 2
        if key == "timestamp":
            end = p
            while text[end] not in ",}":
                end += 1
            out[key] = float(text[p:end])
        else:
            assert text[p] == "["
            out[key] = [float(v) for v in text[p + 1:text.index("]", p)].split(",")]
    return out


@pytest.fixture()
def link():
    sc = load_scenario("paper")
    phys = ArduPilotJsonPhysics(sc.plant_params)
    server = JsonPhysicsServer(phys, port=0)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)

    def exchange(data: bytes):
        peer.sendto(data, server.address)
        server.poll(1.0)
        try:
            peer.settimeout(0.05)
            return peer.recvfrom(4096)[0]
        except socket.timeout:
            return None

    yield phys, server, exchange
    peer.close()
    server.close()
    phys.close()


IDLE = [1500, 1500, 1500, 1500, 1500, 1500, 1500, 1000]


def test_both_magics_answered_and_bad_packets_rejected_and_counted(link):
    phys, server, exchange = link
    r1 = exchange(packet16(IDLE, count=0))
    r2 = exchange(packet32(IDLE + [1500] * 8, count=1))
    assert r1 is not None and r2 is not None
    d1, d2 = strict_parse(r1), strict_parse(r2)
    assert d2["timestamp"] > d1["timestamp"]
    assert exchange(packet16(IDLE, count=2, magic=1234)) is None            # wrong magic
    assert exchange(packet16(IDLE, count=2)[:20]) is None                   # short
    assert exchange(b"\x1a\x48") is None                                    # shorter than a header
    assert exchange(packet16(IDLE, count=2) + b"\0" * 8) is None            # magic 18458, wrong size
    assert exchange(packet16(IDLE, rate=0, count=2)) is None                # no frame time
    s = phys.stats
    assert s["frames"] == 2
    assert s["rejected_bad_magic"] == 1 and s["rejected_short"] == 2
    assert s["rejected_bad_size"] == 1 and s["rejected_bad_frame_rate"] == 1
    assert exchange(packet16(IDLE, count=2)) is not None and phys.stats["frames"] == 3


def test_timestamps_step_by_the_frame_time_and_sim_json_reads_what_we_mean(link):
    phys, server, exchange = link
    stamps = []
    for k in range(30):
        rate = 1200 if k < 20 else 400
        doc = strict_parse(exchange(packet16(IDLE, rate=rate, count=k)))
        stamps.append(doc["timestamp"])
    d = [b - a for a, b in zip(stamps, stamps[1:])]
    assert all(x > 0 for x in d)
    assert all(abs(x - 1 / 1200) < 1e-9 for x in d[:19]) and all(abs(x - 1 / 400) < 1e-9 for x in d[20:])
    assert abs(stamps[0] - 1 / 1200) < 1e-9          # physics clock in integer ns
    raw = exchange(packet16(IDLE, count=30))[1:-1].decode()
    doc, seen = json.loads(raw), sim_json_like_parse(raw)
    assert seen["timestamp"] == doc["timestamp"] and seen["gyro"] == doc["imu"]["gyro"]
    assert seen["accel_body"] == doc["imu"]["accel_body"] and seen["quaternion"] == doc["quaternion"]


def test_at_rest_on_the_ground_level_with_gravity_in_the_accelerometer(link):
    phys, server, exchange = link
    for k in range(10):
        doc = strict_parse(exchange(packet16(IDLE, count=k)))
    assert doc["imu"]["accel_body"] == [0.0, 0.0, -G]
    assert doc["imu"]["gyro"] == [0.0, 0.0, 0.0] and doc["velocity"] == [0.0, 0.0, 0.0]
    assert doc["position"] == [0.0, 0.0, 0.0]          # relative to the start point (SITL home)
    assert doc["quaternion"] == [1.0, 0.0, 0.0, 0.0]     # level, yaw psi0 = 0
    assert phys.body.on_ground


def _fly(phys, pwm, seconds, count0, rate=1200):
    doc = None
    for k in range(int(seconds * rate)):
        doc = strict_parse(phys.handle(packet16(pwm, rate=rate, count=count0 + k)))
    return doc, count0 + int(seconds * rate)


def test_hover_lift_off_ned_frd_signs_and_ground_clamp():
    sc = load_scenario("paper")
    phys = ArduPilotJsonPhysics(sc.plant_params)
    try:
        m, p = phys.body.m, phys.body.params
        u_climb = m * G * 5.2 / 5.0                 # collective 5.2 deg (swash 1604 us)
        # tail command that cancels the FMU's rotor reaction torque c1 u + c2 at that thrust
        tail = 1000 + 1000 * (1 + (p["c1"] * u_climb + p["c2"]) / (p["Izz"] * phys.rotor.tail_accel_per_cmd)) / 2
        spool = [1500, 1500, 1500, round(tail), 1500, 1500, 1500, 1660]   # RSC at H_RSC_SETPOINT 66 %
        doc, k = _fly(phys, spool, 9.0, 0)          # rotor runs up (8 s) on the ground
        assert phys.actuators.n == 1.0 and phys.body.on_ground and doc["position"][2] == 0.0
        climb = [1604, 1604, 1604] + spool[3:]      # 5.2 deg > hover collective 5 deg: lifts off
        doc, k = _fly(phys, climb, 2.0, k)
        assert not phys.body.on_ground and phys.body.liftoffs == 1
        ax, ay, az = doc["imu"]["accel_body"]
        # hovering level: specific force (0, 0, -u/m) ~ (0, 0, -g) in FRD
        assert abs(ax) < 1e-9 and abs(ay) < 1e-9 and -1.06 * G < az < -1.0 * G
        assert doc["position"][2] < -0.1 and doc["velocity"][2] < 0      # NED: up is negative z
        assert abs(doc["imu"]["gyro"][2]) < 0.2                          # tail cancels the rotor torque
        # roll cyclic (servo 1 up, servo 2 down) rolls right: positive body x rate (FRD)
        doc, k = _fly(phys, [1624, 1584, 1604] + spool[3:], 0.15, k)
        assert doc["imu"]["gyro"][0] > 0.05
        # pitch cyclic (front servos up, rear servo 3 down) pitches nose up: positive y rate
        doc, k = _fly(phys, [1604, 1604, 1604] + spool[3:], 0.5, k)
        doc, k = _fly(phys, [1614, 1614, 1584] + spool[3:], 0.15, k)
        assert doc["imu"]["gyro"][1] > 0.05
        # level again, then descend: the ground clamps z = 0, level, accel (0, 0, -g)
        doc, k = _fly(phys, [1500, 1500, 1500] + spool[3:], 3.0, k)
        assert phys.body.on_ground and len(phys.body.touchdowns) == 1
        assert doc["position"][2] == 0.0 and doc["imu"]["accel_body"] == [0.0, 0.0, -G]
        assert doc["velocity"] == [0.0, 0.0, 0.0] and doc["imu"]["gyro"] == [0.0, 0.0, 0.0]
        w, x, y, z = doc["quaternion"]
        assert abs(x) < 1e-12 and abs(y) < 1e-12                          # level on the ground
    finally:
        phys.close()


def test_sitl_restart_resets_the_vehicle_and_keeps_time_monotonic():
    sc = load_scenario("paper")
    phys = ArduPilotJsonPhysics(sc.plant_params)
    try:
        t = [strict_parse(phys.handle(packet16(IDLE, count=k)))["timestamp"] for k in range(100, 105)]
        phys.handle(packet16(IDLE, count=104))                               # resent frame
        t2 = strict_parse(phys.handle(packet16(IDLE, count=0)))["timestamp"]  # SITL restarted
        phys.handle(packet16(IDLE, count=3))                                 # two frames lost
        assert t2 > t[-1]
        assert phys.stats["duplicates"] == 1 and phys.stats["resets"] == 1 and phys.stats["gaps"] == 2
    finally:
        phys.close()


def test_busy_port_is_explained():
    sc = load_scenario("paper")
    phys = ArduPilotJsonPhysics(sc.plant_params)
    first = JsonPhysicsServer(phys, port=0)
    try:
        with pytest.raises(OSError, match="busy"):
            JsonPhysicsServer(phys, port=first.address[1])
    finally:
        first.close()
        phys.close()
