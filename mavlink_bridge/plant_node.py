"""The plant node (``helivs bridge``): the FMU behind a MAVLink link, as an emulated autopilot.

Each control period k (t_k = k h) the node publishes ATTITUDE, LOCAL_POSITION_NED and
IMAGE_FEATURES stamped t_k, applies a setpoint as a zero-order hold over [t_k, t_k + h) and steps
the FMU by h.

HEARTBEAT: once per second of **wall** time in every state (start-up, lockstep, real time, the
failsafe, the final settle), in a chunk of its own, with ``system_status`` ACTIVE, CRITICAL during
the failsafe's hover-hold and EMERGENCY during its descent (:meth:`PlantNode.tick`, called every
step and between the slices of every wait). The controller ignores HEARTBEATs for control (only a
POWEROFF ends it), so the wall-clock timer changes nothing in a lockstep trajectory. An optional
:class:`mavlink_bridge.observer.Observer` (``node.observer``) is served from the same tick:
telemetry and GCS requests on separate links, outside the control loop.

- Start: the state of t = 0 is repeated every 0.1 s until the controller answers it (at most
  ``startup_timeout_s``); then the run starts, in either mode.
- lockstep: the FMU steps only once the setpoint stamped t_k has arrived. None within
  ``setpoint_timeout_s`` (wall clock) -> failsafe.
- realtime: step k starts at wall time t0 + t_k; the latest valid setpoint is held; when it is
  older than the setpoint timeout (simulation time minus its stamp) -> failsafe. The timeout is
  ``setpoint_timeout_s`` when set; by default it follows the measured schedule (see
  :meth:`PlantNode.setpoint_timeout`): min(``adaptive_max_s``, max(``adaptive_floor_s``,
  ``adaptive_factor`` x D)), D the largest disturbance seen lately (a step's lateness, or a
  setpoint gap that closed again without a failsafe), decaying with a half-life of
  ``adaptive_half_life_s``. A loaded machine raises it; a dead peer never does.
- Failsafe (:mod:`mavlink_bridge.onboard`): logged with its time and cause; hover-hold with level
  attitude, then a controlled descent; the run ends ``failsafe.duration_s`` after it fired. By
  default it is latched. With ``recover=True`` (real time, used by ``helivs hil``) the node keeps
  publishing the state during the failsafe, and when ``recover_setpoints`` new, fresh setpoints
  arrive while it is still in the hover-hold phase, control goes back to the controller, blended
  linearly from the hover-hold command to the setpoints over ``resume_blend_s`` ("resume without a
  jump", docs/hil.md); once the descent has begun the failsafe is latched.
- ``speed`` (real time): step k starts at wall time t0 + t_k / speed (speed factor K). A late step
  is caught up by running the next ones back to back, unless ``slip_after_s`` is set: a step later
  than that moves the whole schedule by its lateness (the simulated world pauses instead of
  fast-forwarding; counted in ``summary.json: realtime.slips``).

Only setpoints of the configured mode, from the configured controller ids, targeting us, inside
the declared limits and answering a published state are applied; everything else is counted in
``summary.json: rejected_messages`` and ``rejections``. The link accepts frames from the
controller's ids only (and, on UDP, answers only the address such a frame came from); the node
validates every field it acts on (setpoints, COMMAND_LONG parameters, diagnostics stamps) and
counts what it refuses; nothing a peer sends raises. The link is drained each time it is served
(everything waiting, within a small wall-clock budget), so a flood delays a setpoint by at most
one period.

A run's ``reason`` tells the truth about failsafes: one that fired and was still being flown
when the run reached its end makes the run ``diverged`` with a reason naming it; recovered
episodes are named after "completed". Records go through run_core.results.RunRecorder
(trajectory.csv, summary.json, plots); every frame goes to DIR/link.tlog.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.types import Command
from fmu_plant import PARAMETER_DEFAULTS, FMUError, Plant
from mavlink_bridge import codec, loopjit
from mavlink_bridge.link import Link
from mavlink_bridge.onboard import FailsafeConfig, FailsafeEpisode, InverseDynamics
from mavlink_bridge.pacer import RealtimePacer
from run_core.direct import PointsTrack, ViewWatch, divergence_reason, resolve_fmu, steps_per_second
from run_core.results import RunRecorder
from run_core.scenario import Scenario, ScenarioError
from run_core.stats import BoundedLog, Samples

log = logging.getLogger("helivs.bridge")
mav = codec.mav
_SETPOINT_ID = {"torque": mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT,
                "rate": mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET}
_MAX_MSG_ID = 1 << 24           # MAVLink 2 message ids are 24 bits
_MAX_INTERVAL_US = 1e9          # SET_MESSAGE_INTERVAL: longer than 1000 s is not a rate
_WAIT_SLICE_S = 0.02            # longest wait between two ticks (HEARTBEAT, observer), wall s
_NO_RATES = np.full(3, np.nan)  # Command.rates_sp of a torque setpoint (shared, read-only)
_NO_RATES.flags.writeable = False


@dataclass
class PlantNodeConfig:
    """Behaviour of the plant node.

    Attributes
    ----------
    mode : str
        "lockstep" or "realtime".
    controller_mode : str
        "torque" (THRUST_TORQUE_SETPOINT) or "rate" (SET_ATTITUDE_TARGET + the onboard rate loop).
    controller_ids : (int, int)
        (system, component) id whose setpoints are accepted.
    setpoint_timeout_s : float or None
        None: 1.0 s of wall clock in lockstep; in realtime a setpoint age derived from the
        measured schedule (``adaptive_*``, module docstring). A number: that, fixed.
    startup_timeout_s : float
        Longest wait for the controller's first setpoint, s.
    rate_time_constant_s : float
        Time constant of the onboard rate loop (rate mode), s.
    """

    mode: str = "lockstep"
    controller_mode: str = "torque"
    controller_ids: tuple[int, int] = (1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    setpoint_timeout_s: float | None = None
    startup_timeout_s: float = 60.0
    rate_time_constant_s: float = 0.05
    limits: codec.SetpointLimits = field(default_factory=codec.SetpointLimits)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    #: real time: simulation seconds per wall-clock second (speed factor K)
    speed: float = 1.0
    #: real time: hand control back when the link returns during the hover-hold phase
    recover: bool = False
    #: new fresh setpoints (consecutive steps) needed to end a failsafe (``recover``)
    recover_setpoints: int = 5
    #: blend from the hover-hold command to the setpoints over this long after recovery, s
    resume_blend_s: float = 0.2
    #: real time: a step later than this (simulation s) shifts the schedule instead of being
    #: caught up by running steps back to back (None: always catch up)
    slip_after_s: float | None = None
    #: real time, default timeout: lower bound, s of setpoint age
    adaptive_floor_s: float = 0.1
    #: real time, default timeout: multiple of the measured disturbance
    adaptive_factor: float = 3.0
    #: real time, default timeout: upper bound (a dead peer is caught within this), s
    adaptive_max_s: float = 0.5
    #: real time, default timeout: half-life of a measured disturbance, s of simulation time
    adaptive_half_life_s: float = 10.0
    #: lockstep over UDP: busy-wait this long for the setpoint before blocking, s
    #: (:attr:`mavlink_bridge.transport.UdpTransport.spin_s`); real time never spins
    lockstep_spin_s: float = 300e-6

    @property
    def adaptive(self) -> bool:
        """True when the real-time setpoint timeout follows the measured schedule."""
        return self.setpoint_timeout_s is None and self.mode != "lockstep"

    def timeout(self) -> float:
        """The fixed timeout (lockstep: wall s; realtime: setpoint age); the adaptive one's floor."""
        if self.setpoint_timeout_s is not None:
            return self.setpoint_timeout_s
        return 1.0 if self.mode == "lockstep" else self.adaptive_floor_s


class ControllerLost(Exception):
    """The controller never answered the first state."""


class PlantNode:
    """One run of the plant side over ``link`` (see module docstring).

    Parameters
    ----------
    link : mavlink_bridge.link.Link
        Our ids are ``link.cfg.sysid`` / ``compid`` (the vehicle).
    cfg : PlantNodeConfig
    """

    def __init__(self, link: Link, cfg: PlantNodeConfig):
        self.link, self.cfg = link, cfg
        link.expect_peer(cfg.controller_ids)
        #: the compiled reply reader (mavlink_bridge.loopjit; unsigned links, torque mode)
        self._reader = None
        if link.cfg.signing_key is None and cfg.controller_mode == "torque":
            self._reader = loopjit.ReplyReader(cfg.limits, (link.cfg.sysid, link.cfg.compid), cfg.controller_ids)
            self._reader.warm_up()
        link.expect_group(codec.REPLY_GROUPS[cfg.controller_mode], cfg.controller_ids,
                          read=None if self._reader is None else self._reader.read)
        self.us = (link.cfg.sysid, link.cfg.compid)
        self.published = -1                 # stamp [us] of the newest published state
        self.setpoints: dict[int, codec.Setpoint] = {}
        self.latest: codec.Setpoint | None = None
        self.diags: dict[int, dict] = {}    # stamp [us] -> diagnostics, the last few
        self.diag_seen = False
        self._pending: tuple | None = None   # lockstep row (t, outputs, command, stamp) awaiting diagnostics
        #: several feature points: their image over the run (run_core.direct.PointsTrack; set by run)
        self.points: PointsTrack | None = None
        self._rec = self._progress = None
        self._every = 1
        self.sent_at: dict[int, float] = {}
        self.round_trips = Samples()        # state sent -> its setpoint back, us
        self._round_trip_us: float | None = None   # the newest one, not yet in round_trips
        self.stale = 0
        self.h = 0.0                        # control period, s (set by run)
        self.pacer: RealtimePacer | None = None   # the run's schedule (set by run)
        self._fmi_version: int | None = None      # of the FMU the run drives (set by run)
        self.failsafe: FailsafeEpisode | None = None   # the failsafe being flown, if any
        #: optional () -> bool: False once the controller process/thread has exited (start-up only)
        self.peer_alive = None
        #: called after the final HEARTBEAT, before summary.json is written; returns extra entries
        self.extra_at_end = None
        #: optional (t [s]) -> bool: publish the feature as not visible (a scripted occlusion)
        self.occluded = None
        #: optional (wall clock of step 0 [s]) -> None, called once when the loop starts
        self.on_loop_start = None
        #: what happened, in order: {"t_s", "event", ...} (failsafe fired / recovered / descent)
        self.events: list[dict] = BoundedLog()
        self.episodes: list[FailsafeEpisode] = BoundedLog()   # failsafe episodes, in order
        self.n_episodes = 0
        self._last_episode: FailsafeEpisode | None = None
        self._blend: tuple | None = None    # (t_start, psi_hold) while blending back after recovery
        self._fresh = 0                     # consecutive new fresh setpoints during a failsafe
        self._fresh_stamp = -1
        self.ages = Samples()               # real time: age of the applied setpoint per step, ms
        self.disturbance = 0.0              # real time: decaying peak of the measured disturbance, s
        self.disturbance_max = 0.0
        self.timeout_max = 0.0              # largest setpoint timeout in effect, s
        self._decay = 1.0
        #: simulation time of the step being executed, s (None before the loop starts)
        self.t_now: float | None = None
        #: the newest FMU outputs (what the observer shows; None before the FMU runs)
        self.y_now: dict | None = None
        #: optional mavlink_bridge.observer.Observer, served from :meth:`tick`
        self.observer = None
        self._next_hb = 0.0                 # wall clock of the next control-link HEARTBEAT
        self._last_hb: float | None = None
        self.heartbeats_sent = 0
        self.heartbeat_gap_max = 0.0        # longest wall time between two HEARTBEATs, s
        #: the compiled state writer (mavlink_bridge.loopjit; unsigned links, one feature point)
        self._writer: loopjit.StateWriter | None = None
        self._vector: tuple = (None, None)  # (outputs dict, the output vector it was read from)

    @property
    def foreign_heartbeats(self) -> int:
        """HEARTBEATs from other ids than the controller's (a GCS, a router)."""
        return self.link.foreign_heartbeats

    # --- receiving -----------------------------------------------------------------------
    def service(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for a chunk, then handle it and everything else already waiting
        (:meth:`Link.drain`: bounded wall-clock budget)."""
        for m in self.link.drain(timeout):
            if m.__class__ is tuple:          # a whole reply datagram of the controller's (expect_group)
                self._take_reply(m[0])
                continue
            mid = m.get_msgId()
            if (m.get_srcSystem(), m.get_srcComponent()) != self.cfg.controller_ids:
                self.link.reject("wrong_source")      # (the link filters these already)
            elif mid in _SETPOINT_ID.values():
                self._on_setpoint(m, mid)
            elif mid == mav.MAVLINK_MSG_ID_IBVS_DIAGNOSTICS:
                self._on_diagnostics(m)
            elif mid == mav.MAVLINK_MSG_ID_COMMAND_LONG:
                self._on_command(m)

    def _take_reply(self, v) -> None:
        """A whole reply datagram (``v``: its REPLY_GROUPS values, or the compiled reader's (10,)
        array of a setpoint and diagnostics it found nothing wrong with): its setpoint, then its
        diagnostics, each judged as when it comes alone."""
        if v.__class__ is np.ndarray:
            stamp, u, _, _, _, d_stamp, theta_hat_norm, e_norm, e1_u, e1_v = v.tolist()
            self._on_decoded_setpoint(codec.Setpoint(int(stamp), u, v[2:5], None))
            self._keep_diagnostics(int(d_stamp), theta_hat_norm, e_norm, e1_u, e1_v)
            return
        sp, (stamp, *diag) = codec.reply_values(self.cfg.controller_mode, v, self.cfg.limits, self.us)
        self._on_decoded_setpoint(sp)
        self._on_diagnostics_values(stamp, *diag)

    def _on_diagnostics(self, m) -> None:
        self._on_diagnostics_values(m.time_usec, m.theta_hat_norm, m.e_norm, *m.e1)

    def _on_diagnostics_values(self, stamp: int, theta_hat_norm: float, e_norm: float, e1_u: float,
                               e1_v: float) -> None:
        if not 0 <= stamp <= self.published:
            self.link.reject("future_stamp")
            return
        bad = codec.diagnostics_values_problem(theta_hat_norm, e_norm, e1_u, e1_v)
        if bad is not None:
            self.link.reject(bad)
            return
        self._keep_diagnostics(stamp, theta_hat_norm, e_norm, e1_u, e1_v, checked=True)

    def _keep_diagnostics(self, stamp: int, theta_hat_norm: float, e_norm: float, e1_u: float, e1_v: float,
                          checked: bool = False) -> None:
        """Diagnostics whose values passed their check (the stamp is checked here unless
        ``checked``): kept for the row of their step."""
        if not checked and not 0 <= stamp <= self.published:
            self.link.reject("future_stamp")
            return
        self.diag_seen = True
        diag = {"theta_hat_norm": theta_hat_norm, "e_norm": e_norm, "e1": (e1_u, e1_v)}
        if self._pending is not None and self._pending[3] == stamp:
            self._flush(diag)
        self.diags[stamp] = diag
        while len(self.diags) > 8:
            del self.diags[next(iter(self.diags))]

    def _on_setpoint(self, m, mid: int) -> None:
        if mid != _SETPOINT_ID[self.cfg.controller_mode]:
            self.link.reject("wrong_setpoint_type")
            return
        self._on_decoded_setpoint(codec.decode_setpoint(m, self.cfg.limits, self.us))

    def _on_decoded_setpoint(self, sp: codec.Setpoint | str) -> None:
        if isinstance(sp, str):
            self.link.reject(sp)
        elif sp.stamp_usec > self.published:
            self.link.reject("future_stamp")
        elif not self._is_state_stamp(sp.stamp_usec):
            self.link.reject("unknown_stamp")
        elif self.latest is not None and sp.stamp_usec <= self.latest.stamp_usec:
            self.stale += 1
        else:
            self._flush()                  # a newer setpoint: the previous step's diagnostics are not coming
            if (self.latest is not None and self.failsafe is None and self.t_now is not None
                    and self.cfg.adaptive):
                self._observe(self.t_now - self.latest.stamp_usec / 1e6)   # a gap that closed
            self.latest = sp
            self.setpoints = {sp.stamp_usec: sp}
            sent = self.sent_at.pop(sp.stamp_usec, None)
            if sent is not None:               # counted once the next state is out (off the critical path)
                self._round_trip_us = (time.perf_counter() - sent) * 1e6

    def _is_state_stamp(self, stamp: int) -> bool:
        """True when ``stamp`` [us] is the stamp of a step (as the setpoint type carries it)."""
        if self.h <= 0 or stamp == self.published:    # the newest state's stamp is a step's
            return True
        k = round(stamp / (self.h * 1e6))
        expect = codec.stamp_usec(k * self.h)
        if self.cfg.controller_mode == "rate":       # SET_ATTITUDE_TARGET carries milliseconds
            expect = expect // 1000 * 1000
        return k >= 0 and stamp == expect

    def _on_command(self, m) -> None:
        if (m.target_system, m.target_component) not in ((self.us[0], self.us[1]), (self.us[0], 0)):
            self.link.reject("wrong_target")
            return
        result = mav.MAV_RESULT_UNSUPPORTED
        if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = m.param1, m.param2
            if not all(codec.is_whole(v) for v in (msg_id, interval)) or not (
                    0 <= msg_id < _MAX_MSG_ID and -1 <= interval <= _MAX_INTERVAL_US):
                self.link.reject("bad_command_param")     # NaN, inf, fractions, out of range
                result = mav.MAV_RESULT_DENIED
            elif int(msg_id) in codec.STATE_MSG_IDS:
                # every state message is published at the control rate; other rates are refused
                period_us = round(self.h * 1e6)
                result = (mav.MAV_RESULT_ACCEPTED if int(interval) in (0, period_us)
                          else mav.MAV_RESULT_DENIED)
        self.link.send(mav.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(),
                                                       m.get_srcComponent()))

    # --- the wall-clock tick -------------------------------------------------------------
    def system_status(self) -> int:
        """MAV_STATE of the vehicle: ACTIVE; CRITICAL in the failsafe's hover-hold; EMERGENCY
        in its descent."""
        fs = self.failsafe
        if fs is None:
            return mav.MAV_STATE_ACTIVE
        return mav.MAV_STATE_CRITICAL if fs.descent_t_s is None else mav.MAV_STATE_EMERGENCY

    def tick(self) -> None:
        """Wall-clock duties: the control link's 1 Hz HEARTBEAT, then the observer (if any)."""
        now = time.perf_counter()
        if now >= self._next_hb:
            self.link.send(codec.heartbeat("vehicle", status=self.system_status()))
            if self._last_hb is not None:
                self.heartbeat_gap_max = max(self.heartbeat_gap_max, now - self._last_hb)
            self._last_hb, self._next_hb = now, now + 1.0
            self.heartbeats_sent += 1
        if self.observer is not None:
            self.observer.tick(now)

    # --- publishing ----------------------------------------------------------------------
    def publish(self, outputs: dict, t: float) -> int:
        """Send the state of time t [s] (ATTITUDE, LOCAL_POSITION_NED, IMAGE_FEATURES in one
        chunk); returns its stamp [us]."""
        stamp = codec.stamp_usec(t)
        points = outputs.get("points")
        if self.occluded is not None and self.occluded(t):
            outputs = {**outputs, "visible": 0.0}
            if points is not None:
                points = (points[0], np.zeros(len(points[1]), bool))
        sent, chunk, parts = time.perf_counter(), None, ()
        if self._writer is not None and outputs is self._vector[0]:       # one point, not occluded
            chunk = self._writer.pack(self.link.mav, self._vector[1], t)
        if chunk is None:
            parts = codec.state_fields(outputs, t, points)
        self._send_state(stamp, sent, chunk, parts)
        return stamp

    def _publish_nominal(self, vec: np.ndarray, t: float) -> bool:
        """Publish the state of time t [s] from the output vector ``vec`` when it is nominal (the
        compiled writer takes it: one feature point, visible, no divergence, and no occlusion
        scripted: loopjit.StateWriter.pack); False (nothing sent) otherwise. The bytes are
        publish()'s."""
        if self._writer is None or self.occluded is not None:   # (an occlusion is publish()'s)
            return False
        sent = time.perf_counter()
        chunk = self._writer.pack(self.link.mav, vec, t, nominal=True)
        if chunk is None:
            return False
        self._send_state(codec.stamp_usec(t), sent, chunk)
        return True

    def _send_state(self, stamp: int, sent: float, chunk: bytes | None, parts: tuple = ()) -> None:
        """Send the state stamped ``stamp`` [us] whose packing began at ``sent`` (perf_counter,
        s: the start of its round trip): the compiled writer's ``chunk``, else ``parts``."""
        self.published = stamp
        self.sent_at = {stamp: sent}
        if chunk is not None:
            self.link.send_chunk(codec.STATE_GROUP, chunk)     # the bytes send_group would send
        else:
            self.link.send_group(codec.STATE_GROUP, parts)
        if self._round_trip_us is not None:
            self.round_trips.add(self._round_trip_us)
            self._round_trip_us = None

    # --- the setpoint timeout (real time) -------------------------------------------------
    def setpoint_timeout(self) -> float:
        """The setpoint timeout in effect: fixed, or (realtime default) derived from the measured
        schedule: min(adaptive_max_s, max(adaptive_floor_s, adaptive_factor x disturbance))."""
        cfg = self.cfg
        if not cfg.adaptive:
            return cfg.timeout()
        return min(cfg.adaptive_max_s, max(cfg.adaptive_floor_s, cfg.adaptive_factor * self.disturbance))

    def _observe(self, x: float) -> None:
        """A measured disturbance of the schedule, s of simulation time."""
        if x > self.disturbance:
            self.disturbance = x
            self.disturbance_max = max(self.disturbance_max, x)

    def _decay_disturbance(self, late_wall_s: float) -> None:
        """Once per real-time step: decay the peak, then observe the step's own lateness."""
        self.disturbance *= self._decay
        self._observe(late_wall_s * self.cfg.speed)

    def wait_setpoint(self, stamp: int, timeout: float) -> codec.Setpoint | None:
        """Serve the link until the setpoint answering ``stamp`` [us] arrives, or ``timeout`` s."""
        deadline = time.perf_counter() + timeout
        while stamp not in self.setpoints:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            self.service(min(left, _WAIT_SLICE_S))
            if stamp not in self.setpoints:
                self.tick()
        return self.setpoints[stamp]

    def handshake(self, outputs: dict) -> None:
        """Repeat the t = 0 state until its setpoint arrives (raises ControllerLost)."""
        start = time.perf_counter()
        deadline = start + self.cfg.startup_timeout_s
        next_note = start + 5.0
        while time.perf_counter() < deadline:
            if time.perf_counter() >= next_note:
                log.info("waiting for the controller's first setpoint: %.0f s of at most %g s",
                         time.perf_counter() - start, self.cfg.startup_timeout_s)
                next_note += 5.0
            self.tick()
            self.publish(outputs, 0.0)
            if self.wait_setpoint(0, 0.1) is not None:
                return
            if self.peer_alive is not None and not self.peer_alive():
                raise ControllerLost("the controller exited before answering the first state")
        raise ControllerLost(f"no setpoint from controller {self.cfg.controller_ids} within "
                             f"{self.cfg.startup_timeout_s:g} s of start")

    # --- the run -------------------------------------------------------------------------
    def run(self, scenario: Scenario, out_dir: str | Path, progress=None, *, fmu_path: str | Path | None = None,
            plots: bool = True, trajectory: bool = True) -> dict:
        """Co-simulate ``scenario``; write results to ``out_dir``; return the summary.

        ``fmu_path`` (FMI 2.0 or 3.0; default ``fmu_plant.ensure_fmu()``), ``plots`` and ``trajectory`` as in
        run_core.direct.run_direct. In lockstep the row of step k is written while the controller
        computes step k + 1 (once the state of k + 1 is out and IBVS_DIAGNOSTICS of k has arrived),
        so recording overlaps the other process.
        """
        if scenario.controller_cfg.true_camera is not None and scenario.targets.points_d is not None:
            raise ScenarioError(f"controller.variant {scenario.controller_cfg.variant!r} needs each point's "
                                f"true depth, which IMAGE_FEATURES does not carry: --transport direct only")
        self.points = (PointsTrack(scenario.targets.points_d, scenario.goal)
                       if scenario.targets.points_d is not None else None)
        for name in ("input_delay_s", "pixel_noise_px"):
            if getattr(scenario, name, 0.0):
                raise ScenarioError(f"run.{name} is implemented by the direct transport only "
                                 f"(over MAVLink use `helivs hil --impair` for link delay)")
        cfg, h = self.cfg, scenario.period_s
        self.h = h
        if cfg.mode == "lockstep" and hasattr(self.link.transport, "spin_s"):
            self.link.transport.spin_s = cfg.lockstep_spin_s
        self.view = ViewWatch(scenario.max_out_of_view_s, h)
        self._decay = 0.5 ** (h / cfg.adaptive_half_life_s) if cfg.adaptive_half_life_s > 0 else 0.0
        self.pacer = RealtimePacer(h, cfg.speed, cfg.slip_after_s, self.service)
        vehicle = InverseDynamics.from_params({**PARAMETER_DEFAULTS, **scenario.plant_params},
                                              cfg.limits.thrust_max_n)
        self._rec = RunRecorder(out_dir, scenario.targets, trajectory=trajectory)
        self._progress, self._every = progress, steps_per_second(h)
        diverged, reason = False, "completed"
        wall0 = time.perf_counter()
        fmu, self._fmi_version = resolve_fmu(fmu_path)
        if self.observer is not None:
            self.observer.attach(self, {**PARAMETER_DEFAULTS, **scenario.plant_params})
        try:
            with Plant(fmu, scenario.plant_params) as plant:
                diverged, reason = self._loop(plant, int(round(scenario.duration_s / h)), vehicle)
                self._settle()
            if not diverged:
                diverged, reason = self._truthful_end()
        except ControllerLost as exc:
            diverged, reason = True, str(exc)
        except FMUError as exc:        # e.g. a parameter the FMU refuses (m <= 0): a bad scenario, not an outcome
            diverged, reason = True, f"plant refused the scenario: {exc}"
            raise
        except BaseException as exc:
            diverged, reason = True, ("interrupted" if isinstance(exc, KeyboardInterrupt)
                                      else f"internal error: {exc!r}")
            raise
        finally:
            self._progress = None              # no callback (which may raise) while winding up
            self._flush()
            self._say_goodbye()
            extra = self._extra(scenario, wall0)
            if self.extra_at_end is not None:
                extra.update(self.extra_at_end())
            if self.points is not None:
                self.points.write(Path(out_dir), plots)
                extra.update(self.points.summary())
            summary = self._rec.finish(diverged, reason, extra, plots=plots)
        log.info("run ended: %s", reason)
        return summary

    @property
    def loop_start(self) -> float | None:
        """Wall clock of simulation time 0, s (None before the loop starts; moves on a slip)."""
        return None if self.pacer is None else self.pacer.start

    def _loop(self, plant: Plant, n_steps: int, vehicle: InverseDynamics) -> tuple[bool, str]:
        """Steps 0..n_steps; returns (diverged, reason)."""
        cfg, h = self.cfg, self.h
        lockstep = cfg.mode == "lockstep"
        if self.points is None and self.link.cfg.signing_key is None:
            self._writer = loopjit.StateWriter(plant.output_vector_names)
            self._writer.warm_up()
        y = self.y_now = self._read(plant)
        bad = divergence_reason(y) or self.view.update(0.0, self._visible(y))
        if bad is None:
            self.handshake(y)
        self.pacer.begin()
        if self.on_loop_start is not None:
            self.on_loop_start(self.loop_start)
        for k in range(n_steps + 1):
            t = k * h
            if bad:
                self._settle()
                self._record(t, y, None, None)
                return True, bad
            if not lockstep:
                self._decay_disturbance(self.pacer.wait(t))
            self.t_now = t
            self.tick()
            if not lockstep and (self.failsafe is None or self._recover) and k > 0:
                self.publish(y, t)
            sp = self._setpoint_or_failsafe(t, y)
            fs = self.failsafe
            if fs is not None and t - fs.t_fire_s >= cfg.failsafe.duration_s - 0.5 * h:
                self._record(t, y, None, None)
                return True, fs.reason
            if sp is not None and not lockstep:
                self.ages.add((t - sp.stamp_usec / 1e6) * 1e3)
            cmd = self._command(sp, vehicle, y, t)
            if lockstep and sp is not None:
                self._pending = (t, y, cmd, sp.stamp_usec)    # written once the next state is out
            else:
                self._record(t, y, cmd, None if sp is None else self.diags.get(sp.stamp_usec))
            if k == n_steps:
                break
            try:
                tau = cmd.tau
                plant.set_inputs(cmd.u, tau[0], tau[1], tau[2])
                plant.do_step(h)
            except FMUError as exc:
                return True, f"plant rejected the step: {exc}"
            publish, vec = lockstep and self.failsafe is None, plant.output_vector()
            if publish and self._publish_nominal(vec, t + h):
                # sent before the outputs are built and judged: it passed every judge they face
                y = self.y_now = self._read(plant, vec)
                bad = self.view.update(t + h, True)
            else:
                y = self.y_now = self._read(plant, vec)
                bad = divergence_reason(y) or self.view.update(t + h, self._visible(y))
                if publish and bad is None:
                    self.publish(y, t + h)
            if publish and bad is None and self._pending is not None and self._pending[3] in self.diags:
                self._flush()              # while the controller computes the next step
        return False, "completed"

    def _read(self, plant: Plant, vec: np.ndarray | None = None) -> dict:
        """The FMU outputs by name (of ``vec``, the output vector just read, if given); with
        several feature points also ``points`` = (pixels (n, 2) px, visible (n,) bool) of
        Plant.features. The output vector they came from is kept for :meth:`publish`
        (``_vector``)."""
        if vec is None:
            vec = plant.output_vector()
        y = dict(zip(plant.output_vector_names, vec.tolist()))
        if self.points is not None:
            pixels, _, visible = plant.features()
            y["points"] = (pixels, visible)
        self._vector = (y, vec)
        return y

    def _visible(self, y: dict) -> bool:
        """The feature in view: the one feature's flag, or (several points) all of them."""
        pts = y.get("points")
        return bool(pts[1].all()) if pts is not None else y["visible"] > 0.5

    @property
    def _recover(self) -> bool:
        return self.cfg.recover and self.cfg.mode != "lockstep"

    def _setpoint_or_failsafe(self, t: float, y: dict) -> codec.Setpoint | None:
        """The setpoint to apply at ``t``, or None while in the failsafe (firing it when the
        setpoint is missing; moving it to the descent or ending it by recovery)."""
        fs, cfg = self.failsafe, self.cfg
        if fs is None:
            sp = self._choose(codec.stamp_usec(t), t)
            if sp is None:
                self._settle()
                self._fire_failsafe(t, y)
            return sp
        if fs.descent_t_s is None and t - fs.t_fire_s >= cfg.failsafe.hold_s - 0.5 * self.h:
            fs.descent_t_s = t
            self._event(t, "failsafe_descent", detail=f"hover-hold over, descending at "
                        f"{cfg.failsafe.descent_rate_mps:g} m/s (latched)")
            return None
        if self._recover and fs.descent_t_s is None:
            sp = self._recovered(t)
            if sp is not None:
                fs.recovered_t_s = t
                self._event(t, "failsafe_recovered", detail=(
                    f"{cfg.recover_setpoints} fresh setpoints in a row (newest of t = "
                    f"{sp.stamp_usec / 1e6:.3f} s); blending back over {cfg.resume_blend_s:g} s"))
                self._blend = (t, fs.psi_hold)
                self.failsafe = None
            return sp
        return None

    def _command(self, sp, vehicle: InverseDynamics, y: dict, t: float) -> Command:
        fs = self.failsafe
        if fs is not None:
            u, tau = vehicle.failsafe(self.cfg.failsafe, t - fs.t_fire_s, fs.psi_hold, y)
            return Command(u, tau, np.full(3, np.nan))
        if sp.tau is not None:
            cmd = Command(sp.u, sp.tau, _NO_RATES)
        else:
            cmd = Command(sp.u, vehicle.rate_loop(sp.rates, sp.u, y, self.cfg.rate_time_constant_s), sp.rates)
        if self._blend is not None:
            # after a recovered failsafe: (1 - a) hover-hold + a setpoint, a from 0 to 1 (docs/hil.md)
            t0, psi_hold = self._blend
            a = (t - t0) / self.cfg.resume_blend_s if self.cfg.resume_blend_s > 0 else 1.0
            if a >= 1.0:
                self._blend = None
            else:
                u0, tau0 = vehicle.level(self.cfg.failsafe, 0.0, psi_hold, y)
                cmd = Command((1.0 - a) * u0 + a * cmd.u, (1.0 - a) * tau0 + a * np.asarray(cmd.tau), cmd.rates_sp)
        return cmd

    def _record(self, t: float, y: dict, cmd, diag) -> None:
        pts = y.get("points")
        if pts is None:
            err = self._rec.record(t, y, cmd, diag)
        else:
            rms = self.points.add(int(round(t / self.h)), *pts)
            err = self._rec.record(t, y, cmd, diag, image_error=rms)
            self.points.pose = (y["x"], y["y"], y["z"], y["psi"])
        if self._progress is not None and round(t / self.h) % self._every == 0:
            self._progress(t, err)

    def _flush(self, diag: dict | None = None) -> None:
        """Write the deferred row of the last lockstep step with ``diag``, else with its
        diagnostics received so far (if any)."""
        if self._pending is not None:
            t, y, cmd, stamp = self._pending
            self._pending = None
            self._record(t, y, cmd, diag if diag is not None else self.diags.get(stamp))

    def _settle(self) -> None:
        """Give the deferred row's diagnostics up to 1 s to arrive, then write it."""
        deadline = time.perf_counter() + 1.0
        while (self._pending is not None and self.diag_seen and self._pending[3] not in self.diags
               and time.perf_counter() < deadline):
            self.service(min(deadline - time.perf_counter(), _WAIT_SLICE_S))
            self.tick()
        self._flush()

    def _choose(self, stamp: int, t: float) -> codec.Setpoint | None:
        if self.cfg.mode == "lockstep":
            return self.wait_setpoint(stamp, self.cfg.timeout())
        self.service(0.0)
        sp = self.latest
        timeout = self.setpoint_timeout()
        self.timeout_max = max(self.timeout_max, timeout)
        if sp is None or t - sp.stamp_usec / 1e6 > timeout:
            return None
        return sp

    def _fire_failsafe(self, t: float, y: dict) -> FailsafeEpisode:
        last = None if self.latest is None else self.latest.stamp_usec / 1e6
        timeout = self.setpoint_timeout()
        if self.cfg.mode == "lockstep":
            cause = f"no setpoint for the state of t = {t:.3f} s within {timeout:g} s (wall clock)"
        elif last is None:
            cause = f"no setpoint at all by t = {t:.3f} s (timeout {timeout:.3g} s)"
        else:
            cause = f"the setpoint held (of t = {last:.3f} s) older than {timeout:.3g} s at t = {t:.3f} s"
        log.warning("FAILSAFE at t = %.3f s: %s; hover-hold %g s then descend %g m/s",
                    t, cause, self.cfg.failsafe.hold_s, self.cfg.failsafe.descent_rate_mps)
        reason = (f"controller link lost: {cause}; failsafe (level hover-hold, then descent) flown "
                  f"for {self.cfg.failsafe.duration_s:g} s")
        fs = FailsafeEpisode(t_fire_s=t, cause=cause, reason=reason, psi_hold=y["psi"], last_setpoint_t_s=last,
                             timeout_s=timeout)
        self.failsafe = fs
        self._blend = None
        self._fresh, self._fresh_stamp = 0, -1 if self.latest is None else self.latest.stamp_usec
        self.episodes.append(fs)
        self.n_episodes += 1
        self._last_episode = fs
        self.events.append({"t_s": round(t, 6), "event": "failsafe_fired", "detail": cause})
        return fs

    def _say_goodbye(self) -> None:
        try:
            for _ in range(3):
                self.link.send(codec.heartbeat("vehicle", active=False))
        except OSError:
            pass
        if self.observer is not None:
            self.observer.goodbye()

    def _truthful_end(self) -> tuple[bool, str]:
        """(diverged, reason) of a loop that reached its last step: a failsafe still being flown
        ends the run diverged, named; recovered episodes are named after "completed"."""
        fs, t = self.failsafe, self.t_now
        if fs is not None:
            phase = "hover-hold" if fs.descent_t_s is None else "controlled descent"
            return True, (f"controller link lost: {fs.cause}; the run ended at t = {t:.3f} s inside the "
                          f"failsafe ({phase}, {t - fs.t_fire_s:.3f} s after it fired), never recovered")
        if self.n_episodes:
            fired = ", ".join(f"{e.t_fire_s:.3f}" for e in list(self.episodes)[:5])
            more = "" if self.n_episodes <= 5 else f" and {self.n_episodes - 5} more"
            return False, (f"completed; recovered from {self.n_episodes} failsafe episode"
                           f"{'s' if self.n_episodes > 1 else ''} (fired at t = {fired}{more} s)")
        return False, "completed"

    def _extra(self, scenario: Scenario, wall0: float) -> dict:
        rt = self.round_trips
        if self._round_trip_us is not None:      # the last step's (no state followed it)
            rt.add(self._round_trip_us)
            self._round_trip_us = None
        extra = {
            "transport": "mavlink", "mode": self.cfg.mode, "controller_mode": self.cfg.controller_mode,
            "wall_time_s": time.perf_counter() - wall0, "scenario": scenario.name,
            "loop_wall_time_s": None if self.loop_start is None else time.perf_counter() - self.loop_start,
            "controller_variant": scenario.controller_cfg.variant, "fmi_version": self._fmi_version,
            **self.view.summary(),
            "rejected_messages": self.link.rejected, "rejections": dict(self.link.rejections),
            "frames_sent": self.link.frames_sent, "frames_received": self.link.frames_received,
            "stale_setpoints": self.stale, "foreign_heartbeats": self.foreign_heartbeats,
            "gcs_messages": self.link.gcs_messages.total() + (self.observer.gcs_total if self.observer else 0),
            "heartbeat": {"sent": self.heartbeats_sent, "gap_max_s": self.heartbeat_gap_max,
                          "rule": "1 Hz of wall clock on every link, in every state"},
            "round_trip_us": ({"median": rt.median(), "p99": rt.percentile(99), "n": rt.n} if rt else None),
            "failsafe": self._failsafe_summary(),
        }
        busy = getattr(self.link.transport, "busy_wait", lambda: None)()
        if busy is not None:
            extra["busy_wait"] = busy
        peer_changes = getattr(self.link.transport, "peer_changes", None)
        if peer_changes is not None:
            extra["peer_changes"] = peer_changes
        if self.cfg.mode != "lockstep":
            extra["setpoint_timeout"] = {
                "rule": "adaptive" if self.cfg.adaptive else "fixed", "final_s": self.setpoint_timeout(),
                "max_s": self.timeout_max, "disturbance_max_s": self.disturbance_max,
                **({"floor_s": self.cfg.adaptive_floor_s, "cap_s": self.cfg.adaptive_max_s,
                    "factor": self.cfg.adaptive_factor} if self.cfg.adaptive else {})}
        if self.episodes:
            extra["failsafe_episodes"] = [e.record() for e in self.episodes]
            if self.episodes.dropped:
                extra["failsafe_episodes_dropped"] = self.episodes.dropped
        if self.observer is not None:
            extra["observer"] = self.observer.summary()
            extra["gcs_messages_by_type"] = dict(self.observer.gcs_messages + self.link.gcs_messages)
        elif self.link.gcs_messages:
            extra["gcs_messages_by_type"] = dict(self.link.gcs_messages)
        if self.events:
            extra["events"] = list(self.events)
            if self.events.dropped:
                extra["events_dropped"] = self.events.dropped
        if self.ages:
            age = self.ages
            extra["setpoint_age_ms"] = {"median": age.median(), "p99": age.percentile(99),
                                        "max": age.max, "mean": age.mean(), "n": age.n}
        realtime = self.pacer.stats() if self.pacer is not None else None
        if realtime is not None:
            extra["realtime"] = realtime
        return extra

    # --- failsafe episodes ---------------------------------------------------------------
    def _event(self, t: float, name: str, **info) -> None:
        self.events.append({"t_s": round(t, 6), "event": name, **info})
        log.warning("t = %.3f s: %s %s", t, name, info.get("detail", ""))

    def _failsafe_summary(self) -> dict | None:
        """The episode that ended the run, else the last one (recovered), else None."""
        last = self.failsafe if self.failsafe is not None else self._last_episode
        if last is None:
            return None
        out = last.record()
        if not self.cfg.recover:
            del out["descent_t_s"], out["recovered_t_s"]
        return out

    def _recovered(self, t: float) -> codec.Setpoint | None:
        """During a recoverable failsafe: the setpoint to resume with, once ``recover_setpoints``
        new fresh ones have arrived on consecutive steps; else None."""
        sp = self.latest
        if sp is None or t - sp.stamp_usec / 1e6 > self.setpoint_timeout():
            self._fresh = 0
            return None
        if sp.stamp_usec != self._fresh_stamp:
            self._fresh_stamp = sp.stamp_usec
            self._fresh += 1
        if self._fresh >= self.cfg.recover_setpoints:
            self._fresh = 0
            return sp
        return None
