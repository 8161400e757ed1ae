"""The controller process (``helivs controller``): the controller library behind MAVLink I/O.

It behaves as a companion computer: HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER /
MAV_AUTOPILOT_INVALID (component 191 by default) once per second, then, once the vehicle is
heard, MAV_CMD_SET_MESSAGE_INTERVAL (COMMAND_LONG, re-sent each second until acknowledged, at most
3 times) for ATTITUDE, LOCAL_POSITION_NED and IMAGE_FEATURES at the control period. So it also
works against an autopilot that streams those messages.

Clock: the message stamps. When an ATTITUDE, a LOCAL_POSITION_NED and an IMAGE_FEATURES have all
arrived since the last step, the controller steps at t = IMAGE_FEATURES.time_usec / 1e6 and sends
the setpoint, then (a chunk of its own, so the plant need not wait for it) IBVS_DIAGNOSTICS, both
echoing that stamp. A state
whose stamp is not newer than the last step's (the plant repeating t = 0 at start) gets the last
setpoint again and does not step the controller, so runs are reproducible.

Exit status: 0 when the vehicle announces the end of the run (HEARTBEAT with MAV_STATE_POWEROFF);
3 when the vehicle goes silent (``--silence-timeout``) or is never heard (``--startup-timeout``);
4 when the controller produces a non-finite command (never sent).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass, field

from mavlink_bridge import codec

log = logging.getLogger("helivs.controller")
mav = codec.mav
EXIT_DONE, EXIT_SILENT, EXIT_BAD_COMMAND = 0, 3, 4
_STATE = {mav.MAVLINK_MSG_ID_ATTITUDE: "att", mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "pos",
          mav.MAVLINK_MSG_ID_IMAGE_FEATURES: "feat"}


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
    """

    mode: str = "torque"
    target: tuple[int, int] = (1, mav.MAV_COMP_ID_AUTOPILOT1)
    period_s: float = 0.002
    silence_timeout_s: float = 2.0
    startup_timeout_s: float = 60.0
    diagnostics: bool = True
    limits: codec.SetpointLimits = field(default_factory=codec.SetpointLimits)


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
        self.fresh: dict[str, object] = {}
        self.last_stamp = -1
        self.last_reply: tuple = ()
        self.steps = 0
        self.pending_intervals: dict[int, int] = {}      # message id -> requests sent
        self.message = ""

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
            for m in self.link.poll(min(next_hb - now, 0.05)):
                if m.get_srcSystem() != self.cfg.target[0]:
                    self.link.reject("wrong_source")
                    continue
                if heard is None:
                    self.pending_intervals = {mid: 0 for mid in _STATE}
                    next_req = time.monotonic()
                heard = time.monotonic()
                status = self._handle(m)
                if status is not None:
                    return status

    def _handle(self, m) -> int | None:
        mid = m.get_msgId()
        if mid in _STATE:
            self.fresh[_STATE[mid]] = m
            if len(self.fresh) == 3:
                return self._step()
        elif mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if m.get_srcComponent() == self.cfg.target[1] and m.system_status == mav.MAV_STATE_POWEROFF:
                return self._exit(EXIT_DONE, f"vehicle ended the run after {self.steps} steps")
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_ACK and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.pending_intervals.clear()
            if m.result != mav.MAV_RESULT_ACCEPTED:
                log.warning("SET_MESSAGE_INTERVAL answered with MAV_RESULT %d", m.result)
        return None

    def _step(self) -> int | None:
        att, pos, feat = self.fresh["att"], self.fresh["pos"], self.fresh["feat"]
        self.fresh = {}
        stamp = int(feat.time_usec)
        if stamp <= self.last_stamp:
            if stamp == self.last_stamp and self.last_reply:
                self.link.send(*self.last_reply)
            return None
        meas = codec.measurement(att, pos, feat)
        cmd = self.ctrl.step(meas.t, meas)
        if not all(math.isfinite(v) for v in (cmd.u, *cmd.tau, *cmd.rates_sp)):
            return self._exit(EXIT_BAD_COMMAND, f"controller produced a non-finite command at t = "
                                                f"{meas.t:.3f} s; nothing sent")
        reply = [codec.setpoint_message(cmd, stamp, self.cfg.mode, self.cfg.limits, self.cfg.target)]
        self.link.send(*reply)             # first, so that the plant steps while we do the rest
        if self.cfg.diagnostics:
            reply.append(codec.diagnostics_message(self.ctrl.diagnostics(), stamp))
            self.link.send(reply[-1])
        self.last_stamp, self.last_reply = stamp, tuple(reply)
        self.steps += 1
        return None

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
        self.message = message
        (log.info if status == EXIT_DONE else log.error)("%s", message)
        return status


def main(argv: list[str] | None = None) -> int:
    """``helivs controller``: returns the exit status (module docstring)."""
    from pathlib import Path
    import importlib
    from mavlink_bridge.options import controller_parser, open_link
    args = controller_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    if args.config_stdin:
        import pickle
        ctrl_cfg, period_s = pickle.load(sys.stdin.buffer)
    else:
        from helivs.scenario import load_scenario
        scenario = load_scenario(args.scenario)
        ctrl_cfg, period_s = scenario.controller_cfg, scenario.period_s
    module, _, func = args.factory.partition(":")
    make_controller = getattr(importlib.import_module(module), func)
    ctrl = make_controller(dataclasses.replace(ctrl_cfg, mode=args.mode))
    cfg = ControllerNodeConfig(mode=args.mode, target=tuple(int(v) for v in args.target.split(",")),
                               period_s=period_s, silence_timeout_s=args.silence_timeout,
                               startup_timeout_s=args.startup_timeout, diagnostics=not args.no_diagnostics)
    with open_link(args, Path(args.tlog) if args.tlog else None) as link:
        node = ControllerNode(link, ctrl, cfg)
        status = node.run()
    print(f"helivs controller: {node.message}", file=sys.stderr if status else sys.stdout)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
