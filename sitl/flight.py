"""Shared machinery of a SITL flight (:class:`SitlRun`): the physics server, the router, the
controller process, the camera node, the recorder, waits paced on vehicle time, a summary on
every exit and a clean shutdown. The autopilots' sequences are in ardupilot_run.py and
px4_run.py; ``runner.fly`` runs one."""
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
from pymavlink.dialects.v20 import ardupilotmega as apm

from controller.types import Command
from mavlink_bridge.cosim import ControllerProcess
from run_core.direct import ViewWatch, divergence_reason

#: ``helivs controller --state-window``: through ArduPilot SITL the camera's features are stamped
#: 35-40 ms after the autopilot's latest ATTITUDE / LOCAL_POSITION_NED (measured from the tlog)
STATE_WINDOW_S = 0.1
from run_core.results import RunRecorder
from sitl.heli_servos import VehicleParams

log = logging.getLogger("helivs.sitl")

MAV_SYS_STATUS_PREARM_CHECK = 0x10000000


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
        s.bind(("127.0.0.1", port))
    except OSError as exc:
        raise SitlError(f"TCP port {port} ({what}) is busy ({exc.strerror}): is another SITL running?") from None
    finally:
        s.close()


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
        self.milestones: dict[str, float] = {}      # name -> vehicle time, s
        self.camera_next: float | None = None        # vehicle time of the next camera frame (None: off)
        self.summary: dict | None = None
        p = scenario.plant_params
        self.start_xy = (p["x0"], p["y0"])
        self.z0 = p["z0"]
        self.veh = VehicleParams.from_params(p)

    # subclasses: vehicle_time(), pump(timeout), body (GroundedPlant), body_ready(), physics_stats()
    def note(self, text: str, milestone: str | None = None) -> None:
        t = self.vehicle_time()
        self.events.append((t, text))
        if milestone:
            self.milestones[milestone] = t
        log.info("[t = %7.2f s] %s", t, text)

    def options(self) -> dict:
        """The autopilot-specific choices of this flight (for summary.json)."""
        return {}

    def stop_autopilot(self, wall_s: float = 10.0) -> None:
        """SIGTERM the SITL process group and keep serving its physics until it has exited
        (ArduPilot blocks waiting for physics and would not see the signal); SIGKILL after
        ``wall_s``."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                return
            w0 = time.monotonic()
            while self.proc.poll() is None and time.monotonic() - w0 < wall_s:
                try:
                    self.pump(0.01)
                except (OSError, ConnectionError):
                    time.sleep(0.01)
        _kill_group(self.proc, grace=1.0)

    def check_alive(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise SitlError(f"the {self.autopilot} SITL process exited with status {self.proc.returncode}; "
                            f"its last output:\n{_tail(self.sitl_log)}")

    def wait_for(self, cond, vehicle_timeout_s: float, what: str, wall_timeout_s: float | None = None,
                 prearm: bool = False) -> None:
        """Pump until cond() (vehicle-clock timeout, and a wall-clock cap for a stalled SITL).

        The error names what was awaited and what the autopilot said: with ``prearm`` every
        distinct PreArm/Arm text it reported (the cause of a refusal), else its last texts.
        """
        t0, w0 = self.vehicle_time(), time.monotonic()
        pace = min(self.speedup, 1.0) if self.speedup and self.speedup > 0 else 1.0
        wall = wall_timeout_s if wall_timeout_s is not None else 3.0 * vehicle_timeout_s / pace + 30.0
        while not cond():
            self.pump(0.01)
            self.check_alive()
            self.camera_tick()
            if (self.vehicle_time() - t0 > vehicle_timeout_s or time.monotonic() - w0 > wall) and not cond():
                said = self.router.prearm_texts() if prearm and self.router else []
                detail = ("; the autopilot's pre-arm checks said: " + " | ".join(said)) if said else self._texts()
                raise SitlError(f"{what} (waited {self.vehicle_time() - t0:.1f} s of vehicle time, "
                                f"{time.monotonic() - w0:.1f} s wall clock){detail}")

    def camera_tick(self) -> float | None:
        """The camera node: once a camera period of vehicle time has passed, publish the FMU's
        IMAGE_FEATURES and return its vehicle time; else None (also while the camera is off)."""
        if self.camera_next is None:
            return None
        t = self.vehicle_time()
        if t < self.camera_next:
            return None
        while self.camera_next <= t:
            self.camera_next += self.camera_period
        self.router.publish_features(self.body.y, t)
        return t

    def wait_vehicle(self, dt_s: float) -> None:
        """Serve the links for ``dt_s`` seconds of vehicle time (not one datagram)."""
        t_end = self.vehicle_time() + dt_s
        self.wait_for(lambda: self.vehicle_time() >= t_end, dt_s + 1.0, f"vehicle time did not advance {dt_s:g} s")

    def _texts(self, since: float = 0.0, n: int = 20) -> str:
        texts = list(dict.fromkeys(t for w, _s, t in self.router.statustexts if w >= since))[-n:] if self.router else []
        return ("; autopilot said: " + " | ".join(texts)) if texts else ""

    def command_ack(self, command: int, params, what: str, timeout_s: float = 5.0, retries: int = 3) -> object:
        """Send a COMMAND_LONG until acknowledged (``timeout_s`` of vehicle time per try); SitlError
        on refusal (with STATUSTEXTs)."""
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
            self.wait_vehicle(0.3)
            said = self.router.prearm_texts()
            raise SitlError(f"{what} refused ({name})" + (("; the autopilot's pre-arm checks said: " + " | ".join(said))
                                                         if said else self._texts(w0 - 1.0)))
        raise SitlError(f"no COMMAND_ACK for {what}")

    # --- engagement --------------------------------------------------------------------
    def start_controller(self) -> None:
        sc = dataclasses.replace(self.scenario, period_s=self.camera_period)
        url = "udpout:127.0.0.1:%d" % self.router.ctl.address[1]
        # the camera's features come on the camera's clock, the autopilot's state with its latency
        self.controller = ControllerProcess(url, sc, "rate", None, self.out / "controller.log", self.factory,
                                            ("--state-window", "%g" % STATE_WINDOW_S))

    def fly(self) -> dict:
        """Engage and record ``duration_s`` of vehicle time; returns the summary."""
        rec = RunRecorder(self.out, self.scenario.targets)
        self.router.forwarding = True
        self.camera_next = self.vehicle_time()         # the camera runs from here on, also in waits
        self.start_controller()
        t_engage = self.vehicle_time()
        self.note("engaged: controller and camera started", "engaged")
        diverged, reason = False, "completed"
        errs = []
        view = ViewWatch(self.scenario.max_out_of_view_s, self.camera_period)
        try:
            while True:
                self.pump(0.002)
                self.check_alive()
                t = self.camera_tick()
                if t is None:
                    if not self.controller.alive():
                        diverged, reason = True, "controller exited during the run"
                        break
                    continue
                y = self.body.y
                u, tau = self.actuator_inputs()
                sp = self.router.last_setpoint
                rates = np.array(sp[2]) if sp else np.full(3, np.nan)
                err = rec.record(t - t_engage, y, Command(u, np.asarray(tau), rates), self.router.diag)
                errs.append((t - t_engage, err))
                bad = divergence_reason(y) or view.update(t - t_engage, y["visible"] > 0.5)
                if bad:
                    diverged, reason = True, bad
                    break
                if t - t_engage >= self.scenario.duration_s:
                    break
        finally:
            self.router.end_controller()
            ctl = self.controller.stop(5.0) if self.controller else {}
        finite = [e for _t, e in errs if e == e]
        extra = {**self._extra(ctl), **view.summary()}
        extra.update(engaged_at_vehicle_time_s=t_engage,
                     image_error_initial_px=finite[0] if finite else None,
                     image_error_final_px=finite[-1] if finite else None,
                     image_error_at_s=self._error_profile(errs))
        if ctl.get("controller_exit_code") not in (0, None) and not diverged:
            diverged, reason = True, f"controller exited with status {ctl['controller_exit_code']}"
        self.summary = rec.finish(diverged, reason, extra)
        return self.summary

    def _error_profile(self, errs: list[tuple[float, float]]) -> dict:
        """Image error at 10 s steps of engagement time: the first sample at or after each
        (px; None where not visible)."""
        out, i = {}, 0
        for k in range(0, int(self.scenario.duration_s) + 1, 10):
            while i < len(errs) and errs[i][0] < k - 1e-9:
                i += 1
            if i < len(errs):
                e = errs[i][1]
                out[str(k)] = e if e == e else None
        return out

    def climb_done(self, hold_s: float = 2.0, psi: float | None = None):
        """cond(): airborne within 1 m of z0, slower than 0.3 m/s (and within 2 deg of ``psi``)
        for ``hold_s`` of vehicle time."""
        state = {"since": None}

        def cond() -> bool:
            y = self.body.y
            ok = (not self.body.on_ground and abs(y["z"] - self.z0) < 1.0
                  and math.sqrt(y["vx"] ** 2 + y["vy"] ** 2 + y["vz"] ** 2) < 0.3
                  and (psi is None or abs(math.remainder(y["psi"] - psi, math.tau)) < math.radians(2.0)))
            t = self.vehicle_time()
            if not ok:
                state["since"] = None
                return False
            if state["since"] is None:
                state["since"] = t
            return t - state["since"] >= hold_s
        return cond

    def failure_summary(self, reason: str) -> dict:
        """summary.json of a run that ended before or during the flight (setup error, refusal,
        Ctrl-C): the reason, the autopilot's pre-arm texts and status texts, the milestones."""
        rec = RunRecorder(self.out, self.scenario.targets, trajectory=not (self.out / "trajectory.csv").exists())
        return rec.finish(True, reason, self._extra({}), plots=False)

    def _extra(self, ctl: dict) -> dict:
        r = self.router
        return {"transport": f"sitl-{self.autopilot}", "controller_mode": "rate", "scenario": self.scenario.name,
                "autopilot_binary": str(self.binary), "camera_rate_hz": 1.0 / self.camera_period,
                "autopilot_options": self.options(),
                "milestones_vehicle_s": dict(self.milestones),
                "events": [{"t": t, "what": w} for t, w in self.events],
                "prearm_texts": r.prearm_texts() if r else [],
                "statustexts": [t for _w, _s, t in r.statustexts][-40:] if r else [],
                "router": dict(r.counts) if r else {},
                "physics": self.physics_stats() if self.body_ready() else {},
                "touchdowns": ([dataclasses.asdict(d) | {"hard": d.hard} for d in self.body.touchdowns]
                               if self.body_ready() else []),
                **ctl}

    def close(self) -> None:
        if self.controller is not None:
            self.controller.stop(0.0)
        if self.proc is not None:
            self.stop_autopilot()
        if self.router is not None:
            self.router.close()
        for obj in (getattr(self, "server", None), getattr(self, "physics", None), getattr(self, "model", None)):
            if obj is not None:
                obj.close()
