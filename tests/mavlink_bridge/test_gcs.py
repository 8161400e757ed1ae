"""The plant node as a vehicle ground stations can watch (issue 14): wall-clock HEARTBEATs in every
state, the observer output (--mavlink-out) with a pymavlink GCS over UDP and TCP, MAVSDK-Python and
MAVProxy attached to it during a lockstep run, the TCP transport, GCS traffic counted apart, the
dialect installed where pymavlink's tools find it."""
from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fmu_plant import PARAMETER_DEFAULTS
from mavlink_bridge import codec, dialect
from mavlink_bridge.cosim import run_cosim
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.onboard import FailsafeConfig, HoverController
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import MemoryTransport, TcpTransport
from run_core.scenario import load_scenario

from .attacker import frames, setpoint

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)

#: the FMU parameters the vehicle serves over the PARAM protocol (all of the variable table's)
N_PARAMS = len(PARAMETER_DEFAULTS)

mav = codec.mav
BIN = Path(sys.executable).parent
DURATION = 4.0
GCS_DURATION = 10.0             # runs that MAVSDK / MAVProxy watch: up to 7 s of wall time held back
CTRL, VEHICLE, GCS = (1, 191), (1, 1), (255, 190)


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def slowed(done: threading.Event, per_second_s: float = 0.7, cap_s: float = 40.0):
    """A progress callback that holds a lockstep run back (``per_second_s`` of wall time per
    simulated second, less than a HEARTBEAT period) until ``done``: wall time for a GCS to look,
    with no effect on the trajectory."""
    start = time.monotonic()

    def progress(_t, _err):
        if not done.is_set() and time.monotonic() - start < cap_s:
            time.sleep(per_second_s)
    return progress


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The lockstep run without any observer (memory transport)."""
    d = tmp_path_factory.mktemp("reference")
    run_cosim(load_scenario("paper", duration_s=DURATION), d, transport="memory", plots=False)
    return (d / "trajectory.csv").read_bytes()


# --- HEARTBEAT at 1 Hz of wall time, in the failsafe too -------------------------------------------
class _QuittingController(threading.Thread):
    """Answers states with a hover setpoint until t = ``quit_s``, then stays silent; records every
    HEARTBEAT of the vehicle with its wall time."""

    def __init__(self, transport, quit_s: float, scenario):
        super().__init__(daemon=True)
        self.link = Link(transport, LinkConfig(*CTRL))
        self.link.expect_peer(VEHICLE)
        self.quit_s, self.heartbeats, self.stop = quit_s, [], threading.Event()
        self.hover, self.last = HoverController(scenario.controller_cfg), {}

    def run(self):
        while not self.stop.is_set():
            for m in self.link.drain(0.05):
                t = m.get_type()
                self.last[t] = m
                if t == "HEARTBEAT":
                    self.heartbeats.append((time.monotonic(), m.system_status))
                    if m.system_status == mav.MAV_STATE_POWEROFF:
                        return
                elif t == "IMAGE_FEATURES" and m.time_usec <= self.quit_s * 1e6:
                    meas = codec.measurement(self.last["ATTITUDE"], self.last["LOCAL_POSITION_NED"], m)
                    cmd = self.hover.step(meas.t, meas)
                    self.link.send(codec.setpoint_message(cmd, m.time_usec, "torque", codec.SetpointLimits(),
                                                          VEHICLE))


def test_heartbeat_is_1hz_of_wall_time_with_the_failsafe_in_its_status(tmp_path):
    ours, theirs = MemoryTransport.pair()
    scenario = load_scenario("hil", duration_s=6.0)
    peer = _QuittingController(theirs, 0.3, scenario)
    peer.start()
    cfg = PlantNodeConfig(mode="realtime", failsafe=FailsafeConfig(hold_s=1.5, duration_s=3.0))
    with Link(ours, LinkConfig(*VEHICLE)) as link:
        s = PlantNode(link, cfg).run(scenario, tmp_path, plots=False)
    peer.join(5.0)
    peer.stop.set()
    assert s["diverged"] and "failsafe" in s["reason"] and s["failsafe"]["t_fire_s"] < 0.6
    beats = [(w, st) for w, st in peer.heartbeats if st != mav.MAV_STATE_POWEROFF]
    statuses = [st for _, st in beats]
    assert len(beats) >= 3 and statuses[0] == mav.MAV_STATE_ACTIVE
    assert mav.MAV_STATE_CRITICAL in statuses and statuses[-1] == mav.MAV_STATE_EMERGENCY
    assert statuses == sorted(statuses)                      # ACTIVE (4) -> CRITICAL (5) -> EMERGENCY (6)
    gaps = [b[0] - a[0] for a, b in zip(beats, beats[1:])]
    assert all(0.9 < g < 1.3 for g in gaps), gaps
    assert s["heartbeat"]["sent"] == len(beats) and s["heartbeat"]["gap_max_s"] < 1.3


def test_lockstep_failsafe_keeps_the_heartbeat_going(tmp_path):
    """Lockstep: the controller falls silent at 0.3 s; the plant waits 1 s (wall) for it, then flies
    the failsafe as fast as it can: HEARTBEATs keep coming through the wait and the descent."""
    ours, theirs = MemoryTransport.pair()
    scenario = load_scenario("hil", duration_s=6.0)
    peer = _QuittingController(theirs, 0.3, scenario)
    peer.start()
    cfg = PlantNodeConfig(mode="lockstep", setpoint_timeout_s=2.5, failsafe=FailsafeConfig(hold_s=1.5, duration_s=3.0))
    with Link(ours, LinkConfig(*VEHICLE)) as link:
        s = PlantNode(link, cfg).run(scenario, tmp_path, plots=False)
    peer.join(5.0)
    peer.stop.set()
    assert s["diverged"] and "failsafe" in s["reason"]
    beats = [w for w, st in peer.heartbeats if st != mav.MAV_STATE_POWEROFF]
    assert len(beats) >= 3 and s["heartbeat"]["gap_max_s"] < 1.3          # 2.5 s of waiting: 1 Hz throughout
    assert all(0.9 < b - a < 1.3 for a, b in zip(beats, beats[1:]))


# --- GCS traffic on the control link is counted apart --------------------------------------------
def test_gcs_messages_on_the_control_link_are_counted_apart_from_rejections():
    a, b = MemoryTransport.pair()
    link = Link(a, LinkConfig(*VEHICLE))
    link.expect_peer(CTRL)
    for f in frames(GCS, mav.MAVLink_param_request_list_message(1, 1),
                    mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                    codec.heartbeat("controller"), setpoint(0)):
        b.send(f)
    assert link.drain(0.1) == []
    assert link.gcs_messages == {"PARAM_REQUEST_LIST": 1, "COMMAND_LONG": 1}
    assert link.foreign_heartbeats == 1 and dict(link.rejections) == {"wrong_source": 1}   # the setpoint


# --- a pymavlink GCS on the observer output, UDP and TCP ------------------------------------------
COMMANDS = [  # (kind, command, params 1..7, expected result)
    ("long", mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), mav.MAV_RESULT_UNSUPPORTED),
    ("long", mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
     mav.MAV_RESULT_ACCEPTED),
    ("long", mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1, 0, 0, 0, 0, 0, 0), mav.MAV_RESULT_ACCEPTED),
    ("long", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (mav.MAVLINK_MSG_ID_ATTITUDE, 50000, 0, 0, 0, 0, 0),
     mav.MAV_RESULT_ACCEPTED),
    ("long", mav.MAV_CMD_SET_MESSAGE_INTERVAL, (mav.MAVLINK_MSG_ID_IMAGE_FEATURES, 50000, 0, 0, 0, 0, 0),
     mav.MAV_RESULT_DENIED),
    ("long", mav.MAV_CMD_GET_MESSAGE_INTERVAL, (mav.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0),
     mav.MAV_RESULT_ACCEPTED),
    ("long", mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 10), mav.MAV_RESULT_UNSUPPORTED),
    ("long", mav.MAV_CMD_DO_SET_MODE, (1, 4, 0, 0, 0, 0, 0), mav.MAV_RESULT_UNSUPPORTED),
    ("int", mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0),
     mav.MAV_RESULT_ACCEPTED),
    ("int", mav.MAV_CMD_DO_REPOSITION, (-1, 0, 0, 0, 473977420, 85455940, 500), mav.MAV_RESULT_UNSUPPORTED),
]


STREAMED = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
            "GLOBAL_POSITION_INT", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "NAMED_VALUE_FLOAT")


class PymavlinkGcs(threading.Thread):
    """A GCS (255/190) on pymavlink's mavutil: every request of issue 14, re-sent until answered."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.got, self.acks, self.error = url, {}, {}, None
        self.params, self.texts, self.replies, self.done = {}, [], {}, threading.Event()

    def run(self):
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.error = repr(exc)
        finally:
            self.done.set()

    def _run(self):
        from pymavlink import mavutil
        conn = None
        deadline = time.monotonic() + 30.0
        while conn is None:
            try:
                conn = mavutil.mavlink_connection(self.url, source_system=GCS[0], source_component=GCS[1])
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        m = conn.mav
        conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if conn.wait_heartbeat(timeout=20) is None:
            raise AssertionError(f"{self.url}: no HEARTBEAT")
        self.got["HEARTBEAT"] = 1
        hostile = frames(CTRL, setpoint(2000))[0]           # a setpoint on the observer port: ignored
        conn.write(hostile)
        pending = {"list", "read_name", "read_index", "set", "ping", "timesync", "mission", *range(len(COMMANDS)),
                   *STREAMED}
        next_send = 0.0
        while pending and time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                next_send = time.monotonic() + 0.5
                m.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if "list" in pending:
                    m.param_request_list_send(1, 1)
                if "read_name" in pending:
                    m.param_request_read_send(1, 1, b"m", -1)
                if "read_index" in pending:
                    m.param_request_read_send(1, 1, b"", 3)
                if "set" in pending:
                    m.param_set_send(1, 1, b"m", 9.0, mav.MAV_PARAM_TYPE_REAL32)
                if "ping" in pending:
                    m.ping_send(4242, 17, 0, 0)
                if "timesync" in pending:
                    m.timesync_send(0, 777)
                if "mission" in pending:
                    m.mission_request_list_send(1, 1)
                for i, (kind, cmd, p, _) in enumerate(COMMANDS):
                    if i in pending:
                        if kind == "long":
                            m.command_long_send(1, 1, cmd, 0, *p)
                        else:
                            m.command_int_send(1, 1, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
            msg = conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            t = msg.get_type()
            self.got[t] = self.got.get(t, 0) + 1
            pending.discard(t)
            if t == "PARAM_VALUE":
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                self.params[msg.param_index] = (name, msg.param_value, msg.param_count)
                if len(self.params) == msg.param_count:
                    pending.discard("list")
                if name == "m":
                    pending.discard("read_name")
                if msg.param_index == 3:
                    pending.discard("read_index")
            elif t == "STATUSTEXT":
                self.texts.append(msg.text)
                if "read-only" in msg.text:
                    pending.discard("set")
            elif t == "PING" and msg.seq == 17 and msg.target_system == GCS[0]:
                pending.discard("ping")
            elif t == "TIMESYNC" and msg.ts1 == 777 and msg.tc1 != 0:
                pending.discard("timesync")
            elif t == "MISSION_COUNT":
                self.replies["mission_count"] = msg.count
                pending.discard("mission")
            elif t == "COMMAND_ACK" and msg.target_system == GCS[0]:
                for i, (_, cmd, p, expect) in enumerate(COMMANDS):
                    if i in pending and cmd == msg.command:
                        self.acks[i] = msg.result
                        pending.discard(i)
                        break
            elif t in ("AUTOPILOT_VERSION", "HOME_POSITION", "MESSAGE_INTERVAL"):
                self.replies[t] = msg.to_dict()
        self.pending = pending
        conn.close()


def test_pymavlink_gcs_gets_an_answer_to_everything_and_the_trajectory_is_unchanged(tmp_path, reference):
    udp_port, tcp_port = free_port(), free_port(socket.SOCK_STREAM)
    gcs_udp = PymavlinkGcs(f"udpin:127.0.0.1:{udp_port}")
    gcs_tcp = PymavlinkGcs(f"tcp:127.0.0.1:{tcp_port}")
    done = threading.Event()
    gcs_udp.start()
    result = {}
    run = threading.Thread(target=lambda: result.update(s=run_cosim(
        load_scenario("paper", duration_s=DURATION), tmp_path, transport="udp", plots=False,
        mavlink_out=[f"udpout:127.0.0.1:{udp_port}", f"tcpin:127.0.0.1:{tcp_port}"],
        progress=slowed(done))))
    run.start()
    gcs_tcp.start()
    gcs_udp.done.wait(40)
    gcs_tcp.done.wait(40)
    done.set()
    run.join(60)
    s = result["s"]
    for gcs in (gcs_udp, gcs_tcp):
        assert gcs.error is None and not gcs.pending, (gcs.url, gcs.error, gcs.pending)
        assert {i: r for i, r in gcs.acks.items()} == {i: c[3] for i, c in enumerate(COMMANDS)}, gcs.url
        assert len(gcs.params) == N_PARAMS and gcs.params[3][0] == "Iyy"
        assert dict((n, v) for n, v, _ in gcs.params.values())["m"] == 4.5          # PARAM_SET changed nothing
        assert gcs.replies["mission_count"] == 0
        assert gcs.replies["AUTOPILOT_VERSION"]["capabilities"] & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert gcs.replies["MESSAGE_INTERVAL"]["interval_us"] == 50000
        assert abs(gcs.replies["HOME_POSITION"]["latitude"] - 473977420) <= 1
        for name in STREAMED:
            assert gcs.got.get(name, 0) >= 1, (gcs.url, name)
    assert s["reason"] == "completed" and s["rejected_messages"] == 0 and s["controller_exit_code"] == 0
    obs = s["observer"]
    assert s["gcs_messages"] == obs["gcs_messages"] >= 2 * (7 + len(COMMANDS))
    assert obs["by_type"]["THRUST_TORQUE_SETPOINT"] == 2 and "wrong_source" not in s["rejections"]
    assert s["heartbeat"]["gap_max_s"] < 2.0
    assert (tmp_path / "trajectory.csv").read_bytes() == reference       # the observer changed nothing


# --- the TCP transport ----------------------------------------------------------------------------
def test_lockstep_over_tcp_is_bit_identical(tmp_path, reference):
    s = run_cosim(load_scenario("paper", duration_s=DURATION), tmp_path, transport="tcp", plots=False)
    assert s["reason"] == "completed" and s["rejected_messages"] == 0 and s["peer_changes"] == 1
    assert (tmp_path / "trajectory.csv").read_bytes() == reference


def test_tcp_server_binds_only_a_connection_with_a_valid_frame_from_the_peer():
    server = TcpTransport("127.0.0.1", 0, listen=True)
    link = Link(server, LinkConfig(*VEHICLE))
    link.expect_peer(CTRL)
    addr = server.address
    stranger, genuine = socket.create_connection(addr), socket.create_connection(addr)
    try:
        stranger.sendall(b"\x00garbage" + frames((7, 191), setpoint(0))[0])
        hb = frames(CTRL, codec.heartbeat("controller"))[0]
        genuine.sendall(hb[:5])                                          # a frame cut across two reads
        deadline = time.monotonic() + 5
        while len(server.conns) < 2 and time.monotonic() < deadline:
            link.drain(0.05)
        assert server.peer is None and link.rejections["wrong_source"] == 1
        genuine.sendall(hb[5:])
        got = []
        while not got and time.monotonic() < deadline:
            got = link.drain(0.05)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and server.peer_changes == 1
        link.send(codec.heartbeat("vehicle"))
        genuine.settimeout(2)
        assert genuine.recv(100)[:1] == b"\xfd"
        stranger.setblocking(False)
        with pytest.raises(BlockingIOError):
            stranger.recv(100)                                           # nothing went to the stranger
    finally:
        stranger.close()
        genuine.close()
        link.close()


# --- MAVSDK-Python and MAVProxy on the observer port during a lockstep run ------------------------
def test_mavsdk_discovers_the_vehicle_and_reads_everything(tmp_path):
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python (PyPI mavsdk) not installed")
    from mavsdk.plugins.info import Info
    from mavsdk.plugins.param import Param
    from mavsdk.plugins.telemetry import Telemetry

    port = free_port()
    drone = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    assert drone.add_any_connection(f"udpin://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
    done, result = threading.Event(), {}
    run = threading.Thread(target=lambda: result.update(s=run_cosim(
        load_scenario("paper", duration_s=GCS_DURATION), tmp_path, transport="udp", plots=False,
        mavlink_out=[f"udpout:127.0.0.1:{port}"], progress=slowed(done))))
    run.start()
    try:
        system = drone.first_autopilot(20.0)
        assert system is not None, "MAVSDK never discovered the vehicle"
        tel, info, param = Telemetry(system), Info(system), Param(system)
        connected = []
        deadline = time.monotonic() + 20
        got = {}
        while time.monotonic() < deadline and len(got) < 6:
            connected.append(system.is_connected())
            q, pos, vel = tel.attitude_quaternion(), tel.position(), tel.velocity_ned()
            if q.timestamp_us > 0:
                got["quaternion"] = q
            if pos.latitude_deg and abs(pos.latitude_deg - 47.3977) < 0.01:
                got["position"] = pos
            if vel.north_m_s == vel.north_m_s and "position" in got:
                got["velocity"] = vel
            got["euler"] = tel.attitude_euler()
            if "version" not in got:
                try:
                    got["version"] = info.get_version()
                except Exception:  # noqa: BLE001 - not answered yet: tried again
                    pass
            if "param" not in got:
                try:
                    got["param"] = param.get_param_float("m")
                except Exception:  # noqa: BLE001
                    pass
            time.sleep(0.1)
        all_params = param.get_all_params()
        connected.append(system.is_connected())
    finally:
        done.set()
        run.join(60)
    assert {"quaternion", "position", "velocity", "euler", "version", "param"} <= set(got), set(got)
    assert got["param"] == pytest.approx(4.5) and len(all_params.float_params) == N_PARAMS
    assert (got["version"].flight_sw_major, got["version"].flight_sw_minor) == (0, 1)
    assert abs(got["quaternion"].w) > 0.9 and tel.in_air()
    assert all(connected), "MAVSDK dropped the vehicle (heartbeat timeout)"
    s = result["s"]
    assert s["reason"] == "completed" and s["heartbeat"]["gap_max_s"] < 2.5
    assert s["observer"]["by_type"].get("HEARTBEAT", 0) >= 1


MAVPROXY = shutil.which("mavproxy.py", path=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy (PyPI mavproxy) not installed")
def test_mavproxy_on_the_observer_port_fetches_every_parameter(tmp_path):
    port = free_port()
    state = tmp_path / "mavproxy"
    state.mkdir()
    proxy = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--non-interactive",
                              "--state-basedir", str(state), "--logfile", str(state / "gcs.tlog")],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=state,
                             start_new_session=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proxy.stdout], daemon=True).start()
    done, result = threading.Event(), {}
    run = threading.Thread(target=lambda: result.update(s=run_cosim(
        load_scenario("paper", duration_s=GCS_DURATION), tmp_path / "run", transport="udp", plots=False,
        mavlink_out=[f"udpout:127.0.0.1:{port}"], progress=slowed(done))))
    seen = []
    try:
        run.start()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(f"Received {N_PARAMS} parameters" in ln for ln in seen):
            try:
                seen.append(lines.get(timeout=0.5))
            except queue.Empty:
                pass
    finally:
        done.set()
        run.join(60)
        os.killpg(proxy.pid, 15)
        proxy.wait(10)
    assert any("Detected vehicle 1:1" in ln for ln in seen), seen
    assert any(f"Received {N_PARAMS} parameters" in ln for ln in seen), seen
    assert not any("link 1 down" in ln or "no link" in ln for ln in seen), seen
    s = result["s"]
    assert s["reason"] == "completed" and s["observer"]["by_type"]["PARAM_REQUEST_LIST"] >= 1


# --- stock tools decode the dialect -----------------------------------------------------------------
def _pymavlink_overlay(root: Path) -> Path:
    """A copy of the installed pymavlink made of symlinks, with a real dialects/v20 directory for
    ``helivs dialect --install`` to write into (the shared environment stays untouched)."""
    import pymavlink
    src = Path(pymavlink.__file__).parent
    pkg = root / "pymavlink"
    pkg.mkdir(parents=True)
    for entry in src.iterdir():
        if entry.name != "dialects":
            (pkg / entry.name).symlink_to(entry)
    (pkg / "dialects").mkdir()
    for entry in (src / "dialects").iterdir():
        if entry.name != "v20":
            (pkg / "dialects" / entry.name).symlink_to(entry)
    (pkg / "dialects" / "v20").mkdir()
    for entry in (src / "dialects" / "v20").iterdir():
        if entry.name != "__pycache__":
            (pkg / "dialects" / "v20" / entry.name).symlink_to(entry)
    return root


@pytest.mark.skipif(not (BIN / "mavlogdump.py").exists(), reason="mavlogdump.py not installed")
def test_dialect_install_lets_mavlogdump_decode_our_messages(tmp_path):
    run = tmp_path / "run"
    run_cosim(load_scenario("paper", duration_s=0.2), run, transport="memory", plots=False)
    overlay = _pymavlink_overlay(tmp_path / "site")
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(overlay), str(repo))),
           "HELIVS_CACHE_DIR": os.environ.get("HELIVS_CACHE_DIR", str(dialect.cache_dir().parent))}
    r = subprocess.run([sys.executable, "-m", "helivs.cli", "dialect", "--install"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    installed = overlay / "pymavlink" / "dialects" / "v20" / "helivs.py"
    assert str(installed) in r.stdout and "MAVLINK20=1" in r.stdout
    assert installed.read_bytes() == Path(dialect.load().__file__).read_bytes()
    env.update(dialect.ENV_ROUTE)
    r = subprocess.run([sys.executable, str(BIN / "mavlogdump.py"), "--dialect", "helivs",
                        str(run / "link.tlog")], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "IMAGE_FEATURES {" in out and "THRUST_TORQUE_SETPOINT {" in out and "IBVS_DIAGNOSTICS {" in out
    assert "UNKNOWN_44" not in out and "BAD_DATA" not in out
    if (BIN / "mavloss.py").exists():
        r = subprocess.run([sys.executable, str(BIN / "mavloss.py"), "--dialect", "helivs", str(run / "link.tlog")],
                           env=env, capture_output=True, text=True, timeout=120)
        total = [ln for ln in r.stdout.splitlines() if ln.startswith("Total:")]
        assert r.returncode == 0 and total and total[0].endswith(" 0 lost 0.0%"), r.stdout + r.stderr


# --- the option on every command, and a real-time rehearsal with an observer ----------------------
def test_every_plant_command_takes_mavlink_out():
    from helivs.cli import build_parser
    from helivs.commands.hil import config_from_args
    urls = ["--mavlink-out", "udpout:127.0.0.1:14550", "--mavlink-out", "tcpin:0.0.0.0:5760", "--mavlink-out-rate", "4"]
    p = build_parser()
    for cmd in ("run", "bridge", "hil"):
        args = p.parse_args([cmd, *urls])
        assert args.mavlink_out == ["udpout:127.0.0.1:14550", "tcpin:0.0.0.0:5760"] and args.mavlink_out_rate == 4.0
    cfg = config_from_args(p.parse_args(["hil", *urls]))
    assert cfg.mavlink_out == ("udpout:127.0.0.1:14550", "tcpin:0.0.0.0:5760") and cfg.mavlink_out_rate_hz == 4.0


def test_hil_rehearsal_streams_to_the_observer(tmp_path):
    from pymavlink import mavutil

    from hil.config import HilConfig
    from hil.rehearsal import run_hil
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS[0], source_component=GCS[1])
    seen: dict = {}

    def listen():
        while "POWEROFF" not in seen:
            m = gcs.recv_match(blocking=True, timeout=5)
            if m is None:
                return
            seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
            if m.get_type() == "HEARTBEAT" and m.system_status == mav.MAV_STATE_POWEROFF:
                seen["POWEROFF"] = 1
    th = threading.Thread(target=listen, daemon=True)
    th.start()
    report = run_hil(load_scenario("hil", duration_s=1.5), tmp_path,
                     HilConfig(delay_margin_s=None, mavlink_out=(f"udpout:127.0.0.1:{port}",), mavlink_out_rate_hz=20))
    th.join(10)
    gcs.close()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert not report["result"]["diverged"] and summary["observer"]["frames_sent"] > 0
    assert seen.get("HEARTBEAT", 0) >= 2 and seen.get("ATTITUDE", 0) >= 15 and seen.get("POWEROFF") == 1, seen
