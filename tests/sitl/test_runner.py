"""``helivs sitl`` runner: clear errors (missing binary, busy port) and, against a fake
arducopter-heli written here (servo packets to UDP 9002 in lockstep + MAVLink on TCP 5760), the
setup sequence up to the EKF-not-ready and arming-refused explanations. A real SITL run is in
test_sitl_binary.py (skipped without a binary)."""
from __future__ import annotations

import json
import socket
import stat
import sys
import textwrap

import pytest

from helivs import cli
from sitl import runner

FAKE = textwrap.dedent('''\
    #!{python}
    """Fake arducopter-heli: the parts of SITL's behaviour the runner's setup relies on."""
    import os, select, socket, struct, sys, time
    from pymavlink.dialects.v20 import ardupilotmega as apm
    args = sys.argv[1:]
    assert args[args.index("--model") + 1].startswith("JSON"), args
    assert os.path.exists(args[args.index("--defaults") + 1])
    mode = os.environ["FAKE_AP_MODE"]
    srv = socket.socket(); srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 5760)); srv.listen(1)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); udp.settimeout(0.1)
    conn = None
    class W:
        def write(self, b):
            if conn is not None:
                conn.sendall(b)
    ap = apm.MAVLink(W(), 1, 1); parser = apm.MAVLink(None, 1, 1)
    custom_mode, frame, t_end = 0, 0, time.monotonic() + 60
    ekf_ready = mode != "never_ready"
    rc_live_frame = 2400 if mode == "late_rc" else 1200     # SITL's RC input starts after boot
    interlock_enabled = True                                  # RC8 = 1800 reads MIDDLE = enabled
    while time.monotonic() < t_end:
        udp.sendto(struct.pack("<HHI16H", 18458, 1200, frame, *([1500] * 7 + [1900] + [0] * 8)), ("127.0.0.1", 9002))
        try:
            udp.recvfrom(4096)
        except socket.timeout:
            continue
        frame += 1
        if conn is None and select.select([srv], [], [], 0)[0]:
            conn, _ = srv.accept()
        if conn is None:
            continue
        rc_live = frame >= rc_live_frame
        if frame == rc_live_frame:       # RC input starts ...
            ap.statustext_send(apm.MAV_SEVERITY_INFO, b"RCInput: decoding UDP (Pulses)")
        if frame == rc_live_frame + 60:  # ... and RC8 is read ~50 ms later (measured 1.80 -> 1.85 s):
            interlock_enabled = True     # an interlock command sent in between is overwritten
            ap.statustext_send(apm.MAV_SEVERITY_INFO, b"RC8: MotorInterlock MIDDLE")
        if frame % 600 == 0:
            ap.heartbeat_send(apm.MAV_TYPE_HELICOPTER, apm.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, custom_mode, 3)
            ready = ekf_ready and not interlock_enabled
            ap.sys_status_send(0, 0, 0x10000000 if ready else 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            if rc_live:
                ap.rc_channels_send(frame // 1200 * 1000, 16, *([1500] * 7 + [1800] + [0] * 10), 255)
            if ekf_ready:
                ap.local_position_ned_send(frame // 1200 * 1000, 0, 0, 0, 0, 0, 0)
            else:
                ap.statustext_send(apm.MAV_SEVERITY_CRITICAL, b"PreArm: EKF3 waiting for GPS config data")
            if interlock_enabled:
                ap.statustext_send(apm.MAV_SEVERITY_CRITICAL, b"PreArm: Motor Interlock Enabled")
        if select.select([conn], [], [], 0)[0]:
            data = conn.recv(65536)
            if not data:
                break
            for m in parser.parse_buffer(data) or ():
                if m.get_type() != "COMMAND_LONG":
                    continue
                result = apm.MAV_RESULT_ACCEPTED
                if m.command == apm.MAV_CMD_DO_SET_MODE:
                    custom_mode = int(m.param2)
                elif m.command == apm.MAV_CMD_DO_AUX_FUNCTION and int(m.param1) == 32:
                    interlock_enabled = int(m.param2) != 0   # before RC input starts it is overwritten
                elif m.command == apm.MAV_CMD_COMPONENT_ARM_DISARM:
                    ap.statustext_send(apm.MAV_SEVERITY_CRITICAL, b"Arm: the fake autopilot stops here")
                    result = apm.MAV_RESULT_FAILED
                ap.command_ack_send(m.command, result)
''')


def _ports_free() -> bool:
    try:
        runner.check_tcp_port_free(5760, "test")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 9002))
        s.close()
        return True
    except (runner.SitlError, OSError):
        return False


@pytest.fixture()
def fake_binary(tmp_path):
    p = tmp_path / "arducopter-heli"
    p.write_text(FAKE.format(python=sys.executable))
    p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return p


def test_missing_binary_and_env_default(monkeypatch, capsys, tmp_path):
    monkeypatch.delenv(runner.ARDUPILOT_ENV, raising=False)
    assert cli.main(["sitl", "ardupilot", "--out", str(tmp_path)]) == 2
    assert runner.ARDUPILOT_ENV in capsys.readouterr().err
    monkeypatch.setenv(runner.ARDUPILOT_ENV, str(tmp_path / "nope"))
    assert cli.main(["sitl", "ardupilot", "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "plain").write_text("x")
    assert cli.main(["sitl", "px4", "--binary", str(tmp_path / "plain"), "--out", str(tmp_path)]) == 2
    assert "not an executable" in capsys.readouterr().err


def test_busy_ports_are_explained():
    s = socket.socket()
    s.bind(("0.0.0.0", 0))
    s.listen(1)
    try:
        with pytest.raises(runner.SitlError, match="busy"):
            runner.check_tcp_port_free(s.getsockname()[1], "ArduPilot SITL serial0")
    finally:
        s.close()


def test_param_file_has_heli_defaults_and_thrust_as_collective(tmp_path):
    text = runner.write_param_file(tmp_path / "p.parm").read_text()
    lines = text.splitlines()
    for line in ("FRAME_CLASS 6", "GUID_OPTIONS 8", "H_COL_MIN 1460", "H_COL_MAX 1740", "H_COL_ANG_MAX 12",
                 "H_RSC_MODE 2", "COMPASS_OFS_X 2.8749", "INS_ACC3SCAL_Z 1.0", "SIM_MAG1_OFS_X 2.8749"):
        assert line in lines
    assert "ATC_HOVR_ROL_TRM 0" in lines and "ATC_HOVR_ROL_TRM 320" not in lines   # the override wins


@pytest.mark.skipif(not _ports_free(), reason="UDP 9002 / TCP 5760 in use on this machine")
@pytest.mark.parametrize("mode, expect", [("refuse_arm", ["arming refused", "the fake autopilot stops here"]),
                                          ("late_rc", ["arming refused", "the fake autopilot stops here"]),
                                          ("never_ready", ["not ready to arm", "PreArm: EKF3 waiting"])])
def test_setup_sequence_against_a_fake_sitl(fake_binary, tmp_path, monkeypatch, capsys, mode, expect):
    monkeypatch.setenv("FAKE_AP_MODE", mode)
    out = tmp_path / "run"
    # the fake's clock runs as fast as the physics answers (~8x the wall clock here), the runner's
    # answers to it in wall time: 10 s of vehicle time leave a busy machine ~1 s of wall clock
    # to send the interlock command (3 s, ~0.25 s, was missed once with the suite in two workers
    # beside two CPU hogs); never_ready waits all of it, ~1.3 s
    status = cli.main(["sitl", "ardupilot", "--binary", str(fake_binary), "--out", str(out), "--ready-timeout", "10",
                          "--camera-rate", "20"])
    err = capsys.readouterr().err
    assert status == 2, err
    for e in expect:
        assert e in err
    summary = json.loads((out / "summary.json").read_text())      # written on every exit
    assert summary["diverged"] and expect[0] in summary["reason"] and expect[1] in " ".join(summary["prearm_texts"])
    if mode != "never_ready":     # the interlock went low after RC input started: pre-arm passed
        assert "ready" in summary["milestones_vehicle_s"]
        assert summary["milestones_vehicle_s"]["ready"] > (2.0 if mode == "late_rc" else 1.0)
        # ... at the first command: sent after RC8 was read, it was not overwritten
        assert not any("interlock low again" in e["what"] for e in summary["events"]), [e["what"][:60] for e in summary["events"]]
    assert (out / "autopilot.tlog").stat().st_size > 0
    assert "GUID_OPTIONS 8" in (out / "sitl" / "helivs-heli.parm").read_text()
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(out / "autopilot.tlog"), dialect="ardupilotmega")
    types = set()
    while (m := log.recv_match()) is not None:
        types.add(m.get_type())
    log.close()
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "SYS_STATUS"} <= types
    assert _ports_free()                                  # SITL stopped, ports released
