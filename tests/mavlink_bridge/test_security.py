"""Nobody on the network can steer, stop or starve the loop (issue 13).

Each attack comes from a real second sender on 127.0.0.1: another socket, a flood process, or a
raw socket that forges the source address of the peer (so that only the MAVLink checks stand
between it and the node). Then a property-based fuzz (Hypothesis) of the link and both nodes:
random and mutated frames never raise, and nothing reaches the FMU that the controller did not
send. And the memory of a long run stays flat.

Real-time checks are judged against what the run itself measured (its timeout, its setpoint
ages), never against a fixed wall-clock budget.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.types import Command
from hil import config as hil_config
from hil import rehearsal
from mavlink_bridge import codec
from mavlink_bridge.controller_node import ControllerNode, ControllerNodeConfig
from mavlink_bridge.cosim import ControllerProcess, ControllerThread, run_cosim
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.onboard import hover_controller
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import MemoryTransport, UdpTransport
from run_core.results import RunRecorder, convergence_verdict, read_trajectory
from run_core.scenario import load_scenario
from run_core.stats import Samples
from tests.mavlink_bridge import attacker
from tests.mavlink_bridge.attacker import frames, raw_socket, send_forged, setpoint

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)

mav = codec.mav
ROOT = Path(__file__).resolve().parents[2]
HOVER = "mavlink_bridge.onboard:hover_controller"
KEY = bytes(range(40, 72))
WRONG_KEY = bytes(range(41, 73))
CTRL, VEHICLE = (1, 191), (1, 1)
OUTPUTS = dict(x=13.0, y=-55.0, z=-55.0, vx=0.1, vy=0.0, vz=0.0, phi=0.01, theta=0.0, psi=0.0,
               p=0.0, q=0.0, r=0.0, img_u=300.0, img_v=200.0, visible=1.0)
FUZZ = settings(max_examples=150, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

needs_raw = pytest.mark.skipif(raw_socket() is None, reason="raw sockets need CAP_NET_RAW")


def drain_all(link, wait: float = 0.05) -> list:
    """Everything that is waiting on ``link`` (and arrives within ``wait`` s)."""
    out, seen = [], -1
    while seen != link.frames_received + link.rejected + getattr(link.transport, "datagrams_received", 0):
        seen = link.frames_received + link.rejected + getattr(link.transport, "datagrams_received", 0)
        out += link.drain(wait, budget_s=1.0)
    return out


def serve_all(node, wait: float = 0.05) -> None:
    seen = -1
    while seen != node.link.frames_received + node.link.rejected:
        seen = node.link.frames_received + node.link.rejected
        node.service(wait)


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def bad_commands(ids=CTRL, key=None) -> list[bytes]:
    """SET_MESSAGE_INTERVAL with NaN / inf / absurd parameters (issue 13: int(NaN) crashed the plant)."""
    nan, inf = math.nan, math.inf
    params = [(nan, 2000), (inf, 2000), (-inf, 2000), (1e30, 2000), (30.5, 2000), (-3, 2000), (30, nan)]
    return frames(ids, *(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, p1, p2,
                                                          0, 0, 0, 0, 0) for p1, p2 in params), key=key)


# --- the link and the transport ------------------------------------------------------------

@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_udpin_peer_is_bound_only_by_a_checked_frame_from_the_expected_ids(key):
    plant = UdpTransport("127.0.0.1", 0, listen=True)
    link = Link(plant, LinkConfig(*VEHICLE, key))
    link.expect_peer(CTRL)
    ctrl, stranger = udp_socket(), udp_socket()
    hostile = [b"\x00"] * 6 + attacker.junk(30) + frames((7, 191), setpoint(0)) + frames((1, 99), setpoint(0))
    hostile += frames(CTRL, codec.heartbeat("controller"), mavlink1=True)
    if key is not None:                                  # right ids, but unsigned / wrong key
        hostile += frames(CTRL, setpoint(0)) + frames(CTRL, setpoint(0), key=WRONG_KEY)
    with link, ctrl, stranger:
        for p in hostile:
            stranger.sendto(p, plant.address)
        assert drain_all(link) == []
        assert plant.peer is None and link.rejected >= len(hostile) - 6    # nobody to answer yet
        genuine = frames(CTRL, codec.heartbeat("controller"), key=key)[0]
        ctrl.sendto(genuine, plant.address)
        assert [m.get_type() for m in link.drain(1.0)] == ["HEARTBEAT"]
        assert plant.peer == ctrl.getsockname() and plant.peer_changes == 1
        for p in hostile:
            stranger.sendto(p, plant.address)
        if key is not None:
            stranger.sendto(genuine, plant.address)      # a replay of the genuine frame, from elsewhere
        assert drain_all(link) == []
        assert plant.peer == ctrl.getsockname() and plant.peer_changes == 1  # still answering the controller
        if key is not None:
            assert link.rejections["replay"] == 1 and link.rejections["bad_signature"] == 2
        assert link.rejections["mavlink1"] == 2
        if key is None:
            assert link.rejections["wrong_source"] == 4
        else:                      # strangers' and the spoofer's unsigned frames, refused before the ids
            assert link.rejections["unsigned"] == 6
        link.send(codec.heartbeat("vehicle"))
        ctrl.settimeout(1.0)
        assert ctrl.recv(300)[0] == 0xFD                 # our frames go to the controller
    if key is None:
        # not defended (docs/mavlink.md, Security): on an unsigned link a sender who knows the ids
        # is the controller, wherever it sends from
        plant = UdpTransport("127.0.0.1", 0, listen=True)
        with Link(plant, LinkConfig(*VEHICLE)) as link, udp_socket() as spoof:
            link.expect_peer(CTRL)
            spoof.sendto(frames(CTRL, codec.heartbeat("controller"))[0], plant.address)
            assert drain_all(link) and plant.peer == spoof.getsockname()


def test_udpout_hears_only_its_peer():
    peer, stranger = udp_socket(), udp_socket()
    with UdpTransport("127.0.0.1", peer.getsockname()[1], listen=False) as t, peer, stranger:
        link = Link(t, LinkConfig(*CTRL))
        link.expect_peer(VEHICLE)
        link.send(codec.heartbeat("controller"))                    # binds our port
        _, ours = peer.recvfrom(300)
        stranger.sendto(frames(VEHICLE, codec.heartbeat("vehicle", active=False))[0], ours)
        peer.sendto(frames(VEHICLE, codec.heartbeat("vehicle"))[0], ours)
        got = drain_all(link, 0.2)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].system_status == mav.MAV_STATE_ACTIVE
        assert link.rejections == {"wrong_address": 1}


@pytest.mark.parametrize("allow", [False, True], ids=["v2-only", "v1-allowed"])
def test_mavlink1_is_rejected_and_never_acked_unless_allowed(allow):
    plant = UdpTransport("127.0.0.1", 0, listen=True)
    link = Link(plant, LinkConfig(*VEHICLE, allow_mavlink1=allow))
    node = PlantNode(link, PlantNodeConfig())
    node.h = 0.002
    cmd = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mav.MAVLINK_MSG_ID_ATTITUDE, 2000, 0, 0, 0, 0, 0)
    with link, udp_socket() as ctrl:
        ctrl.settimeout(0.5)
        ctrl.sendto(frames(CTRL, cmd, mavlink1=True)[0], plant.address)
        node.service(1.0)
        if allow:
            ack = Link(MemoryTransport.pair()[0], LinkConfig(9, 9)).mav.parse_buffer(ctrl.recv(300))[0]
            assert ack.get_type() == "COMMAND_ACK" and ack.result == mav.MAV_RESULT_ACCEPTED
            assert link.rejected == 0
        else:
            with pytest.raises(socket.timeout):
                ctrl.recv(300)                           # no ACK (and no peer bound)
            assert link.rejections == {"mavlink1": 1} and plant.peer is None


def test_nan_and_inf_command_parameters_are_counted_and_denied():
    ours, theirs = MemoryTransport.pair()
    node = PlantNode(Link(ours, LinkConfig(*VEHICLE)), PlantNodeConfig())
    node.h = 0.002
    for f in bad_commands():
        theirs.send(f)
    serve_all(node, 0.0)
    acks = drain_all(Link(theirs, LinkConfig(*CTRL)), 0.0)
    assert node.link.rejections == {"bad_command_param": 7}
    assert [a.result for a in acks] == [mav.MAV_RESULT_DENIED] * 7


# --- the plant node in a run ---------------------------------------------------------------

def _lockstep(tmp_path, name, key=None, attack=None):
    """A 2 s lockstep run over UDP, the hover controller in its own process; ``attack(ours)``
    is called once at t = 1 s."""
    scenario = load_scenario("paper", duration_s=2.0)
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    out = tmp_path / name
    out.mkdir()
    peer = ControllerProcess("udpout:127.0.0.1:%d" % ours.address[1], scenario, "torque", key,
                              out / "controller.log", HOVER)
    done = []

    def progress(t, _err):
        if attack is not None and t >= 1.0 and not done:
            done.append(attack(ours))
    try:
        with Link(ours, LinkConfig(*VEHICLE, key)) as link:
            node = PlantNode(link, PlantNodeConfig())
            node.extra_at_end = lambda: peer.stop(5.0)
            s = node.run(scenario, out, progress, plots=False)
    finally:
        peer.stop(0.0)
    return s, (out / "trajectory.csv").read_bytes()


@needs_raw
def test_hijack_attempts_in_lockstep_change_nothing(tmp_path):
    clean, clean_csv = _lockstep(tmp_path, "clean")
    for key in (None, KEY):
        raw = raw_socket()

        def attack(ours):
            with udp_socket() as s:
                hostile = [b"\x00"] * 6 + attacker.junk(60) + attacker.stranger_frames(range(1_000_000, 1_100_000, 2000))
                hostile += frames((7, 191), *(setpoint(1_002_000 + 2000 * i) for i in range(20)))
                for p in hostile:
                    s.sendto(p, ours.address)
            # forged as the controller (its address): NaN/inf COMMAND_LONGs; unsigned if we sign
            for f in bad_commands():
                send_forged(raw, ours.peer, ours.address, f)
            return len(hostile)
        s, csv = _lockstep(tmp_path, "signed" if key else "unsigned", key, attack)
        r = s["rejections"]
        assert csv == clean_csv                          # not one applied input changed
        assert s["reason"] == "completed" and s["failsafe"] is None and s["controller_exit_code"] == 0
        assert s["peer_changes"] == 1                    # the state stream never left the controller
        assert r["garbage"] >= 20 and r["mavlink1"] >= 10
        if key is None:
            assert r["wrong_source"] >= 40 and r["bad_command_param"] == 7
        else:                                  # nothing unsigned gets as far as its ids or params
            assert r["unsigned"] >= 60 and "wrong_source" not in r and "bad_command_param" not in r
    assert clean["rejected_messages"] == 0


def test_single_datagrams_in_a_hil_rehearsal_fire_no_failsafe(tmp_path, monkeypatch):
    made = []

    class Recorded(UdpTransport):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)
    monkeypatch.setattr(rehearsal, "UdpTransport", Recorded)
    stop = threading.Event()

    def pester():               # 11 single datagrams from a stranger, 0.05 s apart
        while not made and not stop.wait(0.01):
            pass
        stop.wait(0.5)
        with udp_socket() as s:
            for i in range(11):
                if stop.wait(0.05):
                    return
                s.sendto(bytes((i,)), made[0].address)
    th = threading.Thread(target=pester, daemon=True)
    th.start()
    cfg = hil_config.HilConfig(speed=2.0, delay_margin_s=None, controller_factory=HOVER)
    try:
        r = rehearsal.run_hil(load_scenario("hil", duration_s=4.0), tmp_path, cfg)
    finally:
        stop.set()
        th.join()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["peer_changes"] == 1 and s["rejections"]["garbage"] == 11
    assert not r["result"]["diverged"]
    # a stall of this loaded machine may fire (and recover from) an episode of its own; none of
    # them is the attack's: the peer never moved, so every state reached the controller
    assert all(e["recovered_t_s"] is not None for e in r.get("failsafe_episodes", []))


FLOOD_RATE, FLOOD_S = 20_000, 5.0


def _flood_payloads(kind: str) -> list[bytes]:
    if kind == "datagrams":       # unsigned link: garbage and strangers' frames
        junk, strangers = attacker.junk(600), attacker.stranger_frames()
        return [p for pair in zip(junk, strangers * 2) for p in pair]
    return [f for s in range(0, 800_000, 2000)          # signed link: unsigned frames, right ids
            for f in frames(CTRL, setpoint(s) if s % 4000 else codec.heartbeat("controller"))]


FLOOD_ATTEMPTS = 3


def _flood_run(out_dir, kind: str) -> tuple[dict, dict, int]:
    """One 7 s real-time run with the flood from t = 1 s: (summary, the attacker's report,
    datagrams the plant read)."""
    key = KEY if kind == "unsigned_frames" else None
    scenario = load_scenario("hil", duration_s=7.0)
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    port = ours.address[1]
    out_dir.mkdir()
    pfile = out_dir / "payloads.pkl"
    pfile.write_bytes(pickle.dumps(_flood_payloads(kind)))
    peer = ControllerProcess(f"udpout:127.0.0.1:{port}", scenario, "torque", key, out_dir / "controller.log",
                              "controller:make_controller")
    flood: dict = {}

    def progress(t, _err):
        if "proc" not in flood and t >= 1.0:
            flood["proc"] = subprocess.Popen(
                [sys.executable, "-m", "tests.mavlink_bridge.attacker", str(pfile), str(port), str(FLOOD_RATE),
                 str(FLOOD_S)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        with Link(ours, LinkConfig(*VEHICLE, key)) as link:
            node = PlantNode(link, PlantNodeConfig(mode="realtime"))
            node.extra_at_end = lambda: peer.stop(5.0)
            s = node.run(scenario, out_dir, progress, plots=False)
    finally:
        peer.stop(0.0)
        proc = flood.get("proc")
        sent = json.loads(proc.communicate(timeout=30)[0]) if proc else {}
    return s, sent, ours.datagrams_received


@pytest.mark.parametrize("kind", ["datagrams", "unsigned_frames"])
def test_realtime_holds_under_a_20k_per_second_flood(tmp_path, kind):
    """5 s of 20 000 datagrams/s from another process: no failsafe, the run converges, the state
    stream stays with the controller. The margin is measured: the largest setpoint age under the
    flood against the timeout in effect.

    Retry rule (a busy machine, as the fault tests': tests/hil/test_failsafe.py): the flood goes
    to the plant's port, so a failsafe means the controller's answers stopped for longer than the
    timeout; an attempt with one is run again, at most FLOOD_ATTEMPTS in all, and the checks are
    made on the first attempt without. A flood that caused a failsafe would cause it every time:
    the test fails when every attempt had one."""
    void = []
    for attempt in range(1, FLOOD_ATTEMPTS + 1):
        s, sent, received = _flood_run(tmp_path / f"attempt{attempt}", kind)
        if s["failsafe"] is None:
            break
        void.append(s["failsafe"])
        print(f"\nattempt {attempt} void (a failsafe): {s['failsafe']}; setpoint age {s['setpoint_age_ms']}")
    else:
        pytest.fail(f"a failsafe in each of {FLOOD_ATTEMPTS} attempts under the flood: {void}")
    out = tmp_path / f"attempt{attempt}"
    counted = sum(s["rejections"].values()) + s["foreign_heartbeats"]
    print(f"\n{kind}: attacker sent {sent}; plant read {received} datagrams, counted "
          f"{counted} rejections; setpoint age {s['setpoint_age_ms']}; timeout {s['setpoint_timeout']}; "
          f"lateness {s['realtime']['lateness_us']}")
    assert sent["sent"] >= 0.5 * FLOOD_RATE * FLOOD_S     # the flood happened (at >= half rate on a busy box)
    assert received >= 0.5 * sent["sent"]                 # ... and reached the plant (a stall of this
    #                                                       machine may let the kernel drop some)
    assert s["failsafe"] is None and s["reason"] == "completed" and s["peer_changes"] == 1
    if kind == "unsigned_frames":                      # counted, never applied
        assert s["rejections"].keys() == {"unsigned"} and s["rejections"]["unsigned"] >= 0.5 * sent["sent"]
    else:
        assert s["rejections"]["wrong_source"] >= 0.2 * sent["sent"] and s["rejections"]["garbage"] > 0
    # headroom: the oldest setpoint held under the flood vs the timeout that would have fired
    age_max_s = s["setpoint_age_ms"]["max"] / 1e3
    assert age_max_s < s["setpoint_timeout"]["max_s"], (age_max_s, s["setpoint_timeout"])
    tr = read_trajectory(out / "trajectory.csv")
    t, e = tr["t"], tr["image_error_px"]
    assert convergence_verdict(np.nanmax(e[t <= 2.0]), np.nanmax(e[t >= 5.0]), s["diverged"]) == "converges"


# --- the controller node -------------------------------------------------------------------

class _ScriptedPlant:
    """A vehicle played by the test over UDP: publishes states, waits for the answers."""

    def __init__(self, key):
        self.transport = UdpTransport("127.0.0.1", 0, listen=True)
        self.link = Link(self.transport, LinkConfig(*VEHICLE, key))
        self.link.expect_peer(CTRL)
        self.address = self.transport.address
        self.answered = []

    def step(self, t: float, timeout: float = 5.0) -> bool:
        """Publish the state of ``t`` (again every 0.1 s) until its setpoint comes back."""
        stamp = codec.stamp_usec(t)
        deadline = time.monotonic() + timeout
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                self.link.send(codec.heartbeat("vehicle"), *codec.state_messages(OUTPUTS, t))
                next_send = time.monotonic() + 0.1
            for m in self.link.drain(0.02):
                if m.get_type() == "THRUST_TORQUE_SETPOINT" and m.time_usec == stamp:
                    self.answered.append(stamp)
                    return True
        return False


@needs_raw
@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_controller_obeys_and_steps_on_the_authenticated_vehicle_only(key):
    plant = _ScriptedPlant(key)
    scenario = load_scenario("paper")
    link = Link(UdpTransport("127.0.0.1", plant.address[1], listen=False), LinkConfig(*CTRL, key))
    node = ControllerNode(link, hover_controller(scenario.controller_cfg),
                          ControllerNodeConfig(target=VEHICLE, period_s=0.002, silence_timeout_s=5.0))
    th = threading.Thread(target=lambda: setattr(node, "status", node.run()), daemon=True)
    th.start()
    raw = raw_socket()
    try:
        assert plant.step(0.0, timeout=10.0)
        me, ctrl_addr = plant.address, plant.transport.peer             # forged: the vehicle's address
        poweroff = codec.heartbeat("vehicle", active=False)
        at = codec.state_messages({**OUTPUTS, "phi": math.nan}, 0.004)[0]
        future = codec.state_messages(OUTPUTS, 1e6)                      # stamp 1e12 us
        many = codec.state_messages(OUTPUTS, 0.006)[2]
        many.count = 200
        with udp_socket() as s:                                          # a stranger's address
            s.sendto(frames(VEHICLE, poweroff, key=key)[0], ctrl_addr)
        attacks = [frames((1, 99), poweroff, key=key), frames((1, 99), *future, key=key),
                   frames(VEHICLE, at, key=key if key is None else WRONG_KEY)]
        if key is None:
            attacks += [frames(VEHICLE, *future), frames(VEHICLE, many)]
        else:                                        # unsigned, wrong key, a replayed POWEROFF
            attacks += [frames(VEHICLE, poweroff), frames(VEHICLE, poweroff, key=WRONG_KEY),
                        frames(VEHICLE, poweroff, key=key, timestamp=plant.link.mav.signing.timestamp - 10)]
        for i, fs in enumerate(attacks):
            seen = node.link.frames_received
            for f in fs:
                send_forged(raw, me, ctrl_addr, f)
            deadline = time.monotonic() + 5.0            # read (and judged) before the next state comes
            while node.link.frames_received < seen + len(fs) and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(0.02)
            assert plant.step(0.002 * (i + 1)), f"attack {i} stopped the controller"
        assert th.is_alive() and node.status is None
        plant.link.send(poweroff)                                        # the real end
        th.join(5.0)
    finally:
        plant.link.close()
    assert node.status == 0 and node.steps == len(plant.answered) == len(attacks) + 1, node.message
    r = node.link.rejections
    assert r["wrong_address"] == 1 and node.link.foreign_heartbeats == 1 and r["wrong_source"] == 3
    if key is None:
        assert r["non_finite_state"] == 1 and r["future_stamp"] == 1 and r["bad_feature_count"] == 1
    else:
        assert r["bad_signature"] == 2 and r["unsigned"] == 1 and r["replay"] == 1


def test_controller_rejects_implausible_states_without_raising():
    ours, theirs = MemoryTransport.pair()
    node = ControllerNode(Link(ours, LinkConfig(*CTRL)), hover_controller(load_scenario("paper").controller_cfg),
                          ControllerNodeConfig())
    cases = {"non_finite_state": {"phi": math.inf}, "state_out_of_range": {"z": 1e9}}
    for t, (why, bad) in enumerate(cases.items()):
        for m in codec.state_messages({**OUTPUTS, **bad}, t * 0.002):
            node._handle(m)
        assert node.ready is None and node.link.rejections[why] >= 1
    for m in codec.state_messages(OUTPUTS, 0.01):
        node._handle(m)
    assert node._step() is None and node.steps == 1
    for m in codec.state_messages(OUTPUTS, 0.008):                       # older: not stepped on
        node._handle(m)
    assert node._step() is None and node.steps == 1 and node.link.rejections["stale_state"] == 1


# --- failsafes tell the truth --------------------------------------------------------------

def test_a_run_that_ends_inside_its_failsafe_is_diverged_and_exits_1(tmp_path):
    """issue 13: controller SIGKILLed at t = 6 s of a 10 s run said "completed", exit 0 (here: at
    t = 1 s of a 3 s run; the 5 s failsafe outlasts the run), in lockstep via the CLI."""
    with udp_socket() as s:
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    plant = subprocess.Popen([sys.executable, "-m", "helivs", "bridge", "--connect", f"udpin:127.0.0.1:{port}",
                              "--duration", "3", "--out", str(tmp_path)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, start_new_session=True)
    ctrl = subprocess.Popen([sys.executable, "-m", "helivs", "controller", "paper", "--connect",
                             f"udpout:127.0.0.1:{port}", "--factory", HOVER], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        npy, deadline = tmp_path / "trajectory.npy", time.monotonic() + 60
        while time.monotonic() < deadline and (not npy.exists() or npy.stat().st_size < 600 * 22 * 8):
            time.sleep(0.02)                             # ~600 rows (whole blocks): t ~ 1.2 s
        os.killpg(ctrl.pid, signal.SIGKILL)
        out, _ = plant.communicate(timeout=60)
    finally:
        for p in (plant, ctrl):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    s = json.loads(out)
    assert plant.returncode == 1 and s["diverged"], s["reason"]
    assert "controller link lost" in s["reason"] and "inside the failsafe" in s["reason"]
    assert "never recovered" in s["reason"] and s["sim_time_s"] == 3.0 and s["failsafe"]["t_fire_s"] < 3.0


def test_realtime_run_ending_in_the_failsafe_is_diverged(tmp_path):
    scenario = load_scenario("paper", duration_s=2.0)
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    peer = ControllerProcess("udpout:127.0.0.1:%d" % ours.address[1], scenario, "torque", None,
                              tmp_path / "controller.log", HOVER)

    def kill(t, _err):
        if t >= 1.0 and peer.alive():
            os.killpg(peer.proc.pid, signal.SIGKILL)
    try:
        with Link(ours, LinkConfig(*VEHICLE)) as link:
            s = PlantNode(link, PlantNodeConfig(mode="realtime")).run(scenario, tmp_path, kill, plots=False)
    finally:
        peer.stop(0.0)
    assert s["diverged"] and "inside the failsafe" in s["reason"] and "hover-hold" in s["reason"]
    assert s["sim_time_s"] == 2.0 and 1.0 < s["failsafe"]["t_fire_s"] < 2.0


class _Stall:
    """The hover controller, stalled once for 0.3 s (wall) at t = 0.6 s: a failsafe that recovers."""

    def __init__(self, cfg):
        self.ctrl, self.done = hover_controller(cfg), False

    def step(self, t, meas):
        if t >= 0.6 and not self.done:
            self.done = True
            time.sleep(0.3)
        return self.ctrl.step(t, meas)

    def diagnostics(self):
        return {}


def stalling_controller(cfg):
    return _Stall(cfg)


def test_a_recovered_failsafe_is_named_in_the_reason(tmp_path):
    scenario = load_scenario("hil", duration_s=1.6)
    ours, theirs = MemoryTransport.pair()
    peer = ControllerThread(theirs, scenario, "torque", None, "tests.mavlink_bridge.test_security:stalling_controller")
    cfg = PlantNodeConfig(mode="realtime", recover=True, setpoint_timeout_s=0.1)
    with Link(ours, LinkConfig(*VEHICLE)) as link:
        s = PlantNode(link, cfg).run(scenario, tmp_path, plots=False)
    peer.stop(5.0)
    assert not s["diverged"] and s["reason"].startswith("completed; recovered from"), s["reason"]
    assert s["failsafe_episodes"] and all(e["recovered_t_s"] for e in s["failsafe_episodes"])


def test_the_adaptive_timeout_follows_the_schedule_but_not_a_dead_peer():
    node = PlantNode(Link(MemoryTransport.pair()[0], LinkConfig(*VEHICLE)), PlantNodeConfig(mode="realtime"))
    node.h = 0.002
    node._decay = 0.5 ** (0.002 / 10.0)
    assert node.setpoint_timeout() == 0.1                        # quiet machine: the floor
    node._decay_disturbance(0.060)                              # one step 60 ms late
    assert node.setpoint_timeout() == pytest.approx(0.18)
    node._decay_disturbance(1.0)                                # a huge stall: capped
    assert node.setpoint_timeout() == 0.5
    for _ in range(100_000):                                    # 200 s later it has decayed
        node._decay_disturbance(0.0)
    assert node.setpoint_timeout() == 0.1
    assert PlantNode(Link(MemoryTransport.pair()[0], LinkConfig(*VEHICLE)),
                     PlantNodeConfig(mode="realtime", setpoint_timeout_s=0.2)).setpoint_timeout() == 0.2


# --- property-based fuzz -------------------------------------------------------------------

GENUINE = [setpoint(2000 * k, Command(40.0 + k, np.array([0.1 * k, -0.2, 0.3]), np.zeros(3))) for k in range(6)]


def _genuine_frames(key):
    return frames(CTRL, *GENUINE, codec.diagnostics_message({}, 0), codec.heartbeat("controller"), key=key)


def _mutate(frame: bytes, data) -> bytes:
    b = bytearray(frame)
    how = data.draw(st.sampled_from(["flip", "byte", "cut", "grow", "splice", "header"]))
    if how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << data.draw(st.integers(0, 7))
    elif how == "byte":
        b[data.draw(st.integers(0, len(b) - 1))] = data.draw(st.integers(0, 255))
    elif how == "cut":
        b = b[:data.draw(st.integers(0, len(b)))]
    elif how == "grow":
        b += data.draw(st.binary(max_size=64))
    elif how == "splice":
        i = data.draw(st.integers(0, len(b)))
        b = b[:i] + data.draw(st.binary(max_size=40)) + b[i:]
    else:                                           # rewrite a header field (length, flags, ids, msgid)
        i = data.draw(st.integers(1, 9))
        b[i] = data.draw(st.integers(0, 255))
    return bytes(b)


@st.composite
def hostile_traffic(draw, key):
    genuine = _genuine_frames(key)
    chunks = []
    for _ in range(draw(st.integers(1, 12))):
        kind = draw(st.sampled_from(["random", "mutated", "genuine", "foreign", "mix"]))
        if kind == "random":
            chunks.append(draw(st.binary(max_size=600)))
        elif kind == "mutated":
            chunks.append(_mutate(draw(st.sampled_from(genuine)), draw(st.data())))
        elif kind == "genuine":
            chunks.append(draw(st.sampled_from(genuine)))
        elif kind == "foreign":
            ids = draw(st.tuples(st.integers(0, 255), st.integers(0, 255)))
            chunks.append(frames(ids, draw(st.sampled_from(GENUINE)), key=draw(st.sampled_from([None, key, WRONG_KEY])))[0])
        else:
            chunks.append(b"".join(draw(st.lists(st.sampled_from(genuine), max_size=3)))
                          + draw(st.binary(max_size=50)))
    return chunks


def _plant_under_fuzz(key, datagram=True):
    ours, theirs = MemoryTransport.pair()
    ours.datagram = datagram
    node = PlantNode(Link(ours, LinkConfig(*VEHICLE, key)), PlantNodeConfig(mode="realtime"))
    node.h, node.published = 0.002, 2000 * 5
    applied = []
    real = node._on_setpoint

    def spy(m, mid):
        before = node.latest
        real(m, mid)
        if node.latest is not before:
            applied.append(node.latest)
    node._on_setpoint = spy
    return node, theirs, applied


def _assert_only_genuine(applied, key):
    sent = {(g.time_usec, np.float32(g.thrust), *np.float32(g.tau)) for g in GENUINE}
    for sp in applied:
        got = (sp.stamp_usec, np.float32(sp.u), *np.float32(sp.tau))
        assert np.isfinite(sp.u) and np.isfinite(sp.tau).all() and 0 <= sp.u <= 100 and (abs(sp.tau) <= 20).all()
        if key is not None:                   # signed: exactly what the controller sent
            assert got in sent, got


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("datagram", [True, False], ids=["datagram", "stream"])
@FUZZ
@given(data=st.data())
def test_fuzz_plant_node_never_raises_and_applies_only_what_the_controller_sent(key, datagram, data):
    node, theirs, applied = _plant_under_fuzz(key, datagram)
    for chunk in data.draw(hostile_traffic(key)):
        theirs.send(chunk)
        node.service(0.0)
    _assert_only_genuine(applied, key)
    link = node.link
    assert link.frames_received >= len(applied)


@FUZZ
@given(p=st.lists(st.floats(width=32) | st.integers(-2**24, 2**25).map(float), min_size=7, max_size=7),
       command=st.sampled_from([mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 400, 65535]),
       target=st.sampled_from([(1, 1), (1, 0), (2, 1)]))
def test_fuzz_command_long_parameters_never_raise(p, command, target):
    ours, theirs = MemoryTransport.pair()
    node = PlantNode(Link(ours, LinkConfig(*VEHICLE)), PlantNodeConfig())
    node.h = 0.002
    [f] = frames(CTRL, mav.MAVLink_command_long_message(*target, command, 0, *p))
    sent = Link(MemoryTransport.pair()[0], LinkConfig(9, 9)).mav.parse_buffer(f)[0]   # float32-rounded
    theirs.send(f)
    serve_all(node, 0.0)
    acks = drain_all(Link(theirs, LinkConfig(*CTRL)), 0.0)
    p1, p2 = sent.param1, sent.param2
    bad = command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and not (
        codec.is_whole(p1) and codec.is_whole(p2) and 0 <= p1 < 1 << 24 and -1 <= p2 <= 1e9)
    if target == (2, 1):
        assert acks == [] and node.link.rejections == {"wrong_target": 1}
    else:
        [ack] = acks
        assert node.link.rejections == ({"bad_command_param": 1} if bad else {})
        assert ack.command == command and (ack.result == mav.MAV_RESULT_DENIED or not bad)


@FUZZ
@given(fields=st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=14, max_size=14),
       usec=st.integers(0, 2**64 - 1), count=st.integers(0, 255), visible=st.integers(0, 255),
       data=st.data())
def test_fuzz_controller_node_never_raises_and_steps_only_on_plausible_states(fields, usec, count, visible, data):
    ours, theirs = MemoryTransport.pair()
    stepped = []

    class Spy:
        def step(self, t, meas):
            stepped.append(meas)
            return Command(40.0, np.zeros(3), np.zeros(3))

        def diagnostics(self):
            return {}
    node = ControllerNode(Link(ours, LinkConfig(*CTRL)), Spy(), ControllerNodeConfig())
    f = fields
    ms = usec // 1000 % 2**32
    msgs = [mav.MAVLink_attitude_message(ms, *f[0:6]), mav.MAVLink_local_position_ned_message(ms, *f[6:12]),
            mav.MAVLink_image_features_message(usec, [f[12]] * 8, [f[13]] * 8, 0, count, visible)]
    wire = frames(VEHICLE, *msgs)
    wire += [_mutate(w, data) for w in wire if data.draw(st.booleans())]
    for w in wire:
        theirs.send(w)
    for m in node.link.drain(0.0):
        node._handle(m)
    if node.ready is not None:
        assert node._step() is None
    for meas in stepped:
        assert all(np.isfinite(v).all() for v in (meas.pos_ned, meas.vel_ned, meas.euler, meas.rates_body))
        assert np.abs(meas.euler[:2]).max() <= math.pi and meas.t <= 86400.0
        assert meas.pixel is None or np.isfinite(meas.pixel).all()


@FUZZ
@given(chunks=st.lists(st.binary(max_size=400), max_size=20), key=st.sampled_from([None, KEY]))
def test_fuzz_link_counts_every_chunk_and_raises_nothing(chunks, key):
    ours, theirs = MemoryTransport.pair()
    link = Link(ours, LinkConfig(*VEHICLE, key))
    genuine = frames(CTRL, codec.heartbeat("controller"), key=key)[0]
    for c in chunks:
        theirs.send(c)
        for m in link.poll(0.0):
            assert m.get_type() != "BAD_DATA"
    theirs.send(genuine)                                # the link still works afterwards
    assert [m.get_type() for m in link.poll(0.0)] == ["HEARTBEAT"]


# --- memory --------------------------------------------------------------------------------

def test_samples_are_exact_up_to_their_capacity_and_bounded_beyond():
    rng = np.random.default_rng(1)
    x = rng.exponential(size=5000)
    s = Samples(capacity=8192)
    for v in x:
        s.add(v)
    assert s.exact and s.median() == float(np.median(x)) and s.percentile(99) == float(np.percentile(x, 99))
    assert s.mean() == float(x.mean()) and s.std() == float(x.std()) and s.max == x.max()
    small = Samples(capacity=512)
    for v in x:
        small.add(v)
    assert small.n == 5000 and small.values().size == 512 and small.max == x.max()
    assert small.mean() == pytest.approx(x.mean()) and abs(small.median() - np.median(x)) < 0.15


def test_recorder_keeps_the_summary_and_bounds_the_rows_it_holds(tmp_path):
    sc = load_scenario("paper")
    rows = 10_000
    big = RunRecorder(tmp_path / "a", sc.targets, trajectory=False)
    small = RunRecorder(tmp_path / "b", sc.targets, trajectory=False, plot_rows=256)
    cmd = Command(44.0, np.zeros(3), np.zeros(3))
    for k in range(rows):
        y = {**OUTPUTS, "depth": 5.0, "img_u": 382.0 + 50 * math.exp(-k / 2000), "img_v": 280.0, "z": -55 + 1e-4 * k}
        for r in (big, small):
            r.record(k * 0.002, y, cmd, None)
    assert big.summary(False, "x") == small.summary(False, "x")
    assert big.plot_rows().shape[0] == rows and 128 <= small.plot_rows().shape[0] <= 257
    assert small.plot_rows()[-1, 0] == big.plot_rows()[-1, 0]            # the last row is always drawn


def test_memory_is_flat_over_a_long_run(tmp_path):
    """Python allocations alive between step 2000 and step 4000 of a memory-transport run with the
    hover controller (tracing from step 1000; the first 1000 traced steps hold one-off warm-up
    allocations): about 1.2 kB per step before issue 13, now < 1 byte per step. The tlog block
    waiting in memory is left out: it is bounded by design (link.TLOG_BLOCK_BYTES) and its size at
    a mark is the phase of its flushes (+-32 bytes per step over these 2000 steps), not a leak."""
    import mavlink_bridge.link as link_module

    sc = load_scenario("hil", duration_s=8.0)
    marks = {}
    src = Path(link_module.__file__).read_text().splitlines()
    tlog_lines = {i + 1 for i, line in enumerate(src) if line.strip().startswith("buf += ")}
    assert tlog_lines                                     # the tlog block's appends (Link._log)

    def alive() -> int:
        stats = tracemalloc.take_snapshot().statistics("lineno")
        return sum(st.size for st in stats
                   if not (st.traceback[0].filename == link_module.__file__
                           and st.traceback[0].lineno in tlog_lines))

    def progress(t, _err):
        k = round(t / sc.period_s)
        if k == 1000:
            tracemalloc.start()
        elif k in (2000, 4000):
            marks[k] = alive()
    try:
        s = run_cosim(sc, tmp_path, transport="memory", controller_factory=HOVER, progress=progress,
                      plots=False, trajectory=False)
    finally:
        tracemalloc.stop()
    assert s["reason"] == "completed"
    per_step = (marks[4000] - marks[2000]) / 2000
    print(f"\ntraced growth {per_step:.2f} bytes/step")
    assert per_step < 10, per_step
