"""PX4 SITL through its simulator MAVLink API (px4_hil.py): parameters and the sequence."""
from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as apm

from sitl.flight import MAV_SYS_STATUS_PREARM_CHECK, SitlError, SitlRun, _start, _tail
from sitl.heli_servos import px4_thrust_command
from sitl.px4_hil import Px4HilModel, Px4SimConfig, Px4SimulatorServer, Px4Stalled
from sitl.router import Router, UdpPeer, load_px4_events

PX4_OFFBOARD_MAIN_MODE = 6


#: ArduPilot's copter-heli rate tune (Tools/autotest/default_params/copter-heli.parm) as PX4's
#: rate controller gains: both output normalised torque per rad/s. With PX4's quadrotor defaults
#: the FMU went into a roll/yaw limit cycle (docs/sitl.md); with these it holds 55 m to a few cm.
HELI_RATE_TUNE = {
    "MC_ROLLRATE_P": 0.06, "MC_ROLLRATE_I": 0.105, "MC_ROLLRATE_D": 0.0001, "MC_ROLLRATE_FF": 0.21,
    "MC_PITCHRATE_P": 0.024, "MC_PITCHRATE_I": 0.095, "MC_PITCHRATE_D": 0.002, "MC_PITCHRATE_FF": 0.19,
    "MC_YAWRATE_P": 0.24685, "MC_YAWRATE_I": 0.0245, "MC_YAWRATE_D": 0.0039, "MC_YAWRATE_FF": 0.0,
}


class Px4Run(SitlRun):
    """PX4 SITL through its simulator MAVLink API (px4_hil.py); offboard rate control.

    Sequence (docs/sitl.md): listen on TCP 4560 and UDP 14540 (PX4's offboard link); start
    ``BINARY -d DATA -w DIR/sitl/rootfs`` (daemon: no interactive shell; a fresh working
    directory each run, so PX4's parameters.bson starts clean) with PX4_SYS_AUTOSTART; accept the
    simulator connection and serve lockstep sensors (with small seeded noise: PX4 marks constant
    sensors STALE); set the helicopter parameters and tune (integers as their bytes, each echo
    checked); wait for pre-arm OK and a local position (PreArm STATUSTEXTs and events in the
    error); arm; take off to the scenario height; face the scenario's yaw (DO_REPOSITION: PX4
    ignores the takeoff's yaw); engage: camera and controller, OFFBOARD once setpoints stream.
    """

    autopilot = "px4"
    PX4_PARAMS = {
        "MAV_TYPE": (4, 6), "CA_AIRFRAME": (11, 6), "CA_SP0_COUNT": (3, 6),
        "CA_SP0_ANG0": (0.0, 9), "CA_SP0_ANG1": (120.0, 9), "CA_SP0_ANG2": (240.0, 9),
        "CA_SP0_ARM_L0": (1.0, 9), "CA_SP0_ARM_L1": (1.0, 9), "CA_SP0_ARM_L2": (1.0, 9),
        "CA_HELI_PITCH_C0": (0.0, 9), "CA_HELI_PITCH_C1": (0.125, 9), "CA_HELI_PITCH_C2": (0.25, 9),
        "CA_HELI_PITCH_C3": (0.375, 9), "CA_HELI_PITCH_C4": (0.5, 9),
        "PWM_MAIN_FUNC1": (101, 6), "PWM_MAIN_FUNC2": (201, 6), "PWM_MAIN_FUNC3": (202, 6),
        "PWM_MAIN_FUNC4": (203, 6), "PWM_MAIN_FUNC5": (204, 6), "MPC_THR_HOVER": (0.5, 9),
        **{k: (v, 9) for k, v in HELI_RATE_TUNE.items()},
    }

    def __init__(self, *a, rootfs: Path | None = None, autostart: int = 10016, **kw):
        super().__init__(*a, **kw)
        #: PX4's data directory (its etc/: startup scripts, airframes), default BINARY/../../etc
        self.data_dir = rootfs or self.binary.parent.parent / "etc"
        self.autostart = autostart
        self.sitl_log = self.out / "sitl" / "px4.log"
        self.model = None
        self.server = None

    def vehicle_time(self) -> float:
        return self.model.body.t if self.model is not None else 0.0

    def body_ready(self) -> bool:
        return self.model is not None

    def options(self) -> dict:
        return {"autostart": self.autostart, "data_dir": str(self.data_dir), "pace_speed": self.speedup or None}

    @property
    def body(self):
        return self.model.body

    def actuator_inputs(self):
        return self.model.actuators.u, self.model.actuators.tau

    def physics_stats(self) -> dict:
        return {**self.model.stats, "lockstep_timeouts": self.server.timeouts, "steps": self.model.step_count}

    def pump(self, timeout: float) -> None:
        if self.server.conn is not None:
            try:
                self.server.run_step()
            except Px4Stalled as exc:
                raise SitlError(f"{exc}; PX4's last output:\n{_tail(self.sitl_log)}") from None
        if self.router is not None:
            self.router.poll(timeout=0.0 if self.server.conn is not None else timeout)

    def setup(self) -> None:
        if not (self.data_dir / "init.d-posix").is_dir():
            raise SitlError(f"{self.data_dir} is not PX4's data directory (no init.d-posix/): pass --rootfs "
                            f"BUILD/etc of the px4_sitl build")
        self.model = Px4HilModel(self.scenario.plant_params, cfg=Px4SimConfig.for_px4())
        try:
            self.server = Px4SimulatorServer(self.model)
            ap = UdpPeer("127.0.0.1", 14540)
        except OSError as exc:
            raise SitlError(str(exc.strerror if exc.strerror else exc)) from None
        self.server.speed = self.speedup if self.speedup and self.speedup > 0 else None
        self.router = Router(ap, UdpPeer("127.0.0.1", 0), self.out,
                             thrust_map=lambda u: px4_thrust_command(u, self.veh), position_offset=self.start_xy)
        self.router.clock = self.vehicle_time
        events = self.binary.parent.parent / "events" / "all_events.json.xz"
        if events.is_file():
            self.router.events_catalog = load_px4_events(events)
        work = self.out / "sitl" / "rootfs"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        env = dict(os.environ, PX4_SYS_AUTOSTART=str(self.autostart), PX4_SIM_SPEED_FACTOR=f"{self.speedup or 1:g}")
        cmd = [str(self.binary), "-d", str(self.data_dir.resolve()), "-w", str(work.resolve())]
        self.note(f"starting {' '.join(cmd)} (PX4_SYS_AUTOSTART={self.autostart})")
        self.proc = _start(cmd, work, env, self.sitl_log)
        w0 = time.monotonic()
        while not self.server.accept(0.2):
            self.check_alive()
            if time.monotonic() - w0 > 60.0:
                raise SitlError(f"PX4 did not connect to tcp:4560 within 60 s; its output:\n{_tail(self.sitl_log)}")
        self.note("PX4 connected to the simulator port")

    def set_params(self) -> None:
        """Every helivs parameter, sent and confirmed by PX4's PARAM_VALUE echo (3 tries each)."""
        r = self.router
        missing = dict(self.PX4_PARAMS)
        for _attempt in range(3):
            for name, (value, ptype) in missing.items():
                r.set_param(name, value, ptype)
                self.wait_vehicle(0.02)
            self.wait_vehicle(1.0)
            missing = {k: v for k, v in missing.items() if not r.param_confirmed(k, *v)}
            if not missing:
                return
        raise SitlError(f"PX4 did not confirm parameter(s) {sorted(missing)} (echoed: "
                        f"{ {k: r.params.get(k) for k in sorted(missing)} })")

    def prepare(self) -> None:
        r = self.router
        self.wait_for(lambda: r.heartbeat is not None, 60.0, "no HEARTBEAT from PX4 on udp:14540")
        self.set_params()
        self.note(f"{len(self.PX4_PARAMS)} parameters set and confirmed")
        period_us = int(round(self.camera_period * 1e6))
        for mid, us in ((apm.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000), (apm.MAVLINK_MSG_ID_ATTITUDE, period_us),
                        (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, period_us)):
            r.set_message_interval(mid, us)
        self.wait_for(lambda: (r.sys_status is not None
                               and r.sys_status.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK
                               and r.local_position is not None),
                      self.ready_timeout_s, "PX4 not ready to arm (pre-arm checks / estimator)", prearm=True)
        self.note("ready to arm", "ready")
        self.command_ack(apm.MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arming")
        self.note("armed", "armed")
        self.command_ack(apm.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan,
                                                   self.model.cfg.origin.alt_m - self.z0), "takeoff")
        self.note("takeoff accepted", "takeoff")
        self.wait_for(self.climb_done(), self.climb_timeout_s, f"the vehicle did not reach z0 = {self.z0:g} m")
        self.note(f"at z0 = {self.z0:g} m", "climbed")
        psi0 = float(self.scenario.plant_params.get("psi0", 0.0))
        self.command_ack(apm.MAV_CMD_DO_REPOSITION, (-1, 1, 0, psi0, math.nan, math.nan, math.nan),   # 1: change mode
                         "face the scenario's yaw")
        self.wait_for(self.climb_done(psi=psi0), self.climb_timeout_s,
                      f"the vehicle did not settle at z0 = {self.z0:g} m facing yaw {psi0:g} rad")
        self.note("at the scenario's start height and yaw", "at_start")

    def start_controller(self) -> None:
        super().start_controller()
        # the controller process needs 1-2 s of wall clock to start (imports, its compiled kernels
        # from the cache): unpaced, tens of s of vehicle time, which the vehicle spends hovering
        # (and its first steps load each compiled function once): the stream may take seconds
        self.wait_for(lambda: self.router.counts["setpoints"] > 20, 3600.0,
                      "no setpoints from the controller", wall_timeout_s=60.0)
        self.command_ack(apm.MAV_CMD_DO_SET_MODE, (apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD_MAIN_MODE),
                         "switch to OFFBOARD")
