"""The controller process (``helivs controller``): the controller library behind MAVLink I/O.

It behaves as a companion computer: HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER /
MAV_AUTOPILOT_INVALID (component 191 by default) once per second, then, once the vehicle is
heard, MAV_CMD_SET_MESSAGE_INTERVAL (COMMAND_LONG, re-sent each second until acknowledged, at most
3 times) for ATTITUDE, LOCAL_POSITION_NED and IMAGE_FEATURES at the control period. So it also
works against an autopilot that streams those messages.

Clock: the message stamps. When an ATTITUDE, a LOCAL_POSITION_NED and an IMAGE_FEATURES have all
arrived since the last step, stamped less than ``state_window_s`` apart (a complete state: the
plant node stamps the three alike, default 1 ms; a vehicle streams its autopilot's state with a
latency and its camera's features on the camera's clock: through ArduPilot SITL the features are
35-40 ms newer, so ``helivs sitl`` sets 0.1 s), the controller steps at t =
IMAGE_FEATURES.time_usec / 1e6 and sends the setpoint and IBVS_DIAGNOSTICS in one chunk (one
datagram), both echoing that stamp. A state whose stamp is not newer than the last step's (the plant repeating t = 0 at start) gets the last
setpoint again and does not step the controller, so runs are reproducible. Everything already
waiting on the link is read before stepping, and only the newest complete state is stepped on: a
controller that fell behind (a CPU stall in real time) answers the present, not a backlog
(``states_skipped`` counts the others; in lockstep there is never more than one).

Input validation: the link accepts frames from the vehicle's system and component only (and, with
signing on, verified ones); every state field the controller uses must be finite and plausible
(:class:`codec.StateLimits`), the three messages of a state must carry the same time, and a
state's stamp must be newer than the last one stepped on and not further ahead of it than
``stamp_window_s`` plus ``max_speed`` times the wall-clock time since (the first state: at most
``first_stamp_max_s``). Anything else is counted in the link's rejections (``non_finite_state``,
``state_out_of_range``, ``bad_feature_count``, ``future_stamp``, ``stale_state``, ...) and never
stepped on. Only a HEARTBEAT with MAV_STATE_POWEROFF from the vehicle's ids (signed, when signing
is on) ends the run.

Feature lost from view: when IMAGE_FEATURES clears the visible bit the controller gets
``Measurement.pixel = None`` (the controller library then holds position and yaw without the
image term) and the node logs ``feature_lost`` / ``feature_regained`` with the state's time.

Gaps (``max_gap_s``): after a stamp gap longer than this (a link outage), the controller's clock
advances by ``max_gap_s`` only, so its internal integrators (the dynamic extension u, u' and
theta-hat) do not extrapolate across the outage; the setpoint still echoes the real stamp.
Logged as ``gap_clamped``. None (the default) = off; a run without gaps is unaffected either way.

Timing and statistics (``stats_path``): the compute time of each step (complete state in ->
setpoint handed to the transport; wall clock, and the same span in this thread's CPU time, which
other processes taking the CPU do not lengthen) and of the controller library's calls alone
(``step_us``: ``controller.step`` and its ``trace()`` / ``diagnostics()``) are kept; a JSON snapshot
(percentiles, link counts, events) is written atomically every ``stats_interval_s`` (0.5 s) and
at exit, so a killed controller leaves its statistics up to the last half second. A snapshot
costs ~10-30 ms (percentiles of up to 2^16 samples per statistic): a lockstep run that needs
the numbers only at its end sets the interval to 0 (``helivs run`` does).

Exit status: 0 when the vehicle announces the end of the run (HEARTBEAT with MAV_STATE_POWEROFF);
3 when the vehicle goes silent (``--silence-timeout``) or is never heard (``--startup-timeout``);
4 when the controller produces a non-finite command (never sent).
"""
from __future__ import annotations

import importlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.types import MEASUREMENT_LAYOUT, Measurement
from mavlink_bridge import codec, loopjit
from run_core.jsonio import write_json
from run_core.stats import BoundedLog, Samples

log = logging.getLogger("helivs.controller")
mav = codec.mav
EXIT_DONE, EXIT_SILENT, EXIT_BAD_COMMAND = 0, 3, 4
_BATCH_BUDGET_S = 0.005  # longest the controller reads what is waiting before it steps, s
_STATE = {mav.MAVLINK_MSG_ID_ATTITUDE: "att", mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "pos",
          mav.MAVLINK_MSG_ID_IMAGE_FEATURES: "feat"}
_FEATURES = mav.MAVLINK_MSG_ID_IMAGE_FEATURES


@dataclass
class ControllerNodeConfig:
    """Behaviour of the controller node.

    Attributes
    ----------
    mode : str
        "torque" (THRUST_TORQUE_SETPOINT) or "rate" (SET_ATTITUDE_TARGET body rates + thrust).
    target : (int, int)
        Vehicle (system, component) id.
    period_s : float
        Control period requested with SET_MESSAGE_INTERVAL, s.
    silence_timeout_s, startup_timeout_s : float
        Exit non-zero after this long without hearing the vehicle (after / before first contact), s.
    diagnostics : bool
        Send IBVS_DIAGNOSTICS diagnostics with each setpoint.
    max_gap_s : float or None
        Longest stamp gap the controller integrates over, s (module docstring); None = off.
    stats_path : path or None
        Where the JSON statistics snapshot goes (module docstring).
    stats_interval_s : float
        Wall-clock time between two snapshots, s; 0 = at exit only.
    """

    mode: str = "torque"
    target: tuple[int, int] = (1, mav.MAV_COMP_ID_AUTOPILOT1)
    period_s: float = 0.002
    silence_timeout_s: float = 2.0
    startup_timeout_s: float = 60.0
    diagnostics: bool = True
    limits: codec.SetpointLimits = field(default_factory=codec.SetpointLimits)
    max_gap_s: float | None = None
    stats_path: Path | None = None
    stats_interval_s: float = 0.5
    #: largest stamp difference within one complete state, s (module docstring)
    state_window_s: float = 0.001
    #: plausible ranges of the state fields used
    state_limits: codec.StateLimits = field(default_factory=codec.StateLimits)
    #: largest stamp of the first state, s
    first_stamp_max_s: float = 86400.0
    #: a state may be ahead of the last one by this much plus max_speed x the wall time since, s
    stamp_window_s: float = 1.0
    #: fastest plausible simulation speed, simulation s per wall s
    max_speed: float = 100.0
    #: busy-wait this long for the next state before blocking, s (UDP links; lockstep: ``helivs
    #: run`` sets 300 us; :attr:`mavlink_bridge.transport.UdpTransport.spin_s`); 0 = block at once
    spin_s: float = 0.0


class ControllerNode:
    """Serve one controller over ``link`` until the vehicle ends the run or goes silent.

    Parameters
    ----------
    link : mavlink_bridge.link.Link
    controller : object with ``step(t, Measurement) -> Command`` and ``diagnostics() -> dict``
    cfg : ControllerNodeConfig
    """

    def __init__(self, link, controller, cfg: ControllerNodeConfig):
        self.link, self.ctrl, self.cfg = link, controller, cfg
        #: the vehicle's camera component: its IMAGE_FEATURES are accepted (nothing else from it);
        #: a SITL or real vehicle sends them from there, the plant node from the autopilot's ids
        self.camera = (cfg.target[0], mav.MAV_COMP_ID_CAMERA)
        self._group_us = round(cfg.state_window_s * 1e6)
        link.expect_peer(cfg.target, self.camera)
        unsigned = link.cfg.signing_key is None
        self._trace = getattr(controller, "trace", None)    # the cheap per-step diagnostics, if offered
        #: the controller's packed-measurement step, if offered (else step(t, Measurement))
        self._step_packed = getattr(controller, "step_packed", None)
        #: a several-point controller's step (all points of IMAGE_FEATURES), if it is one
        self._step_points = getattr(controller, "step_points", None)
        #: the compiled state reader and reply writer (mavlink_bridge.loopjit; unsigned links,
        #: one feature point; the writer in torque mode with the controller's trace())
        self._reader = loopjit.StateReader(cfg.state_limits, cfg.target, self._group_us) if (
            unsigned and self._step_points is None) else None
        self._writer = loopjit.ReplyWriter(cfg.target) if (
            unsigned and cfg.mode == "torque" and cfg.diagnostics and self._trace is not None) else None
        for fast in (self._reader, self._writer):
            if fast is not None:
                fast.warm_up()
        link.expect_group(codec.STATE_GROUP, cfg.target, read=None if self._reader is None else self._reader.read)
        if hasattr(link.transport, "spin_s"):
            link.transport.spin_s = cfg.spin_s
        self.fresh: dict[str, object] = {}
        self._fresh_t = -1                   # time [us] of the state being collected in ``fresh``
        self._stepped_wall = 0.0             # monotonic clock when the last state was stepped on
        self.ready: tuple | None = None      # the newest complete state (STATE_GROUP values), stepped on after the batch
        self.states_skipped = 0              # complete states superseded before they were stepped on
        self.last_stamp = -1
        self.last_reply: tuple = ()         # (Command, diagnostics) answering last_stamp
        self._z = np.empty(len(MEASUREMENT_LAYOUT))         # the state being stepped on, packed
        self.steps = 0
        self.pending_intervals: dict[int, int] = {}      # message id -> requests sent
        self.message = ""
        self.compute_us = Samples()          # per step: complete state -> setpoint sent, us
        self.compute_cpu_us = Samples()      # the same span in CPU time of this thread, us (not
                                             # lengthened by other processes taking the CPU)
        self.step_us = Samples()             # per step: controller.step + trace/diagnostics alone, us
        self.off_cpu_us = Samples()          # per step: compute_us - compute_cpu_us, the time this thread
                                             # waited for a CPU (other processes had it), us
        #: steps longer than the period, per statistic
        self._over = {"compute_us": 0, "compute_cpu_us": 0, "step_us": 0, "off_cpu_us": 0}
        self.events: list[dict] = BoundedLog()
        self.clock_offset = 0.0              # s the controller's clock lags the stamps (max_gap_s)
        self.feature_visible: bool | None = None
        self.status: int | None = None
        self._next_stats = 0.0
        self._wall0 = time.time()

    def run(self) -> int:
        """Run the loop; returns the exit status (see module docstring), sets :attr:`message`."""
        start = time.monotonic()
        heard = None
        next_hb = next_req = start
        while True:
            now = time.monotonic()
            if now >= next_hb:
                self.link.send(codec.heartbeat("controller"))
                next_hb = now + 1.0
            if heard is not None and now >= next_req:
                self._request_intervals()
                next_req = now + 1.0
            limit = self.cfg.silence_timeout_s if heard is not None else self.cfg.startup_timeout_s
            if now - (heard if heard is not None else start) > limit:
                return self._exit(EXIT_SILENT, self._silence_text(heard is not None, limit))
            if self.cfg.stats_path is not None and self.cfg.stats_interval_s > 0 and now >= self._next_stats:
                self.write_stats()
                self._next_stats = now + self.cfg.stats_interval_s
            # the first chunk within the wait, then whatever else is already waiting
            batch = self.link.drain(min(next_hb - now, 0.05), budget_s=_BATCH_BUDGET_S)
            contact = False
            for m in batch:
                whole = m.__class__ is tuple       # a whole state datagram of the target's (expect_group)
                if not whole:
                    src = (m.get_srcSystem(), m.get_srcComponent())
                    if src != self.cfg.target and not (src == self.camera and m.get_msgId() == _FEATURES):
                        self.link.reject("wrong_source")      # (the link filters strangers already)
                        continue
                if heard is None:
                    self.pending_intervals = {mid: 0 for mid in _STATE}
                    next_req = heard = time.monotonic()
                contact = True
                if whole:
                    self._take_state(*m)
                    continue
                status = self._handle(m)
                if status is not None:
                    return status
            if contact:
                heard = time.monotonic()
            if self.ready is not None:
                status = self._step()
                if status is not None:
                    return status

    def _handle(self, m) -> int | None:
        mid = m.get_msgId()
        if mid in _STATE:
            bad = codec.state_problem(m, self.cfg.state_limits)
            if bad is not None:
                self.link.reject(bad)
                return None
            t_us = codec.state_time_usec(m)
            if self.fresh and abs(t_us - self._fresh_t) >= self._group_us:   # part of another state
                self.fresh = {}
            if not self.fresh:
                self._fresh_t = t_us
            self.fresh[_STATE[mid]] = m
            if len(self.fresh) == 3:              # a complete state; a newer one replaces it
                f = self.fresh
                self._ready(codec.STATE_GROUP.values_of((f["att"], f["pos"], f["feat"])))
                self.fresh = {}
        elif mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if m.system_status == mav.MAV_STATE_POWEROFF:
                if self.link.cfg.signing_key is not None and not getattr(m, "_signed", False):
                    self.link.reject("unsigned")          # (the link drops these already)
                    return None
                return self._exit(EXIT_DONE, f"vehicle ended the run after {self.steps} steps")
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_ACK and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.pending_intervals.clear()
            if m.result != mav.MAV_RESULT_ACCEPTED:
                log.warning("SET_MESSAGE_INTERVAL answered with MAV_RESULT %d", m.result)
        return None

    def _take_state(self, v, chunk: bytes) -> None:
        """A whole state datagram (``v``: its STATE_GROUP values, or the compiled reader's (18,)
        array of z and the three stamps): ready at once when its three messages pass their
        checks, belong to one state and nothing is half-collected; else its messages go through
        :meth:`_handle` one by one, which then decides as for any other."""
        # the compiled reader's (z, stamps) passed these checks, its stamps' window too
        if not self.fresh and (v.__class__ is np.ndarray or self._one_state(v)):
            self._ready(v)
            return
        signed = self.link.cfg.signing_key is not None
        for m in codec.STATE_GROUP.messages(chunk, signed, signed):
            self._handle(m)

    def _one_state(self, v: tuple) -> bool:
        """True when the STATE_GROUP values ``v`` pass their checks and are stamped less than
        ``state_window_s`` apart (one state)."""
        g = self._group_us
        t_att, t_pos, t_feat = codec.state_values_times(v)
        return (abs(t_pos - t_att) < g and abs(t_feat - t_att) < g
                and codec.state_values_problem(v, self.cfg.state_limits) is None)

    def _ready(self, v: tuple) -> None:
        """A complete state (STATE_GROUP values); a newer one replaces it before the step."""
        if self.ready is not None:
            self.states_skipped += 1
        self.ready = v

    def _step(self) -> int | None:
        v, self.ready = self.ready, None
        fast = v.__class__ is np.ndarray          # the compiled reader's (z, stamps)
        stamp = int(v[17]) if fast else codec.state_values_times(v)[2]
        if stamp <= self.last_stamp:
            if stamp == self.last_stamp and self.last_reply:
                self.link.send_wire(*self._reply_parts(*self.last_reply, stamp))
            elif stamp < self.last_stamp:
                self.link.reject("stale_state")
            return None
        now = time.monotonic()
        if self.last_stamp < 0:
            limit = self.cfg.first_stamp_max_s * 1e6
        else:
            ahead = self.cfg.stamp_window_s + self.cfg.max_speed * (now - self._stepped_wall)
            limit = self.last_stamp + ahead * 1e6
        if stamp > limit:
            self.link.reject("future_stamp")
            return None
        self._stepped_wall = now
        t0, c0 = time.perf_counter(), time.thread_time()
        z = self._z
        if fast:
            z[:] = v[:15]
            t = stamp / 1e6
        else:
            t = codec.pack_state(v, z)
        self._watch(t, bool(z[14] > 0.5))
        if self.cfg.max_gap_s is not None and self.last_stamp >= 0:
            gap = (stamp - self.last_stamp) / 1e6
            if gap > self.cfg.max_gap_s:
                self.clock_offset += gap - self.cfg.max_gap_s
                self._event(t, "gap_clamped", gap_s=round(gap, 6),
                            detail=f"{gap:.3f} s without a state; integrating {self.cfg.max_gap_s:g} s")
        t_ctrl = t - self.clock_offset if self.clock_offset else t
        t1 = time.perf_counter()
        if self._step_points is not None:          # several points (controller/partitioned.py)
            pixels, visible = codec.feature_points(v)
            cmd = self._step_points(t_ctrl, z, pixels, None, visible)
        elif self._step_packed is not None:
            cmd = self._step_packed(t_ctrl, z)
        else:
            cmd = self.ctrl.step(t_ctrl, measurement_of(t_ctrl, z))
        diag = None
        if self.cfg.diagnostics:
            diag = self._trace() if self._trace is not None else self.ctrl.diagnostics()
        t2 = time.perf_counter()
        chunk = None
        if self._writer is not None and diag.__class__ is tuple:    # (declines a non-finite command)
            chunk = self._writer.pack(self.link.mav, stamp, cmd.u, cmd.tau, cmd.rates_sp, diag)
        if chunk is not None:
            self.link.send_chunk(self._writer.group, chunk)       # the bytes send_group would send
        elif not all(map(math.isfinite, (cmd.u, *cmd.tau, *cmd.rates_sp))):
            return self._exit(EXIT_BAD_COMMAND, f"controller produced a non-finite command at t = "
                                                f"{t:.3f} s; nothing sent")
        else:
            reply = self._reply_parts(cmd, diag, stamp)
            if diag is not None:
                self.link.send_group(codec.REPLY_GROUPS[self.cfg.mode], reply)   # one chunk: the setpoint, then its diagnostics
            else:
                self.link.send_wire(*reply)
        wall, cpu = (time.perf_counter() - t0) * 1e6, (time.thread_time() - c0) * 1e6
        self._time("compute_us", wall)
        self._time("compute_cpu_us", cpu)
        self._time("off_cpu_us", max(wall - cpu, 0.0))
        self._time("step_us", (t2 - t1) * 1e6)
        self.last_stamp, self.last_reply = stamp, (cmd, diag)
        self.steps += 1
        return None

    def _reply_parts(self, cmd, diag, stamp: int) -> tuple:
        """The (MessageWire, values) parts answering the state stamped ``stamp`` [us]: the
        setpoint, then (if any) its diagnostics."""
        reply = (codec.setpoint_fields(cmd, stamp, self.cfg.mode, self.cfg.limits, self.cfg.target),)
        if diag is not None:
            reply += (codec.diagnostics_fields(diag, stamp),)
        return reply

    def _watch(self, t: float, visible: bool) -> None:
        """Log the feature leaving / re-entering the view at the state's time ``t`` [s]."""
        if visible != self.feature_visible:
            if self.feature_visible is not None or not visible:
                self._event(t, "feature_regained" if visible else "feature_lost",
                            detail="image term back on" if visible else
                            "feature not visible: pixel None to the controller (hold, do not chase)")
            self.feature_visible = visible

    def _event(self, t: float, name: str, **info) -> None:
        self.events.append({"t_s": round(t, 6), "event": name, **info})
        log.warning("t = %.3f s: %s %s", t, name, info.get("detail", ""))

    def _time(self, name: str, us: float) -> None:
        getattr(self, name).add(us)
        if us > self.cfg.period_s * 1e6:
            self._over[name] += 1

    def stats(self) -> dict:
        """Timing, link and event statistics so far (JSON-ready)."""
        def pct(name):
            a = getattr(self, name)
            if not a:
                return None
            return {"n": a.n, "p50": a.median(), "p99": a.percentile(99), "max": a.max, "mean": a.mean(),
                    "over_period": self._over[name]}
        return {"pid": os.getpid(), "started_unix_s": self._wall0, "steps": self.steps,
                "last_stamp_s": self.last_stamp / 1e6 if self.last_stamp >= 0 else None,
                "period_s": self.cfg.period_s, "compute_us": pct("compute_us"),
                "compute_cpu_us": pct("compute_cpu_us"), "off_cpu_us": pct("off_cpu_us"),
                "step_us": pct("step_us"), "frames_sent": self.link.frames_sent,
                "frames_received": self.link.frames_received, "rejected": self.link.rejected,
                "rejections": dict(self.link.rejections), "foreign_heartbeats": self.link.foreign_heartbeats,
                "events": list(self.events),
                "busy_wait": getattr(self.link.transport, "busy_wait", lambda: None)(),
                "clock_offset_s": self.clock_offset, "states_skipped": self.states_skipped,
                "exit_status": self.status, "message": self.message}

    def write_stats(self) -> None:
        """Write :meth:`stats` to ``cfg.stats_path`` (atomic rename)."""
        write_json(self.cfg.stats_path, self.stats(), indent=1)

    def _request_intervals(self) -> None:
        interval = round(self.cfg.period_s * 1e6)
        for mid, sent in list(self.pending_intervals.items()):
            if sent >= 3:
                log.warning("no COMMAND_ACK for SET_MESSAGE_INTERVAL(%d); relying on the stream", mid)
                del self.pending_intervals[mid]
                continue
            self.link.send(mav.MAVLink_command_long_message(
                *self.cfg.target, mav.MAV_CMD_SET_MESSAGE_INTERVAL, sent, mid, interval, 0, 0, 0, 0, 0))
            self.pending_intervals[mid] = sent + 1

    def _silence_text(self, had_contact: bool, limit: float) -> str:
        who = f"vehicle {self.cfg.target[0]}/{self.cfg.target[1]}"
        if had_contact:
            return (f"plant went silent: nothing from {who} for {limit:g} s after {self.steps} steps "
                    f"(last state stamp {self.last_stamp / 1e6:.3f} s); stopped sending")
        return f"no vehicle heard: nothing from {who} within {limit:g} s of start"

    def _exit(self, status: int, message: str) -> int:
        self.message, self.status = message, status
        (log.info if status == EXIT_DONE else log.error)("%s", message)
        if self.cfg.stats_path is not None:
            self.write_stats()
        return status


def measurement_of(t: float, z: np.ndarray) -> Measurement:
    """The Measurement of time ``t`` [s] a packed state ``z`` (MEASUREMENT_LAYOUT) holds, for a
    controller without ``step_packed``."""
    return Measurement(t=t, pos_ned=z[0:3].copy(), vel_ned=z[3:6].copy(), euler=z[6:9].copy(),
                       rates_body=z[9:12].copy(), pixel=z[12:14].copy() if z[14] > 0.5 else None)


def load_factory(spec: str):
    """The controller factory named ``"MODULE:FUNC"`` (the controller library is a plug-in)."""
    module, _, func = spec.partition(":")
    return getattr(importlib.import_module(module), func)
