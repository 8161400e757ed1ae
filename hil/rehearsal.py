"""Hardware-in-the-loop rehearsal (``helivs hil``): real time, real links, real faults.

One run = the plant node (this process, the FMU paced to the wall clock with speed factor K) and
the controller in its own process, over UDP or over a serial line (a pty pair: the controller
opens the slave, a real device path such as /dev/pts/3, with pyserial, as on a companion
computer), with the link impaired between them (:mod:`hil.impair`) and faults
injected on schedule (the controller killed, or killed and restarted). docs/hil.md has the
details, the failsafes and the measured numbers.

Results in ``--out DIR``: what ``helivs run`` writes (trajectory.csv, summary.json, the figures,
link.tlog, controller.log) plus

- ``hil_report.json``: link budget, achieved rate and speed, loop jitter, controller compute time
  per step (p50, p99, max) against the period, messages sent / received / lost / corrupted /
  rejected per direction, the setpoint age (effective loop delay) against the delay margin of
  ``helivs stability``, failsafe and impairment events with their times, convergence verdict,
  the resume check of every recovered failsafe;
- ``hil_image_error.png``: image error over time with the impairment and failsafe events marked;
- ``controller_stats*.json`` and ``controller*.tlog``: the controller side's own view.

Both tlogs are written at once, chunk by chunk (``tlog_block_s = 0``, :mod:`mavlink_bridge.link`):
a killed controller loses no frame it logged.

The controller is the library's (``controller:make_controller``) unless ``--factory`` names
another; ``mavlink_bridge.onboard:hover_controller`` is a light stand-in for link tests.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import termios
import threading
import time
import tty
from pathlib import Path

from controller import make_controller
from hil.config import HilConfig, HilError, budget_report
from hil.impair import ImpairedTransport
from hil.report import build_report, plot_image_error
from mavlink_bridge.cosim import CONTROLLER_IDS, VEHICLE_IDS, ControllerProcess
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.onboard import FailsafeConfig
from mavlink_bridge.observer import Observer
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import FdTransport, UdpTransport
from run_core.jsonio import write_json

log = logging.getLogger("helivs.hil")


class _Peers:
    """The controller process(es) of a run: start, kill, restart, collect."""

    def __init__(self, url, scenario, cfg: HilConfig, out: Path):
        self.url, self.scenario, self.cfg, self.out = url, scenario, cfg, out
        self.procs: list = []
        self.lock = threading.Lock()
        #: called before a restarted controller starts (serial: discard what the dead one left unread)
        self.before_restart = None

    def start(self):
        i = len(self.procs)
        if i > 0 and self.before_restart is not None:
            self.before_restart()
        sfx = "" if i == 0 else f".{i}"
        args = ["--stats", str(self.out / f"controller_stats{sfx}.json"),
                "--tlog", str(self.out / f"controller{sfx}.tlog"), "--tlog-block-s", "0",
                "--silence-timeout", repr(self.cfg.silence_timeout_s / self.cfg.speed)]
        gap = self.cfg.setpoint_timeout_s if self.cfg.max_gap_s == "timeout" else self.cfg.max_gap_s
        if gap is not None:
            args += ["--max-gap", repr(gap)]
        if not self.cfg.diagnostics:
            args.append("--no-diagnostics")
        p = ControllerProcess(self.url, self.scenario, self.cfg.controller_mode, self.cfg.signing_key,
                               self.out / "controller.log", self.cfg.controller_factory, tuple(args),
                               append_log=i > 0)
        with self.lock:
            self.procs.append(p)
        return p

    def current(self):
        return self.procs[-1] if self.procs else None

    def alive(self) -> bool:
        p = self.current()
        return p is not None and p.alive()

    def kill(self) -> int | None:
        p = self.current()
        if p is None or not p.alive():
            return None
        p._signal(signal.SIGKILL)
        p.proc.wait()
        return p.proc.pid

    def stop(self, grace_s: float) -> list[dict]:
        out = []
        for i, p in enumerate(list(self.procs)):
            r = dict(p.stop(grace_s if p is self.current() else 0.0))
            sfx = "" if i == 0 else f".{i}"
            path = self.out / f"controller_stats{sfx}.json"
            try:
                r["stats"] = json.loads(path.read_text())
            except (OSError, ValueError):
                r["stats"] = None
            r["pid"] = p.proc.pid
            out.append(r)
        return out


class _FaultThread(threading.Thread):
    """Runs the --fault schedule against the wall clock of the real-time loop."""

    def __init__(self, faults, peers: _Peers, speed: float, events: list, origin):
        super().__init__(name="hil-faults", daemon=True)
        self.faults, self.peers, self.speed, self.events = sorted(faults, key=lambda f: f.t_s), peers, speed, events
        self.origin = origin            # () -> wall clock of simulation time 0 (moves when the plant slips)
        self.stop = threading.Event()

    def _wait_until_sim(self, t_s: float) -> bool:
        while not self.stop.is_set():
            left = self.origin() + t_s / self.speed - time.perf_counter()
            if left <= 0:
                return True
            self.stop.wait(min(left, 0.02))
        return False

    def _now(self) -> float:
        return round((time.perf_counter() - self.origin()) * self.speed, 6)

    def run(self) -> None:
        for f in self.faults:
            if not self._wait_until_sim(f.t_s):
                return
            t_kill = self._now()        # when the signal goes: reaping the process can take long on a loaded machine
            pid = self.peers.kill()
            self.events.append({"t_s": t_kill, "event": "controller_killed", "source": "hil",
                                "detail": f"SIGKILL to controller process {pid} ({f.kind}@{f.t_s:g})"})
            log.warning("t = %.3f s: controller process %s killed", t_kill, pid)
            if f.kind == "restart":
                if not self._wait_until_sim(f.t_s + f.restart_after_s):
                    return
                p = self.peers.start()
                self.events.append({"t_s": self._now(), "event": "controller_started", "source": "hil",
                                    "detail": f"new controller process {p.proc.pid}"})
                log.warning("t = %.3f s: controller restarted (pid %d)", self._now(), p.proc.pid)


def run_hil(scenario, out_dir: str | Path, cfg: HilConfig | None = None, progress=None) -> dict:
    """Run one rehearsal of ``scenario``; write the results to ``out_dir``; return the report.

    Raises
    ------
    HilError
        Bad options, or message rates that do not fit the link (unless ``cfg.allow_overload``).
    """

    cfg = cfg or HilConfig()
    cfg.check(scenario.duration_s)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in list(out.glob("controller_stats*.json")) + list(out.glob("controller*.tlog")) + [out / "link.tlog"]:
        stale.unlink(missing_ok=True)
    bud = budget_report(scenario, cfg)
    warnings = []
    if bud["verdict"]:
        if not bud["fits"] and not cfg.allow_overload:
            raise HilError(f"refusing to start: {bud['verdict']} (see the link budget table; "
                           f"--allow-overload starts anyway: the queue, the latency and then the "
                           f"failsafe will show what happens)")
        warnings.append(bud["verdict"])
        log.warning("%s", bud["verdict"])
    spec = cfg.impair.with_line_rate(cfg.baud / 10.0 if cfg.link == "serial" else None)

    slave_fd = None
    if cfg.link == "udp":
        inner = UdpTransport("127.0.0.1", 0, listen=True)
        url = "udpout:127.0.0.1:%d" % inner.address[1]
        device = None
    else:
        master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)
        inner = FdTransport(master_fd, write_timeout_s=0.0)   # a UART does not wait for its receiver
        device = os.ttyname(slave_fd)
        url = f"serial:{device}:{cfg.baud}"
    imp = ImpairedTransport(inner, spec, speed=cfg.speed)
    fs_cfg = FailsafeConfig(hold_s=cfg.failsafe_hold_s, duration_s=cfg.failsafe_duration_s)
    pcfg = PlantNodeConfig(mode="realtime", controller_mode=cfg.controller_mode, controller_ids=CONTROLLER_IDS,
                           setpoint_timeout_s=cfg.setpoint_timeout_s, failsafe=fs_cfg, speed=cfg.speed,
                           recover=cfg.recover, resume_blend_s=cfg.resume_blend_s,
                           slip_after_s=cfg.slip_after_s)
    peers = _Peers(url, scenario, cfg, out)
    hil_events: list[dict] = []
    holder: dict = {}
    faults = _FaultThread(cfg.faults, peers, cfg.speed, hil_events, origin=lambda: holder["node"].loop_start)
    peer_results: list[dict] = []
    wall0 = time.perf_counter()
    interrupted: KeyboardInterrupt | None = None
    observer = None
    try:
        if cfg.mavlink_out:
            observer = Observer(cfg.mavlink_out, cfg.mavlink_out_rate_hz, VEHICLE_IDS)
        with Link(imp, LinkConfig(*VEHICLE_IDS, cfg.signing_key, tlog=out / "link.tlog", tlog_block_s=0.0)) as link:
            peers.start()
            node = PlantNode(link, pcfg)
            node.observer = observer
            holder["node"] = node
            node.peer_alive = peers.alive
            imp.sim_clock = lambda: node.t_now
            if slave_fd is not None:
                peers.before_restart = lambda: termios.tcflush(slave_fd, termios.TCIFLUSH)
            node.occluded = spec.occluded if any(w.kind == "occlude" for w in spec.windows) else None

            def loop_started(wall):
                imp.set_origin(wall)
                if cfg.faults:
                    faults.start()
            node.on_loop_start = loop_started

            def at_end():
                faults.stop.set()
                imp.drain(1.0)                  # the final HEARTBEATs still in flight
                peer_results.extend(peers.stop(cfg.grace_s))
                last = peer_results[-1] if peer_results else {}
                return {"transport": f"hil-{cfg.link}", "controller_exit_code": last.get("controller_exit_code"),
                        "controller_message": last.get("controller_message")}
            node.extra_at_end = at_end
            try:
                summary = node.run(scenario, out, progress=progress, fmu_path=cfg.fmu_path)
            except KeyboardInterrupt as exc:   # SIGINT/SIGTERM: the node wrote summary.json; report too
                interrupted = exc
                summary = json.loads((out / "summary.json").read_text())
    finally:
        faults.stop.set()
        if observer is not None:
            observer.close()
        if not peer_results:
            peers.stop(0.0)
        if slave_fd is not None:
            os.close(slave_fd)
    wall = time.perf_counter() - wall0
    report = build_report(scenario, cfg, summary, imp, peer_results, hil_events, bud, warnings, out,
                          device=device, wall_s=wall)
    write_json(out / "hil_report.json", report)
    try:
        plot_image_error(out, report)
    except Exception as exc:  # noqa: BLE001 - a plot must not lose the report
        log.error("hil_image_error.png not written: %r", exc)
    if interrupted is not None:
        raise interrupted
    return report


# --- a reference controller for the feature-lost rehearsal ---------------------------------

class _StalePixel:
    def __init__(self, cfg):
        self.ctrl, self.last = make_controller(cfg), None

    def step(self, t, meas):
        if meas.pixel is None and self.last is not None:
            meas = dataclasses.replace(meas, pixel=self.last)
        elif meas.pixel is not None:
            self.last = meas.pixel
        return self.ctrl.step(t, meas)

    def diagnostics(self):
        return self.ctrl.diagnostics()


def stale_pixel_controller(cfg):
    """The library's controller fed the last seen pixel while the feature is out of view: what
    "chasing a stale pixel" looks like, the baseline the feature-lost behaviour is compared with
    (``--factory hil.hil:stale_pixel_controller``)."""
    return _StalePixel(cfg)
