"""ArduPilot SITL (``arducopter-heli --model JSON``): parameters and the arming sequence
(docs/sitl.md; the module docstring of runner.py lists the steps)."""
from __future__ import annotations

import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as apm

from sitl.ardupilot_json import ArduPilotJsonPhysics, JsonPhysicsServer
from sitl.flight import (
    MAV_SYS_STATUS_PREARM_CHECK,
    SitlError,
    SitlRun,
    _start,
    _tail,
    check_tcp_port_free,
)
from sitl.heli_servos import ArduPilotCollective, RotorParams, collective_for_thrust
from sitl.router import Router, TcpStream, UdpPeer

SITL_TCP_PORT = 5760
COPTER_MODE_GUIDED = 4
AUX_MOTOR_INTERLOCK = 32
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)   # ArduPilot SITL's default (CMAC)

#: Values of ArduPilot's Tools/autotest/default_params/copter-heli.parm at commit 90700977c5
#: (rate/angle tune, swash and RSC settings of the SITL heli, compass offsets, IMU calibration;
#: the RCn_MIN/MAX/TRIM calibration lines are omitted: SITL's defaults equal them).
COPTER_HELI_PARM = {
    "FRAME_CLASS": 6, "BATT_MONITOR": 4,
    "COMPASS_OFS_X": 2.8749, "COMPASS_OFS_Y": -21.8262, "COMPASS_OFS_Z": -21.8422,
    "COMPASS_OFS2_X": 5.0, "COMPASS_OFS2_Y": 13.0, "COMPASS_OFS2_Z": -18.0,
    "COMPASS_OFS3_X": 1.0, "COMPASS_OFS3_Y": 1.0, "COMPASS_OFS3_Z": 1.0,
    "INS_ACCOFFS_X": 0.001, "INS_ACCOFFS_Y": 0.001, "INS_ACCOFFS_Z": 0.001,
    "INS_ACCSCAL_X": 1.001, "INS_ACCSCAL_Y": 1.001, "INS_ACCSCAL_Z": 1.001,
    "INS_ACC2OFFS_X": 0.001, "INS_ACC2OFFS_Y": 0.001, "INS_ACC2OFFS_Z": 0.001,
    "INS_ACC2SCAL_X": 1.001, "INS_ACC2SCAL_Y": 1.001, "INS_ACC2SCAL_Z": 1.001,
    "INS_ACC3OFFS_X": 0.0, "INS_ACC3OFFS_Y": 0.0, "INS_ACC3OFFS_Z": 0.0,
    "INS_ACC3SCAL_X": 1.0, "INS_ACC3SCAL_Y": 1.0, "INS_ACC3SCAL_Z": 1.0,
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
    "ATC_HOVR_ROL_TRM": 320,
    "H_COL_MAX": 1740, "H_COL_MIN": 1460, "H_COL_ANG_MAX": 12, "H_COL_ANG_MIN": -2,
    "H_RSC_MODE": 2, "H_RSC_SETPOINT": 66, "RPM1_TYPE": 10, "IM_ACRO_COL_EXP": 0.2,
    "PSC_VELXY_D": 0.5, "SERVO8_MIN": 1000, "SERVO8_MAX": 2000,
    "FLTMODE1": 7, "FLTMODE2": 9, "FLTMODE3": 6, "FLTMODE4": 3, "FLTMODE5": 5,
}
#: helivs overrides (docs/sitl.md).
HELIVS_OVERRIDES = {
    # copter-heli.parm's compass calibration (COMPASS_OFS*) without the matching simulated sensor
    # offsets (SIM_MAGn_OFS default 0) is a miscalibrated compass: a 1.25 deg yaw error in the
    # EKF, measured. Simulate the compass those offsets calibrate:
    **{f"SIM_MAG{n}_OFS_{ax}": COPTER_HELI_PARM[f"COMPASS_OFS{'' if n == 1 else n}_{ax}"]
       for n in (1, 2, 3) for ax in "XYZ"},
    "GUID_OPTIONS": 8,          # SET_ATTITUDE_TARGET.thrust is collective, not a climb rate
    "ATC_HOVR_ROL_TRM": 0,      # the FMU has no tail-rotor side force: it hovers level
    "SERIAL0_BAUD": 921,        # stream budget of the GCS/controller link (tcp:5760)
}


def write_param_file(path: Path, extra: dict | None = None) -> Path:
    lines = ["# helivs: ArduPilot copter-heli.parm values + helivs overrides (docs/sitl.md)"]
    for k, v in {**COPTER_HELI_PARM, **HELIVS_OVERRIDES, **(extra or {})}.items():
        lines.append(f"{k} {v}")
    path.write_text("\n".join(lines) + "\n")
    return path


class ArduPilotRun(SitlRun):
    """The ArduPilot sequence of the module docstring."""

    autopilot = "ardupilot"

    def __init__(self, *a, defaults: Path | None = None, ideal_ahrs: bool = False, home=DEFAULT_HOME,
                 json_port: int = 9002, **kw):
        super().__init__(*a, **kw)
        self.defaults, self.home, self.json_port = defaults, home, json_port
        #: AHRS_EKF_TYPE 10: ArduPilot's SITL uses the simulator's true attitude, velocity and
        #: position instead of EKF3 (isolates the estimator's errors; analysis only)
        self.ideal_ahrs = ideal_ahrs
        self.sitl_log = self.out / "sitl" / "arducopter.log"
        self.col = ArduPilotCollective(float(COPTER_HELI_PARM["H_COL_MIN"]), float(COPTER_HELI_PARM["H_COL_MAX"]))
        self.physics = None
        self.server = None

    def vehicle_time(self) -> float:
        return self.physics.time if self.physics is not None else 0.0

    def options(self) -> dict:
        return {"ideal_ahrs": self.ideal_ahrs, "defaults": str(self.defaults) if self.defaults else None}

    def body_ready(self) -> bool:
        return self.physics is not None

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
        parm = self.defaults or write_param_file(sitl_dir / "helivs-heli.parm",
                                                 {"AHRS_EKF_TYPE": 10} if self.ideal_ahrs else None)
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
        r = self.router
        self.wait_for(lambda: r.heartbeat is not None, 60.0, "no HEARTBEAT from ArduPilot on tcp:5760")
        self.note(f"heartbeat: type {r.heartbeat.type}, autopilot {r.heartbeat.autopilot}")
        period_us = int(round(self.camera_period * 1e6))
        for mid, us in ((apm.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000), (apm.MAVLINK_MSG_ID_ATTITUDE, period_us),
                        (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, period_us),
                        (apm.MAVLINK_MSG_ID_RC_CHANNELS, 500_000)):
            r.set_message_interval(mid, us)
        self.interlock_low()
        self.wait_for(self._ready_to_arm, self.ready_timeout_s, "not ready to arm", prearm=True)
        self.note("ready to arm (pre-arm checks pass, EKF has a position)", "ready")
        self.command_ack(apm.MAV_CMD_DO_SET_MODE, (apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODE_GUIDED),
                         "mode change to GUIDED")
        self.wait_for(lambda: r.heartbeat.custom_mode == COPTER_MODE_GUIDED, 10.0, "ArduPilot did not enter GUIDED")
        self.note("GUIDED")
        self.command_ack(apm.MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arming")
        self.wait_for(lambda: r.heartbeat.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED, 10.0,
                      "arming accepted but the vehicle does not report armed")
        self.note("armed", "armed")
        self.command_ack(apm.MAV_CMD_DO_AUX_FUNCTION, (AUX_MOTOR_INTERLOCK, 2), "motor interlock high")
        climb = -self.z0
        t0 = self.vehicle_time()
        while True:     # ArduPilot refuses the takeoff until the interlock is seen: retry, paced on vehicle time
            try:
                self.command_ack(apm.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, climb), f"takeoff to {climb:g} m",
                                 retries=1)
                break
            except SitlError:
                if self.vehicle_time() - t0 > 30.0:
                    raise
                self.wait_vehicle(1.0)
        self.note(f"takeoff to {climb:g} m accepted", "takeoff")
        self.wait_for(self.climb_done(), self.climb_timeout_s,
                      f"the vehicle did not reach z0 = {self.z0:g} m and settle")
        self.note("at the scenario's start height", "at_start")

    def interlock_low(self) -> None:
        """Motor interlock low, once ArduPilot's RC input is live.

        SITL's RC input starts about 1 s after boot and reads RC8 = 1800 (interlock MIDDLE =
        enabled); an interlock-low command sent before that is overwritten. So: wait for RC input
        (RC_CHANNELS or its "RCInput:" text), then send it; ``_ready_to_arm`` sends it again
        whenever "PreArm: Motor Interlock Enabled" comes back.
        """
        r = self.router
        self.wait_for(lambda: r.rc_channels is not None or any("RCInput:" in t for _w, _s, t in r.statustexts),
                      30.0, "ArduPilot's RC input did not start (no RC_CHANNELS, no RCInput text)")
        self.wait_vehicle(1.0)      # RC8 is read (and its interlock state set) just after the input starts
        self.command_ack(apm.MAV_CMD_DO_AUX_FUNCTION, (AUX_MOTOR_INTERLOCK, 0), "motor interlock low")
        self._interlock_sent_at = (self.vehicle_time(), len(r.statustexts))
        self.note("motor interlock low (RC input live)")

    def _ready_to_arm(self) -> bool:
        r = self.router
        t_sent, n_seen = self._interlock_sent_at
        if self.vehicle_time() - t_sent < 1.0:      # texts still in flight when it was sent do not count
            self._interlock_sent_at = (t_sent, len(r.statustexts))
        elif any("Motor Interlock Enabled" in t for _w, _s, t in r.statustexts[n_seen:]):
            self.command_ack(apm.MAV_CMD_DO_AUX_FUNCTION, (AUX_MOTOR_INTERLOCK, 0), "motor interlock low")
            self._interlock_sent_at = (self.vehicle_time(), len(r.statustexts))
            self.note("motor interlock low again (ArduPilot still reported it enabled)")
        return (r.sys_status is not None and bool(r.sys_status.onboard_control_sensors_health
                                                  & MAV_SYS_STATUS_PREARM_CHECK)
                and r.local_position is not None)
