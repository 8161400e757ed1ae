"""``helivs sitl ardupilot|px4 --binary PATH [SCENARIO]``: fly the controller through a SITL autopilot.

ArduPilot (docs/sitl.md has the full sequence and the reasons):

1. Checks: the binary exists and is executable; UDP 9002 (JSON physics) and TCP 5760 (SITL's
   serial0) are free.
2. Starts the JSON physics server (ardupilot_json.py: the FMU, on the ground below the
   scenario's start point) and ``BINARY --model JSON:127.0.0.1 --speedup S --defaults FILE -I0
   --home LAT,LON,ALT,0 -w`` in DIR/sitl (log: DIR/sitl/arducopter.log). FILE is ArduPilot's
   copter-heli.parm values plus GUID_OPTIONS 8 (SET_ATTITUDE_TARGET thrust = collective) and
   ATC_HOVR_ROL_TRM 0 (the FMU has no tail-rotor side force); ``--defaults`` replaces it.
3. Connects to tcp:127.0.0.1:5760 as a ground station (router.py), asks for SYS_STATUS,
   ATTITUDE and LOCAL_POSITION_NED, sets the motor interlock low (MAV_CMD_DO_AUX_FUNCTION 218,
   function 32, switch low): SITL's RC8 starts high and arming is refused while it is high.
4. Waits until ready to arm: SYS_STATUS health has MAV_SYS_STATUS_PREARM_CHECK and the EKF
   publishes LOCAL_POSITION_NED (it uses GPS). ``--ready-timeout`` s of vehicle time, else
   "EKF not ready" with the autopilot's last STATUSTEXTs.
5. GUIDED while disarmed (after arming, mode changes wait for the rotor run-up), arms (refusal:
   the MAV_RESULT and the PreArm/Arm STATUSTEXTs), interlock high, MAV_CMD_NAV_TAKEOFF to the
   scenario's height (an air start falls before the rotor has run up: the vehicle starts on the
   ground and climbs); waits until the FMU is within 1 m of z0 and slower than 0.3 m/s for 2 s.
6. Engages: starts the controller process (rate mode, via the router), the camera node (the
   FMU's image features as IMAGE_FEATURES at ``--camera-rate``) and records the FMU truth for
   ``duration_s`` of vehicle time from then (t = 0 of the results = engagement).
7. Ends: POWEROFF heartbeat to the controller, stops the SITL process group.

Outputs in DIR (default runs/sitl-ardupilot-<scenario>): trajectory.csv (FMU truth; u, tau are
the FMU inputs the servo map produced), summary.json, figures, link.tlog (controller link),
autopilot.tlog (the ArduPilot link, both directions), controller.log, sitl/.

Exit status: 0 run completed, 1 run diverged / controller failed, 2 setup error (message).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np

from controller.types import Command
from mavlink_bridge.cosim import ControllerProcess
from run_core.direct import divergence_reason
from run_core.results import RunRecorder
from sitl.ardupilot_json import ArduPilotJsonPhysics, JsonPhysicsServer
from sitl.heli_servos import (
    ArduPilotCollective,
    RotorParams,
    VehicleParams,
    collective_for_thrust,
    px4_thrust_command,
)
from sitl.px4_hil import Px4HilModel, Px4SimulatorServer
from sitl.router import Router, TcpStream, UdpPeer

log = logging.getLogger("helivs.sitl")

ARDUPILOT_ENV = "HELIVS_ARDUPILOT_SITL"
PX4_ENV = "HELIVS_PX4_SITL"
SITL_TCP_PORT = 5760
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
COPTER_MODE_GUIDED = 4
AUX_MOTOR_INTERLOCK = 32
PX4_OFFBOARD_MAIN_MODE = 6
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)   # ArduPilot SITL's default (CMAC)

#: Values of ArduPilot's Tools/autotest/default_params/copter-heli.parm (rate/angle tune, swash
#: and RSC settings of the SITL heli; RCn_* calibration omitted: SITL's defaults match them).
COPTER_HELI_PARM = {
    "FRAME_CLASS": 6, "BATT_MONITOR": 4,
    "INS_ACCOFFS_X": 0.001, "INS_ACCOFFS_Y": 0.001, "INS_ACCOFFS_Z": 0.001,
    "INS_ACCSCAL_X": 1.001, "INS_ACCSCAL_Y": 1.001, "INS_ACCSCAL_Z": 1.001,
    "INS_ACC2OFFS_X": 0.001, "INS_ACC2OFFS_Y": 0.001, "INS_ACC2OFFS_Z": 0.001,
    "INS_ACC2SCAL_X": 1.001, "INS_ACC2SCAL_Y": 1.001, "INS_ACC2SCAL_Z": 1.001,
    "ATC_INPUT_TC": 0.20, "ATC_ANG_PIT_P": 6, "ATC_ANG_RLL_P": 4, "ATC_ANG_YAW_P": 5.8,
    "ATC_RAT_PIT_P": 0.024, "ATC_RAT_PIT_I": 0.095, "ATC_RAT_PIT_D": 0.002, "ATC_RAT_PIT_FF": 0.19,
    "ATC_RAT_PIT_IMAX": 0.4, "ATC_RAT_PIT_ILMI": 0.1, "ATC_RAT_PIT_FLTD": 0, "ATC_RAT_PIT_FLTE": 20,
    "ATC_RAT_PIT_FLTT": 20,
    "ATC_RAT_RLL_P": 0.06, "ATC_RAT_RLL_I": 0.105, "ATC_RAT_RLL_D": 0.0001, "ATC_RAT_RLL_FF": 0.21,
    "ATC_RAT_RLL_IMAX": 0.4, "ATC_RAT_RLL_ILMI": 0.1, "ATC_RAT_RLL_FLTD": 0, "ATC_RAT_RLL_FLTE": 20,
    "ATC_RAT_RLL_FLTT": 20,
    "ATC_RAT_YAW_P": 0.24685, "ATC_RAT_YAW_I": 0.0245, "ATC_RAT_YAW_D": 0.0039, "ATC_RAT_YAW_FF": 0.0,
    "ATC_RAT_YAW_IMAX": 1, "ATC_RAT_YAW_ILMI": 0, "ATC_RAT_YAW_FLTD": 0, "ATC_RAT_YAW_FLTE": 0,
    "ATC_RAT_YAW_FLTT": 20,
    "ATC_ACCEL_P_MAX": 60000, "ATC_ACCEL_R_MAX": 60000, "ATC_ACCEL_Y_MAX": 60000,
    "H_COL_MAX": 1740, "H_COL_MIN": 1460, "H_COL_ANG_MAX": 10, "H_COL_ANG_MIN": -2,
    "H_RSC_MODE": 2, "H_RSC_SETPOINT": 66, "RPM1_TYPE": 10, "IM_ACRO_COL_EXP": 0.2,
    "PSC_VELXY_D": 0.5, "SERVO8_MIN": 1000, "SERVO8_MAX": 2000,
    "FLTMODE1": 7, "FLTMODE2": 9, "FLTMODE3": 6, "FLTMODE4": 3, "FLTMODE5": 5,
}
#: helivs overrides (docs/sitl.md).
HELIVS_OVERRIDES = {
    "GUID_OPTIONS": 8,          # SET_ATTITUDE_TARGET.thrust is collective, not a climb rate
    "ATC_HOVR_ROL_TRM": 0,      # the FMU has no tail-rotor side force: it hovers level
    "SERIAL0_BAUD": 921,        # stream budget of the GCS/controller link (tcp:5760)
}


class SitlError(RuntimeError):
    """A setup problem explained for the user (missing binary, busy port, EKF, arming...)."""


# --- helpers -------------------------------------------------------------------------------

def resolve_binary(path: str | None, env: str, what: str) -> Path:
    """The SITL binary from ``--binary`` or the environment variable; SitlError if unusable."""
    spec = path or os.environ.get(env)
    if not spec:
        raise SitlError(f"no {what} SITL binary: pass --binary PATH or set {env} "
                        f"(SITL binaries are built from the autopilot's source, not installed by helivs)")
    p = Path(spec).expanduser()
    if not p.exists():
        raise SitlError(f"{what} SITL binary {p} does not exist")
    if not p.is_file() or not os.access(p, os.X_OK):
        raise SitlError(f"{what} SITL binary {p} is not an executable file")
    return p.resolve()


def check_tcp_port_free(port: int, what: str) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # only a listener blocks (not TIME_WAIT)
    try:
        s.bind(("0.0.0.0", port))
    except OSError as exc:
        raise SitlError(f"TCP port {port} ({what}) is busy ({exc.strerror}): is another SITL running?") from None
    finally:
        s.close()


def write_param_file(path: Path, extra: dict | None = None) -> Path:
    lines = ["# helivs: ArduPilot copter-heli.parm values + helivs overrides (docs/sitl.md)"]
    for k, v in {**COPTER_HELI_PARM, **HELIVS_OVERRIDES, **(extra or {})}.items():
        lines.append(f"{k} {v}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _kill_group(proc: subprocess.Popen, grace: float = 5.0) -> None:
    if proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            return
        try:
            proc.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _start(cmd: list[str], cwd: Path, env: dict | None, log_path: Path) -> subprocess.Popen:
    """Start the SITL process in its own session (so its whole group can be stopped)."""
    with open(log_path, "wb") as logf:
        try:
            return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as exc:
            raise SitlError(f"cannot start {cmd[0]}: {exc.strerror or exc}") from None


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


# --- the run -------------------------------------------------------------------------------

class SitlRun:
    """Shared machinery: physics server, router, controller, camera, recorder."""

    autopilot = "sitl"

    def __init__(self, scenario, out: Path, binary: Path, camera_rate_hz: float = 50.0, speedup: float = 1.0,
                 ready_timeout_s: float = 180.0, climb_timeout_s: float = 120.0, factory: str = "controller:make_controller"):
        self.scenario, self.out, self.binary = scenario, out, binary
        self.camera_period = 1.0 / camera_rate_hz
        self.speedup = speedup
        self.ready_timeout_s, self.climb_timeout_s = ready_timeout_s, climb_timeout_s
        self.factory = factory
        self.proc: subprocess.Popen | None = None
        self.router = None
        self.controller = None
        self.events: list[tuple[float, str]] = []
        p = scenario.plant_params
        self.start_xy = (p["x0"], p["y0"])
        self.z0 = p["z0"]
        self.veh = VehicleParams.from_params(p)

    # subclasses: vehicle_time(), pump(timeout), body (GroundedPlant), physics_stats()
    def note(self, text: str) -> None:
        t = self.vehicle_time()
        self.events.append((t, text))
        log.info("[t = %7.2f s] %s", t, text)

    def check_alive(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise SitlError(f"the {self.autopilot} SITL process exited with status {self.proc.returncode}; "
                            f"its last output:\n{_tail(self.sitl_log)}")

    def wait_for(self, cond, vehicle_timeout_s: float, what: str, wall_timeout_s: float | None = None) -> None:
        """Pump until cond() (vehicle-clock timeout, and a wall-clock cap for a stalled SITL)."""
        t0, w0 = self.vehicle_time(), time.monotonic()
        wall = wall_timeout_s if wall_timeout_s is not None else 3.0 * vehicle_timeout_s / min(self.speedup, 1.0) + 30.0
        while not cond():
            self.pump(0.01)
            self.check_alive()
            if self.vehicle_time() - t0 > vehicle_timeout_s or time.monotonic() - w0 > wall:
                raise SitlError(f"{what} (waited {self.vehicle_time() - t0:.1f} s of vehicle time, "
                                f"{time.monotonic() - w0:.1f} s wall clock){self._texts()}")

    def _texts(self, since: float = 0.0, n: int = 8) -> str:
        texts = list(dict.fromkeys(t for w, _s, t in self.router.statustexts if w >= since))[-n:] if self.router else []
        return ("; autopilot said: " + " | ".join(texts)) if texts else ""

    def command_ack(self, command: int, params, what: str, timeout_s: float = 5.0, retries: int = 3) -> object:
        """Send a COMMAND_LONG until acknowledged; SitlError on refusal (with STATUSTEXTs)."""
        from pymavlink.dialects.v20 import ardupilotmega as apm
        for attempt in range(retries):
            w0 = time.monotonic()
            self.router.command(command, *params, confirmation=attempt)
            try:
                self.wait_for(lambda: command in self.router.acks, timeout_s, f"no COMMAND_ACK for {what}",
                              wall_timeout_s=timeout_s * 4 + 5)
            except SitlError:
                if attempt == retries - 1:
                    raise
                continue
            ack = self.router.acks[command]
            if ack.result in (apm.MAV_RESULT_ACCEPTED, apm.MAV_RESULT_IN_PROGRESS):
                return ack
            name = {v: k for k, v in vars(apm).items() if k.startswith("MAV_RESULT_")}.get(ack.result, ack.result)
            self.pump(0.3)
            raise SitlError(f"{what} refused ({name}){self._texts(w0 - 1.0)}")
        raise SitlError(f"no COMMAND_ACK for {what}")

    # --- engagement --------------------------------------------------------------------
    def start_controller(self) -> None:
        sc = dataclasses.replace(self.scenario, period_s=self.camera_period)
        url = "udpout:127.0.0.1:%d" % self.router.ctl.address[1]
        self.controller = ControllerProcess(url, sc, "rate", None, self.out / "controller.log", self.factory)

    def fly(self) -> dict:
        """Engage and record ``duration_s`` of vehicle time; returns the summary."""
        rec = RunRecorder(self.out, self.scenario.targets)
        self.router.forwarding = True
        self.start_controller()
        t_engage = self.vehicle_time()
        self.note("engaged: controller and camera started")
        next_cam = t_engage
        diverged, reason = False, "completed"
        errs = []
        try:
            while True:
                self.pump(0.002)
                self.check_alive()
                t = self.vehicle_time()
                if t < next_cam:
                    if not self.controller.alive():
                        diverged, reason = True, "controller exited during the run"
                        break
                    continue
                while next_cam <= t:
                    next_cam += self.camera_period
                y = self.body.y
                self.router.publish_features(y, t)
                u, tau = self.actuator_inputs()
                sp = self.router.last_setpoint
                rates = np.array(sp[2]) if sp else np.full(3, np.nan)
                err = rec.record(t - t_engage, y, Command(u, np.asarray(tau), rates), self.router.diag)
                errs.append(err)
                bad = divergence_reason(y)
                if bad:
                    diverged, reason = True, bad
                    break
                if t - t_engage >= self.scenario.duration_s:
                    break
        finally:
            self.router.end_controller()
            ctl = self.controller.stop(5.0) if self.controller else {}
        finite = [e for e in errs if e == e]
        extra = {"transport": f"sitl-{self.autopilot}", "controller_mode": "rate", "scenario": self.scenario.name,
                 "autopilot_binary": str(self.binary), "engaged_at_vehicle_time_s": t_engage,
                 "camera_rate_hz": 1.0 / self.camera_period,
                 "image_error_initial_px": finite[0] if finite else None,
                 "image_error_final_px": finite[-1] if finite else None,
                 "events": [{"t": t, "what": w} for t, w in self.events],
                 "statustexts": [t for _w, _s, t in self.router.statustexts][-30:],
                 "router": dict(self.router.counts), "physics": self.physics_stats(),
                 "touchdowns": [dataclasses.asdict(d) | {"hard": d.hard} for d in self.body.touchdowns],
                 **ctl}
        if ctl.get("controller_exit_code") not in (0, None) and not diverged:
            diverged, reason = True, f"controller exited with status {ctl['controller_exit_code']}"
        return rec.finish(diverged, reason, extra)

    def climb_done(self, hold_s: float = 2.0):
        state = {"since": None}

        def cond() -> bool:
            y = self.body.y
            ok = (not self.body.on_ground and abs(y["z"] - self.z0) < 1.0
                  and math.sqrt(y["vx"] ** 2 + y["vy"] ** 2 + y["vz"] ** 2) < 0.3)
            t = self.vehicle_time()
            if not ok:
                state["since"] = None
                return False
            if state["since"] is None:
                state["since"] = t
            return t - state["since"] >= hold_s
        return cond

    def close(self) -> None:
        if self.controller is not None:
            self.controller.stop(0.0)
        if self.proc is not None:
            _kill_group(self.proc)
        if self.router is not None:
            self.router.close()
        for obj in (getattr(self, "server", None), getattr(self, "physics", None), getattr(self, "model", None)):
            if obj is not None:
                obj.close()


class ArduPilotRun(SitlRun):
    """The ArduPilot sequence of the module docstring."""

    autopilot = "ardupilot"

    def __init__(self, *a, defaults: Path | None = None, home=DEFAULT_HOME, json_port: int = 9002, **kw):
        super().__init__(*a, **kw)
        self.defaults, self.home, self.json_port = defaults, home, json_port
        self.sitl_log = self.out / "sitl" / "arducopter.log"
        self.col = ArduPilotCollective(float(COPTER_HELI_PARM["H_COL_MIN"]), float(COPTER_HELI_PARM["H_COL_MAX"]))
        self.physics = None
        self.server = None

    def vehicle_time(self) -> float:
        return self.physics.time if self.physics is not None else 0.0

    @property
    def body(self):
        return self.physics.body

    def actuator_inputs(self):
        return self.physics.actuators.u, self.physics.actuators.tau

    def physics_stats(self) -> dict:
        return dict(self.physics.stats)

    def pump(self, timeout: float) -> None:
        ready = self.router.poll(extra=(self.server,), timeout=timeout) if self.router else []
        if self.router is None:
            self.server.poll(timeout)
        elif ready:
            self.server.poll(0.0)

    def setup(self) -> None:
        check_tcp_port_free(SITL_TCP_PORT, "ArduPilot SITL serial0")
        self.physics = ArduPilotJsonPhysics(self.scenario.plant_params)
        try:
            self.server = JsonPhysicsServer(self.physics, port=self.json_port)
        except OSError as exc:
            raise SitlError(str(exc.strerror if exc.strerror else exc)) from None
        sitl_dir = self.out / "sitl"
        sitl_dir.mkdir(parents=True, exist_ok=True)
        parm = self.defaults or write_param_file(sitl_dir / "helivs-heli.parm")
        home = ",".join(f"{v:.7f}" if i < 2 else f"{v:.1f}" for i, v in enumerate(self.home)) + ",0"
        cmd = [str(self.binary), "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}",
               "--defaults", str(Path(parm).resolve()), "-I0", "--home", home, "-w"]
        self.note("starting " + " ".join(cmd))
        self.proc = _start(cmd, sitl_dir, None, self.sitl_log)
        stream = None
        w0 = time.monotonic()
        while stream is None:
            self.server.poll(0.05)
            self.check_alive()
            try:
                stream = TcpStream("127.0.0.1", SITL_TCP_PORT)
            except OSError:
                if time.monotonic() - w0 > 30.0:
                    raise SitlError(f"ArduPilot SITL did not open tcp:{SITL_TCP_PORT} within 30 s; its output:\n"
                                    f"{_tail(self.sitl_log)}") from None
        self.router = Router(stream, UdpPeer("127.0.0.1", 0), self.out,
                             thrust_map=lambda u: collective_for_thrust(u, self.veh, RotorParams(), self.col),
                             position_offset=self.start_xy)

    def prepare(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as apm
        r = self.router
        self.wait_for(lambda: r.heartbeat is not None, 60.0, "no HEARTBEAT from ArduPilot on tcp:5760")
        self.note(f"heartbeat: type {r.heartbeat.type}, autopilot {r.heartbeat.autopilot}")
        period_us = int(round(self.camera_period * 1e6))
        for mid, us in ((apm.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000), (apm.MAVLINK_MSG_ID_ATTITUDE, period_us),
                        (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, period_us)):
            r.set_message_interval(mid, us)
        self.command_ack(apm.MAV_CMD_DO_AUX_FUNCTION, (AUX_MOTOR_INTERLOCK, 0), "motor interlock low")
        self.note("motor interlock low")
        self.wait_for(lambda: (r.sys_status is not None
                               and r.sys_status.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK
                               and r.local_position is not None),
                      self.ready_timeout_s, "EKF not ready: ArduPilot reports no pre-arm OK and/or no "
                                            "LOCAL_POSITION_NED (EKF not using GPS)")
        self.note("ready to arm (pre-arm checks pass, EKF has a position)")
        self.command_ack(apm.MAV_CMD_DO_SET_MODE, (apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODE_GUIDED),
                         "mode change to GUIDED")
        self.wait_for(lambda: r.heartbeat.custom_mode == COPTER_MODE_GUIDED, 10.0, "ArduPilot did not enter GUIDED")
        self.note("GUIDED")
        self.command_ack(apm.MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arming")
        self.wait_for(lambda: r.heartbeat.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED, 10.0,
                      "arming accepted but the vehicle does not report armed")
        self.note("armed")
        self.command_ack(apm.MAV_CMD_DO_AUX_FUNCTION, (AUX_MOTOR_INTERLOCK, 2), "motor interlock high")
        climb = -self.z0
        w0 = time.monotonic()
        while True:     # takeoff is refused until the rotor runs up on some versions: retry
            try:
                self.command_ack(apm.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, climb), f"takeoff to {climb:g} m")
                break
            except SitlError:
                if time.monotonic() - w0 > 30.0 / min(self.speedup, 1.0):
                    raise
                self.pump(1.0)
        self.note(f"takeoff to {climb:g} m accepted")
        self.wait_for(self.climb_done(), self.climb_timeout_s,
                      f"the vehicle did not reach z0 = {self.z0:g} m and settle")
        self.note("at the scenario's start height")


class Px4Run(SitlRun):
    """PX4 SITL through its simulator MAVLink API (px4_hil.py); offboard rate control.

    Sequence (docs/sitl.md; not verified against a PX4 binary here): listen on TCP 4560 and
    UDP 14540 (PX4's offboard link), start ``BINARY`` in ``--rootfs`` with PX4_SYS_AUTOSTART,
    accept PX4's simulator connection, serve lockstep sensors, set the helicopter parameters
    (CA_AIRFRAME 11 tail servo, 3 swash servos at 0/120/240 deg, linear collective curve,
    output functions), wait for pre-arm OK, arm, take off to the scenario height, start the
    controller and camera, switch to OFFBOARD once setpoints stream.
    """

    autopilot = "px4"
    PX4_PARAMS = {
        "CA_AIRFRAME": (11, 6), "CA_SP0_COUNT": (3, 6),
        "CA_SP0_ANG0": (0.0, 9), "CA_SP0_ANG1": (120.0, 9), "CA_SP0_ANG2": (240.0, 9),
        "CA_SP0_ARM_L0": (1.0, 9), "CA_SP0_ARM_L1": (1.0, 9), "CA_SP0_ARM_L2": (1.0, 9),
        "CA_HELI_PITCH_C0": (0.0, 9), "CA_HELI_PITCH_C1": (0.125, 9), "CA_HELI_PITCH_C2": (0.25, 9),
        "CA_HELI_PITCH_C3": (0.375, 9), "CA_HELI_PITCH_C4": (0.5, 9),
        "PWM_MAIN_FUNC1": (101, 6), "PWM_MAIN_FUNC2": (201, 6), "PWM_MAIN_FUNC3": (202, 6),
        "PWM_MAIN_FUNC4": (203, 6), "PWM_MAIN_FUNC5": (204, 6), "MPC_THR_HOVER": (0.5, 9),
    }

    def __init__(self, *a, rootfs: Path | None = None, autostart: int = 10016, **kw):
        super().__init__(*a, **kw)
        self.rootfs = rootfs or self.binary.parent.parent
        self.autostart = autostart
        self.sitl_log = self.out / "sitl" / "px4.log"
        self.model = None
        self.server = None

    def vehicle_time(self) -> float:
        return self.model.body.t if self.model is not None else 0.0

    @property
    def body(self):
        return self.model.body

    def actuator_inputs(self):
        return self.model.actuators.u, self.model.actuators.tau

    def physics_stats(self) -> dict:
        return {**self.model.stats, "lockstep_timeouts": self.server.timeouts, "steps": self.model.step_count}

    def pump(self, timeout: float) -> None:
        if self.server.conn is not None:
            self.server.run_step()
        if self.router is not None:
            self.router.poll(timeout=0.0 if self.server.conn is not None else timeout)

    def setup(self) -> None:
        self.model = Px4HilModel(self.scenario.plant_params)
        try:
            self.server = Px4SimulatorServer(self.model)
            ap = UdpPeer("127.0.0.1", 14540)
        except OSError as exc:
            raise SitlError(str(exc.strerror if exc.strerror else exc)) from None
        self.router = Router(ap, UdpPeer("127.0.0.1", 0), self.out,
                             thrust_map=lambda u: px4_thrust_command(u, self.veh), position_offset=self.start_xy)
        (self.out / "sitl").mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PX4_SYS_AUTOSTART=str(self.autostart), PX4_SIM_SPEED_FACTOR=f"{self.speedup:g}")
        cmd = [str(self.binary)]
        self.note(f"starting {self.binary} in {self.rootfs} (PX4_SYS_AUTOSTART={self.autostart})")
        self.proc = _start(cmd, self.rootfs, env, self.sitl_log)
        w0 = time.monotonic()
        while not self.server.accept(0.2):
            self.check_alive()
            if time.monotonic() - w0 > 60.0:
                raise SitlError(f"PX4 did not connect to tcp:4560 within 60 s; its output:\n{_tail(self.sitl_log)}")
        self.note("PX4 connected to the simulator port")

    def prepare(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as apm
        r = self.router
        self.wait_for(lambda: r.heartbeat is not None, 60.0, "no HEARTBEAT from PX4 on udp:14540")
        for name, (value, ptype) in self.PX4_PARAMS.items():
            r.set_param(name, value, ptype)
            self.pump(0.05)
        period_us = int(round(self.camera_period * 1e6))
        for mid, us in ((apm.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000), (apm.MAVLINK_MSG_ID_ATTITUDE, period_us),
                        (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, period_us)):
            r.set_message_interval(mid, us)
        self.wait_for(lambda: (r.sys_status is not None
                               and r.sys_status.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK
                               and r.local_position is not None),
                      self.ready_timeout_s, "PX4 not ready to arm (pre-arm checks / estimator)")
        self.command_ack(apm.MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arming")
        self.command_ack(apm.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan,
                                                   self.model.cfg.origin.alt_m - self.z0), "takeoff")
        self.wait_for(self.climb_done(), self.climb_timeout_s, f"the vehicle did not reach z0 = {self.z0:g} m")

    def start_controller(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as apm
        super().start_controller()
        self.wait_for(lambda: self.router.counts["setpoints"] > 20, 10.0, "no setpoints from the controller")
        self.command_ack(apm.MAV_CMD_DO_SET_MODE, (apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD_MAIN_MODE),
                         "switch to OFFBOARD")


# --- one flight ----------------------------------------------------------------------------

def fly(autopilot: str, scenario, out: Path, binary: Path, *, defaults: Path | None = None,
        rootfs: Path | None = None, autostart: int = 10016, **options) -> dict:
    """Fly ``scenario`` through the ``autopilot`` ("ardupilot" or "px4") SITL ``binary``.

    ``options`` are SitlRun's (camera_rate_hz, speedup, ready_timeout_s, climb_timeout_s,
    factory). Returns the summary written to ``out/summary.json``.
    """
    out.mkdir(parents=True, exist_ok=True)
    if autopilot == "ardupilot":
        runner = ArduPilotRun(scenario, out, binary, defaults=defaults, **options)
    else:
        runner = Px4Run(scenario, out, binary, rootfs=rootfs, autostart=autostart, **options)
    try:
        runner.setup()
        runner.prepare()
        return runner.fly()
    finally:
        runner.close()
