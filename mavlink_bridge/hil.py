"""Hardware-in-the-loop rehearsal (``helivs hil``): real time, real links, real faults.

One run = the plant node (this process, the FMU paced to the wall clock with speed factor K) and
the controller in its own process, over UDP or over a serial line (a pty pair: the controller
opens the slave, a real device path such as /dev/pts/3, with pyserial, as on a companion
computer), with the link impaired between them (:mod:`mavlink_bridge.impair`) and faults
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

The controller is the library's (``controller:make_controller``) unless ``--factory`` names
another; ``mavlink_bridge.onboard:hover_controller`` is a light stand-in for link tests.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import re
import signal
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from helivs.results import convergence_verdict
from mavlink_bridge import budget
from mavlink_bridge.impair import ImpairedTransport, ImpairSpec, SpecError, parse_time

log = logging.getLogger("helivs.hil")
EXIT_OK, EXIT_DIVERGED, EXIT_USAGE = 0, 1, 2
_FAULT = re.compile(r"^(kill|restart)@([^:]+)(?::(.+))?$")


class HilError(ValueError):
    """A rehearsal that must not start (bad option, link budget exceeded)."""


@dataclass(frozen=True)
class Fault:
    """``kill@T``: the controller process gets SIGKILL at simulation time T [s];
    ``restart@T:D``: killed at T and a new controller process started D s (simulation) later."""

    kind: str
    t_s: float
    restart_after_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> "Fault":
        m = _FAULT.match(text.strip())
        if not m:
            raise HilError(f"--fault {text!r}: write kill@T or restart@T:D (seconds of simulation time)")
        kind, t, d = m.groups()
        try:
            t_s = parse_time(t, f"--fault {text} time")
            d_s = parse_time(d, f"--fault {text} delay") if d is not None else None
        except SpecError as exc:
            raise HilError(str(exc)) from None
        if kind == "restart" and d_s is None:
            raise HilError(f"--fault {text!r}: restart needs the delay, restart@T:D")
        if kind == "kill" and d_s is not None:
            raise HilError(f"--fault {text!r}: kill takes no delay (did you mean restart@{t}:{d}?)")
        return cls(kind, t_s, d_s)


@dataclass
class HilConfig:
    """A rehearsal's options (the command line of ``helivs hil``; times in simulation seconds).

    Attributes
    ----------
    link : "udp" or "serial"
    baud : int
        Serial bit rate (the line model: baud / 10 bytes/s each way).
    impair : ImpairSpec
    speed : float
        Speed factor K (1 = real time).
    faults : tuple of Fault
    controller_mode : "torque" or "rate"
    controller_factory : str
    signing_key : bytes or None
    setpoint_timeout_s : float
        Age of the held setpoint that fires the plant's failsafe.
    failsafe_hold_s : float
        Hover-hold phase of the failsafe (recovery possible), then descent (latched).
    failsafe_duration_s : float
        Failsafe flight after which the run ends.
    recover : bool
        Hand control back when the link returns during the hover-hold phase.
    resume_blend_s : float
    max_gap_s : float, "timeout" or None
        Controller clock clamp after an outage (mavlink_bridge.controller_node); "timeout" (the
        default) = ``setpoint_timeout_s``: a gap the plant's failsafe has covered is not
        integrated over, a shorter one (held setpoint applied all along) is; None = off.
    slip_after_s : float or None
        A plant step later than this moves its schedule instead of racing to catch up
        (mavlink_bridge.plant_node); None = catch up.
    silence_timeout_s : float
        The controller exits after this long without the vehicle (converted to wall time).
    allow_overload : bool
        Start even when the message rates exceed the link (default: refuse).
    delay_margin_s : float, "auto" or None
        Delay margin to compare the loop delay with; "auto": ``controller.stability`` after the run.
    diagnostics : bool
        The controller sends IBVS_DIAGNOSTICS.
    convergence_window_s : float
        Windows of the convergence verdict (first vs last).
    """

    link: str = "udp"
    baud: int = 921600
    impair: ImpairSpec = field(default_factory=ImpairSpec)
    speed: float = 1.0
    faults: tuple[Fault, ...] = ()
    controller_mode: str = "torque"
    controller_factory: str = "controller:make_controller"
    signing_key: bytes | None = None
    setpoint_timeout_s: float = 0.1
    failsafe_hold_s: float = 2.0
    failsafe_duration_s: float = 5.0
    recover: bool = True
    resume_blend_s: float = 0.2
    max_gap_s: float | str | None = "timeout"
    silence_timeout_s: float = 2.0
    allow_overload: bool = False
    delay_margin_s: float | str | None = "auto"
    diagnostics: bool = True
    convergence_window_s: float = 3.0
    grace_s: float = 5.0
    slip_after_s: float | None = 0.02


# --- link budget -----------------------------------------------------------------------------

def link_capacity(cfg: HilConfig) -> float | None:
    """bytes/s of the narrowest direction: the serial line, or an impairment ``rate`` limit."""
    caps = []
    if cfg.link == "serial":
        caps.append(cfg.baud / 10.0)
    for d in (cfg.impair.down, cfg.impair.up):
        if d.rate_bytes_s:
            caps.append(d.rate_bytes_s)
    return min(caps) if caps else None


def budget_report(scenario, cfg: HilConfig) -> dict:
    """The link budget of ``scenario`` on ``cfg``'s link: rows, totals, utilisation, verdict."""
    rows = budget.link_budget(scenario.period_s, cfg.controller_mode, cfg.signing_key is not None,
                              cfg.diagnostics)
    cap = link_capacity(cfg)
    res = budget.check(rows, cap)
    title = (f"link budget: {scenario.name}, {1 / scenario.period_s:g} Hz control, "
             f"{'signed' if cfg.signing_key else 'unsigned'}, "
             + (f"serial {cfg.baud} baud" if cfg.link == "serial" else "UDP"))
    return {"rows": [dict(dataclasses.asdict(r), bytes_s=r.bytes_s) for r in rows], **res,
            "table": budget.table(rows, cap, title),
            "verdict": budget.verdict_text(res, cfg.baud if cfg.link == "serial" else None)}


# --- the run ---------------------------------------------------------------------------------

class _Peers:
    """The controller process(es) of a run: start, kill, restart, collect."""

    def __init__(self, url, scenario, cfg: HilConfig, out: Path):
        self.url, self.scenario, self.cfg, self.out = url, scenario, cfg, out
        self.procs: list = []
        self.lock = threading.Lock()
        #: called before a restarted controller starts (serial: discard what the dead one left unread)
        self.before_restart = None

    def start(self):
        from mavlink_bridge.launcher import ControllerProcess
        i = len(self.procs)
        if i > 0 and self.before_restart is not None:
            self.before_restart()
        sfx = "" if i == 0 else f".{i}"
        args = ["--stats", str(self.out / f"controller_stats{sfx}.json"),
                "--tlog", str(self.out / f"controller{sfx}.tlog"),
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
            pid = self.peers.kill()
            self.events.append({"t_s": self._now(), "event": "controller_killed", "source": "hil",
                                "detail": f"SIGKILL to controller process {pid} ({f.kind}@{f.t_s:g})"})
            log.warning("t = %.3f s: controller process %s killed", self._now(), pid)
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
    from mavlink_bridge.launcher import CONTROLLER_IDS, VEHICLE_IDS
    from mavlink_bridge.link import Link, LinkConfig
    from mavlink_bridge.onboard import FailsafeConfig
    from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
    from mavlink_bridge.transport import FdTransport, UdpTransport

    cfg = cfg or HilConfig()
    if cfg.link not in ("udp", "serial"):
        raise HilError(f"--link {cfg.link!r}: udp or serial")
    if not (cfg.speed > 0 and math.isfinite(cfg.speed)):
        raise HilError(f"--speed {cfg.speed}: must be > 0")
    if cfg.link == "serial" and not cfg.baud > 0:
        raise HilError(f"--baud {cfg.baud}: must be > 0")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in list(out.glob("controller_stats*.json")) + list(out.glob("controller*.tlog")) + [out / "link.tlog"]:
        stale.unlink(missing_ok=True)
    bud = budget_report(scenario, cfg)
    warnings = []
    if bud["verdict"]:
        if not bud["fits"] and not cfg.allow_overload:
            raise HilError(f"refusing to start: {bud['verdict']}\n{bud['table']}\n"
                           f"(--allow-overload starts anyway: the queue, the latency and then the "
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
    try:
        with Link(imp, LinkConfig(*VEHICLE_IDS, cfg.signing_key, tlog=out / "link.tlog")) as link:
            peers.start()
            node = PlantNode(link, pcfg)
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
            summary = node.run(scenario, out, progress=progress)
    finally:
        faults.stop.set()
        if not peer_results:
            peers.stop(0.0)
        if slave_fd is not None:
            os.close(slave_fd)
    wall = time.perf_counter() - wall0
    report = build_report(scenario, cfg, summary, imp, peer_results, hil_events, bud, warnings, out,
                          device=device, wall_s=wall)
    (out / "hil_report.json.tmp").write_text(json.dumps(report, indent=2, default=_json_default,
                                                        allow_nan=False) + "\n")
    (out / "hil_report.json.tmp").replace(out / "hil_report.json")
    try:
        plot_image_error(out, report)
    except Exception as exc:  # noqa: BLE001 - a plot must not lose the report
        log.error("hil_image_error.png not written: %r", exc)
    return report


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, complex):
        return [o.real, o.imag]
    raise TypeError(type(o))


def _clean(x):
    """NaN/inf -> None, recursively (hil_report.json is strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# --- the report ------------------------------------------------------------------------------

def _trajectory(out: Path) -> dict[str, np.ndarray]:
    from helivs.results import COLUMNS
    lines = (out / "trajectory.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    a = np.array([r for r in rows if len(r) == len(COLUMNS)], dtype=float).reshape(-1, len(COLUMNS))
    return {c: a[:, i] for i, c in enumerate(COLUMNS)}


def convergence(t: np.ndarray, err: np.ndarray, diverged: bool, window_s: float) -> dict:
    """First vs last window of the image error, judged by helivs.results.convergence_verdict."""
    ok = np.isfinite(err)
    if not ok.any():
        return {"verdict": "diverges" if diverged else "inconclusive", "first_max_px": None, "last_max_px": None}
    tt, ee = t[ok], err[ok]
    first = float(ee[tt <= tt[0] + window_s].max())
    last = float(ee[tt >= t[-1] - window_s].max()) if (tt >= t[-1] - window_s).any() else math.inf
    v = convergence_verdict(first, last, diverged)
    return {"verdict": v, "first_max_px": first, "last_max_px": last, "ratio": last / first,
            "window_s": window_s, "initial_px": float(ee[0]), "final_px": float(ee[-1])}


def _steps(tr: dict, i0: int, i1: int) -> dict:
    """Largest per-period change of the applied inputs over rows i0..i1."""
    u = tr["u"][i0:i1]
    tau = np.column_stack([tr["tau_x"][i0:i1], tr["tau_y"][i0:i1], tr["tau_z"][i0:i1]])
    ok = np.isfinite(u)
    u, tau = u[ok], tau[ok]
    if u.size < 2:
        return {"du_max_n": None, "dtau_max_n": None}
    return {"du_max_n": float(np.abs(np.diff(u)).max()),
            "dtau_max_n": float(np.abs(np.diff(tau, axis=0)).max())}


#: "no jump" bounds (docs/hil.md): per-period input change, N; its ratio to the nominal run's;
#: tilt, deg; height change, m
JUMP_STEP_N, JUMP_RATIO, JUMP_TILT_DEG, JUMP_HEIGHT_M = 0.25, 10.0, 10.0, 0.5


def resume_checks(tr: dict, episodes: list[dict], h: float, blend_s: float,
                  first_fault_s: float | None) -> list[dict]:
    """For each recovered failsafe: did control come back without a jump?

    "No jump" (docs/hil.md), over the handover window from 2 periods before the recovery to
    ``blend_s`` + 0.5 s after it: the largest change of the applied thrust and of each tau from
    one control period to the next is at most JUMP_STEP_N (0.25 N) and at most JUMP_RATIO (10)
    times the largest such change in the nominal flight before the first fault (from t = 0.5 s;
    skipped when there is less than 10 periods of it), the attitude stays within JUMP_TILT_DEG
    (10 deg) of level and the height within JUMP_HEIGHT_M (0.5 m) of where the failsafe took over.
    """
    t = tr["t"]
    nominal = None
    if first_fault_s is not None:
        n0 = int(np.searchsorted(t, first_fault_s))
        k0 = int(np.searchsorted(t, 0.5))        # past the start-up transient
        if n0 - k0 > 10:
            nominal = _steps(tr, k0, n0)
    out = []
    for e in episodes:
        if e.get("recovered_t_s") is None:
            continue
        tr_s = e["recovered_t_s"]
        i0 = int(np.searchsorted(t, tr_s - 2 * h - 1e-9))
        i1 = int(np.searchsorted(t, tr_s + blend_s + 0.5))
        st = _steps(tr, i0, i1)
        tilt = float(np.degrees(np.maximum(np.abs(tr["phi"][i0:i1]), np.abs(tr["theta"][i0:i1])).max()))
        j = int(np.searchsorted(t, e["t_fire_s"]))
        dz = float(np.abs(tr["z"][i0:i1] - tr["z"][j]).max())
        ratio = None
        if nominal and st["du_max_n"] is not None:
            ratio = max(st["du_max_n"] / max(nominal["du_max_n"], 1e-9),
                        st["dtau_max_n"] / max(nominal["dtau_max_n"], 1e-9))
        ok = (st["du_max_n"] is not None and st["du_max_n"] <= JUMP_STEP_N and st["dtau_max_n"] <= JUMP_STEP_N
              and (ratio is None or ratio <= JUMP_RATIO) and tilt <= JUMP_TILT_DEG and dz <= JUMP_HEIGHT_M)
        j0 = int(np.searchsorted(t, e["t_fire_s"] - 2 * h - 1e-9))
        out.append({"recovered_t_s": tr_s, "t_fire_s": e["t_fire_s"], "window_s": [float(t[i0]), float(t[min(i1, len(t) - 1)])],
                    **st, "ratio_to_nominal": ratio, "max_tilt_deg": tilt, "max_height_change_m": dz,
                    "nominal_steps": nominal, "failsafe_entry_steps": _steps(tr, j0, j0 + 6),
                    "no_jump": bool(ok)})
    return out


def occlusion_checks(tr: dict, windows) -> list[dict]:
    """For each ``occlude`` window: how far the vehicle moved while the controller was blind
    (horizontal displacement, height and yaw change), and the horizontal speed at its start."""
    t, out = tr["t"], []
    for w in windows:
        if w.kind != "occlude":
            continue
        i0, i1 = int(np.searchsorted(t, w.start_s)), int(np.searchsorted(t, w.end_s))
        if i1 <= i0 or i0 >= len(t):
            continue
        i1 = min(i1, len(t) - 1)
        x, y, z, psi = (tr[c][i0:i1 + 1] for c in ("x", "y", "z", "psi"))
        out.append({"start_s": w.start_s, "end_s": w.end_s,
                    "horizontal_displacement_m": float(math.hypot(x[-1] - x[0], y[-1] - y[0])),
                    "max_horizontal_excursion_m": float(np.hypot(x - x[0], y - y[0]).max()),
                    "max_height_change_m": float(np.abs(z - z[0]).max()),
                    "max_yaw_change_rad": float(np.abs(psi - psi[0]).max()),
                    "horizontal_speed_at_start_mps": float(math.hypot(tr["vx"][i0], tr["vy"][i0])),
                    "image_error_at_start_px": float(tr["image_error_px"][i0]),
                    "image_error_at_end_px": float(tr["image_error_px"][i1])})
    return out


def auto_delay_margin(scenario) -> dict:
    """The sampled delay margin of ``scenario`` from ``controller.stability`` (torque mode)."""
    from controller import stability
    r = stability.analyse(scenario, paper_notes=False, periods=None, verify_delay=False)
    d = r.delay
    return {"delay_margin_s": float(d.get("sampled_s", d["continuous_s"])),
            "continuous_s": float(d["continuous_s"]), "frequency_rad_s": float(d.get("sampled_frequency_rad_s",
                                                                                   d["continuous_frequency_rad_s"])),
            "source": "controller.stability.analyse (theta-hat frozen at the scenario's estimate)"}


def build_report(scenario, cfg: HilConfig, summary: dict, imp: ImpairedTransport, peers: list[dict],
                 hil_events: list[dict], bud: dict, warnings: list[str], out: Path, device=None,
                 wall_s: float | None = None) -> dict:
    """Assemble hil_report.json (see the module docstring)."""
    h, K = scenario.period_s, cfg.speed
    tr = _trajectory(out)
    rt = summary.get("realtime") or {}
    # controller timing: every process's statistics; the budget is the wall-clock period h / K
    ctrl = []
    for i, p in enumerate(peers):
        st = p.get("stats") or {}
        ctrl.append({"process": i, "pid": p.get("pid"), "exit_code": p.get("controller_exit_code"),
                     "message": p.get("controller_message"), "steps": st.get("steps"),
                     "compute_us": st.get("compute_us"), "step_us": st.get("step_us"),
                     "frames_sent": st.get("frames_sent"), "frames_received": st.get("frames_received"),
                     "rejected": st.get("rejected"), "rejections": st.get("rejections"),
                     "clock_offset_s": st.get("clock_offset_s"), "stats_file_found": bool(st)})
    main = ctrl[0] if ctrl else {}
    period_us = h / K * 1e6
    comp = main.get("compute_us")
    timing = {
        "speed": K, "period_s": h, "wall_period_us": period_us,
        "achieved_rate_hz": rt.get("achieved_rate_hz"), "nominal_rate_hz": K / h,
        "achieved_speed": rt.get("achieved_speed"),
        "lateness_us": rt.get("lateness_us"), "interval_jitter_us": rt.get("interval_jitter_us"),
        "overruns": rt.get("overruns"), "slips": rt.get("slips"), "slipped_wall_s": rt.get("slipped_wall_s"),
        "largest_slip": rt.get("largest_slip"), "loop_wall_time_s": summary.get("loop_wall_time_s"),
        "controller_compute_us": comp, "controller_step_us": main.get("step_us"),
        "compute_p99_under_period": (comp["p99"] < period_us) if comp else None,
        "compute_max_under_period": (comp["max"] < period_us) if comp else None,
    }
    # messages
    istats = imp.report()
    plant_rej = summary.get("rejections", {})
    msgs = {
        "plant": {"frames_sent": summary.get("frames_sent"), "frames_received": summary.get("frames_received"),
                  "rejected": summary.get("rejected_messages"), "rejections": plant_rej,
                  "stale_setpoints": summary.get("stale_setpoints"),
                  "send_errors": getattr(imp.inner, "send_errors", 0)},
        "controller": [{k: c[k] for k in ("process", "frames_sent", "frames_received", "rejected", "rejections")}
                       for c in ctrl],
        "link": istats,
        "corrupted_frames": {d: istats[d]["corrupted_frames"] for d in istats},
        "lost_frames": {d: istats[d]["lost_frames"] for d in istats},
        "rejected_at_plant_link_layer": sum(v for k, v in plant_rej.items()
                                            if k in ("garbage", "truncated", "bad_crc", "malformed", "unknown_id",
                                                     "unsigned", "bad_signature")),
    }
    # events, merged and sorted by time
    events = [dict(e, source="plant") for e in summary.get("events", [])]
    for c, p in zip(ctrl, peers):
        for e in ((p.get("stats") or {}).get("events") or []):
            events.append(dict(e, source=f"controller[{c['process']}]"))
    events += hil_events
    for w in imp.spec.windows:
        what = "outage" if w.kind == "outage" else "occlusion"
        dirs = "" if w.direction == "both" else f" ({w.direction} only)"
        events.append({"t_s": w.start_s, "event": f"{what}_start", "source": "impairment",
                       "detail": f"{w.kind}@{w.start_s:g}:{w.duration_s:g}{dirs}"})
        events.append({"t_s": w.end_s, "event": f"{what}_end", "source": "impairment", "detail": ""})
    t_end = float(tr["t"][-1]) if tr["t"].size else 0.0
    events = sorted((e for e in events if e["t_s"] <= t_end + 1e-9), key=lambda e: e["t_s"])
    # convergence, delay margin
    conv = convergence(tr["t"], tr["image_error_px"], bool(summary.get("diverged")), cfg.convergence_window_s)
    margin = None
    if cfg.delay_margin_s == "auto":
        try:
            margin = auto_delay_margin(scenario) if cfg.controller_mode == "torque" else None
        except Exception as exc:  # noqa: BLE001 - the report stands without it
            log.warning("delay margin not computed (controller.stability): %r", exc)
            margin = {"delay_margin_s": None, "source": f"controller.stability failed: {exc!r}"}
    elif cfg.delay_margin_s is not None:
        margin = {"delay_margin_s": float(cfg.delay_margin_s), "source": "given (--delay-margin)"}
    age = summary.get("setpoint_age_ms")
    delay = {"setpoint_age_ms": age,
             "note": "age of the applied setpoint (simulation time minus its stamp) per step: the loop's "
                     "input delay compared with the lockstep loop (0), which `helivs stability` analyses"}
    if margin and margin.get("delay_margin_s") and age:
        m = margin["delay_margin_s"]
        pred = "converges" if age["median"] / 1e3 < m else "diverges"
        latched = summary.get("failsafe") is not None and (summary["failsafe"].get("recovered_t_s") is None)
        if latched:
            agrees, why = None, "the run ended in the failsafe: the loop was cut, the comparison does not apply"
        elif conv["verdict"] == "inconclusive":
            agrees, why = None, "the convergence verdict is inconclusive (a longer run decides)"
        else:
            agrees, why = pred == conv["verdict"], ""
        delay.update(margin, loop_delay_s=age["median"] / 1e3, ratio_to_margin=age["median"] / 1e3 / m,
                     predicted=pred, observed=conv["verdict"], agrees=agrees)
        if why:
            delay["agrees_note"] = why
    elif margin:
        delay.update(margin)
    first_fault = min([w.start_s for w in imp.spec.windows] + [f.t_s for f in cfg.faults], default=None)
    episodes = summary.get("failsafe_episodes", [])
    report = {
        "scenario": scenario.name, "duration_s": scenario.duration_s, "link": cfg.link,
        "device": device, "baud": cfg.baud if cfg.link == "serial" else None,
        "impair": imp.spec.to_json(), "faults": [dataclasses.asdict(f) for f in cfg.faults],
        "controller_mode": cfg.controller_mode, "controller_factory": cfg.controller_factory,
        "signed": cfg.signing_key is not None,
        "options": {"setpoint_timeout_s": cfg.setpoint_timeout_s, "failsafe_hold_s": cfg.failsafe_hold_s,
                    "failsafe_duration_s": cfg.failsafe_duration_s, "recover": cfg.recover,
                    "resume_blend_s": cfg.resume_blend_s, "max_gap_s": cfg.max_gap_s,
                    "slip_after_s": cfg.slip_after_s},
        "result": {"reason": summary.get("reason"), "diverged": summary.get("diverged"),
                   "sim_time_s": summary.get("sim_time_s"), "final_image_error_px": summary.get("final_image_error_px"),
                   "final_position_ned_m": summary.get("final_position_ned_m"), "wall_time_s": wall_s},
        "convergence": conv, "delay": delay, "timing": timing, "controllers": ctrl, "messages": msgs,
        "failsafe": summary.get("failsafe"), "failsafe_episodes": episodes,
        "resume": resume_checks(tr, episodes, h, cfg.resume_blend_s, first_fault),
        "occlusions": occlusion_checks(tr, imp.spec.windows),
        "events": events, "link_budget": {k: v for k, v in bud.items()}, "warnings": warnings,
    }
    return _clean(report)


# --- the plot --------------------------------------------------------------------------------

def plot_image_error(out: Path, report: dict) -> Path:
    """hil_image_error.png: |y - y_d| over time, impairment windows shaded, events marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr = _trajectory(out)
    t, e = tr["t"], tr["image_error_px"]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(t, e, lw=1.0, color="k", label="image error")
    colours = {"outage": "tab:red", "occlusion": "tab:purple"}
    spans = {}
    for ev in report["events"]:
        for kind in colours:
            if ev["event"] == f"{kind}_start":
                spans.setdefault(kind, []).append([ev["t_s"], None])
            elif ev["event"] == f"{kind}_end" and spans.get(kind) and spans[kind][-1][1] is None:
                spans[kind][-1][1] = ev["t_s"]
    for kind, ss in spans.items():
        for i, (a, b) in enumerate(ss):
            ax.axvspan(a, b if b is not None else t[-1], color=colours[kind], alpha=0.18,
                       label=kind if i == 0 else None)
    marks = {"failsafe_fired": ("tab:orange", "--"), "failsafe_recovered": ("tab:green", "--"),
             "failsafe_descent": ("tab:brown", "-."), "controller_killed": ("tab:red", ":"),
             "controller_started": ("tab:blue", ":"), "feature_lost": ("tab:purple", ":"),
             "gap_clamped": ("tab:gray", ":")}
    seen = set()
    for ev in report["events"]:
        if ev["event"] in marks:
            c, ls = marks[ev["event"]]
            ax.axvline(ev["t_s"], color=c, ls=ls, lw=1.2, label=None if ev["event"] in seen else ev["event"])
            seen.add(ev["event"])
    imp = report["impair"]
    rand = [f"{k}" for k in ("delay_s", "jitter_s", "loss", "dup", "reorder", "corrupt", "ber")
            if imp["down"].get(k) or imp["up"].get(k)]
    title = f"{report['scenario']} over {report['link']}" + (f" {report['baud']} baud" if report["baud"] else "")
    title += f", K = {report['timing']['speed']:g}"
    if imp["text"]:
        title += f"\nimpair: {imp['text']}"
    if report["faults"]:
        title += "  faults: " + ", ".join(f"{f['kind']}@{f['t_s']:g}" for f in report["faults"])
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("t [s] (simulation)")
    ax.set_ylabel("|y - y_d| [px]")
    finite = e[np.isfinite(e)]
    if finite.size and finite.max() / max(finite.min(), 1e-6) > 50:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    if rand:
        ax.text(0.01, 0.02, "random impairments (whole run): " + ", ".join(rand), transform=ax.transAxes,
                fontsize=7, color="0.3")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = out / "hil_image_error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


# --- a reference controller for the feature-lost rehearsal ---------------------------------

class _StalePixel:
    def __init__(self, cfg):
        from controller import make_controller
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
    (``--factory mavlink_bridge.hil:stale_pixel_controller``)."""
    return _StalePixel(cfg)


# --- command line ----------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="helivs hil",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Hardware-in-the-loop rehearsal: the plant in real time (speed factor K), the\n"
                    "controller in its own process over UDP or a serial pty pair (it opens the slave\n"
                    "device path), the link impaired between them, faults on schedule. Writes what\n"
                    "`helivs run` writes plus hil_report.json and hil_image_error.png to --out.\n"
                    "docs/hil.md explains it all.",
        epilog="""impairment spec (--impair; comma separated; up. / down. prefix = one direction;
all times are simulation time):
  delay=10ms jitter=2ms     per packet, each direction (loop delay ~ 2 x delay + 1 period)
  loss=5% dup=1%            drop / deliver twice
  reorder=1% reorder_gap=5ms  hold a packet back so later ones overtake it
  corrupt=1% ber=1e-6       flip one bit in a packet / every bit with this probability
  rate=20000 | rate=57600bps  bandwidth limit, bytes/s or bit/s (8N1); queue=4096 sender buffer
  outage@10:0.5             nothing either way for 0.5 s from t = 10 s (up./down. for one way)
  occlude@3:1               the camera reports the feature not visible for 1 s
  seed=7                    random impairments are seeded (default 0)

faults (--fault, repeatable): kill@T (SIGKILL to the controller at t = T s), restart@T:D
(killed at T, a new controller process D s later).

failsafes: setpoint older than --setpoint-timeout -> level hover-hold for --failsafe-hold s,
recoverable (control handed back, blended over --resume-blend s) when fresh setpoints return,
then a 1 m/s controlled descent (latched); the run ends --failsafe-duration s after it fired.

examples:
  helivs hil scenarios/hil.toml --link serial --baud 921600 --out runs/hil-serial
  helivs hil hil --link udp --impair delay=10ms,jitter=2ms,loss=5% --speed 2 --out runs/hil-lossy
  helivs hil hil --link udp --impair outage@3:0.5 --out runs/hil-outage
  helivs hil hil --link serial --baud 57600 --budget-only     (refused: the rates do not fit)

exit status: 0 completed, 1 diverged or ended in the failsafe, 2 refused (options, link budget).""")
    p.add_argument("scenario", nargs="?", default="paper", help="scenario TOML or name (default: paper; "
                   "`hil` is a 10 s run near hover, see docs/hil.md)")
    p.add_argument("--link", choices=("udp", "serial"), default="udp", help="default: udp")
    p.add_argument("--baud", type=int, default=921600, metavar="N",
                   help="serial bit rate, modelled as N/10 bytes/s each way (default: %(default)s)")
    p.add_argument("--impair", default="", metavar="SPEC", help="link impairments (see below)")
    p.add_argument("--speed", type=float, default=1.0, metavar="K", help="speed factor, 1 = real time (default: 1)")
    p.add_argument("--fault", action="append", default=[], metavar="F", help="kill@T or restart@T:D (repeatable)")
    p.add_argument("--out", required=False, metavar="DIR", help="result folder (default: runs/hil-<scenario>)")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario duration, s")
    p.add_argument("--controller-mode", choices=("torque", "rate"), default="torque")
    p.add_argument("--factory", default="controller:make_controller", metavar="MODULE:FUNC",
                   help="controller library factory (default: %(default)s)")
    p.add_argument("--setpoint-timeout", type=float, default=0.1, metavar="S",
                   help="setpoint age that fires the plant failsafe, s (default: %(default)s)")
    p.add_argument("--failsafe-hold", type=float, default=2.0, metavar="S",
                   help="hover-hold phase (recoverable), s (default: %(default)s)")
    p.add_argument("--failsafe-duration", type=float, default=5.0, metavar="S",
                   help="failsafe flight before the run ends, s (default: %(default)s)")
    p.add_argument("--resume-blend", type=float, default=0.2, metavar="S",
                   help="blend from hover-hold back to the controller over S s (default: %(default)s)")
    p.add_argument("--no-recover", action="store_true", help="latch the failsafe (as `helivs run`)")
    p.add_argument("--max-gap", type=float, default=None, metavar="S",
                   help="controller integrates at most S s across a gap in the states; 0 = off "
                        "(default: the setpoint timeout)")
    p.add_argument("--slip-after", type=float, default=0.02, metavar="S",
                   help="a plant step later than S s (simulation) shifts the schedule instead of being "
                        "caught up back to back; 0 = always catch up (default: %(default)s)")
    p.add_argument("--silence-timeout", type=float, default=2.0, metavar="S",
                   help="controller exits after S s (simulation) without the vehicle (default: %(default)s)")
    p.add_argument("--delay-margin", default="auto", metavar="S|auto|none",
                   help="delay margin to compare the loop delay with; auto = from controller.stability, "
                        "computed after the run (default: auto)")
    p.add_argument("--no-diagnostics", action="store_true", help="the controller sends no IBVS_DIAGNOSTICS")
    p.add_argument("--allow-overload", action="store_true",
                   help="start even if the message rates exceed the link (default: refuse)")
    p.add_argument("--budget-only", action="store_true", help="print the link budget and exit")
    p.add_argument("--signing-key-file", metavar="PATH", help="MAVLink 2 signing with this 32-byte key")
    p.add_argument("--signing-key-env", metavar="VAR", nargs="?", const="HELIVS_MAVLINK_KEY",
                   help="signing with the key (64 hex digits) in env variable VAR")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    return p


def config_from_args(args: argparse.Namespace) -> HilConfig:
    from mavlink_bridge.link import load_key
    try:
        spec = ImpairSpec.parse(args.impair)
    except SpecError as exc:
        raise HilError(f"--impair: {exc}") from None
    if args.link == "udp" and args.baud != 921600:
        raise HilError("--baud applies to --link serial only (use --impair rate=... to limit UDP)")
    if args.delay_margin in ("auto", "none"):
        dm = None if args.delay_margin == "none" else "auto"
    else:
        try:
            dm = parse_time(args.delay_margin, "--delay-margin")
        except SpecError as exc:
            raise HilError(str(exc)) from None
    return HilConfig(link=args.link, baud=args.baud, impair=spec, speed=args.speed,
                     faults=tuple(Fault.parse(f) for f in args.fault), controller_mode=args.controller_mode,
                     controller_factory=args.factory, signing_key=load_key(args.signing_key_file, args.signing_key_env),
                     setpoint_timeout_s=args.setpoint_timeout, failsafe_hold_s=args.failsafe_hold,
                     failsafe_duration_s=args.failsafe_duration, recover=not args.no_recover,
                     resume_blend_s=args.resume_blend,
                     max_gap_s="timeout" if args.max_gap is None else (args.max_gap or None),
                     silence_timeout_s=args.silence_timeout, allow_overload=args.allow_overload,
                     slip_after_s=args.slip_after or None,
                     delay_margin_s=dm, diagnostics=not args.no_diagnostics)


def summary_text(r: dict) -> str:
    """A few lines for the terminal."""
    tm, c, m = r["timing"], r["convergence"], r["messages"]
    comp = tm.get("controller_compute_us") or {}
    lines = [f"result: {r['result']['reason']} (diverged: {r['result']['diverged']}); convergence: {c['verdict']}"
             + (f" (last/first window max {c['ratio']:.2f})" if c.get("ratio") is not None else ""),
             f"rate: {tm['achieved_rate_hz'] or float('nan'):.1f} Hz of {tm['nominal_rate_hz']:.1f}; lateness p99 "
             f"{(tm['lateness_us'] or {}).get('p99', float('nan')):.0f} us; controller compute p50/p99/max "
             f"{comp.get('p50', float('nan')):.0f}/{comp.get('p99', float('nan')):.0f}/{comp.get('max', float('nan')):.0f} us "
             f"vs period {tm['wall_period_us']:.0f} us"
             + (f"; {tm['slips']} schedule slip(s), {1e3 * tm['slipped_wall_s']:.0f} ms" if tm.get("slips") else ""),
             f"link lost frames down/up {m['lost_frames']['down']}/{m['lost_frames']['up']}, corrupted "
             f"{m['corrupted_frames']['down']}/{m['corrupted_frames']['up']}, rejected at the plant "
             f"{m['plant']['rejected']}"]
    d = r["delay"]
    if d.get("predicted"):
        lines.append(f"loop delay {1e3 * d['loop_delay_s']:.1f} ms vs delay margin {1e3 * d['delay_margin_s']:.0f} ms: "
                     f"predicted {d['predicted']}, observed {d['observed']}"
                     + (f" ({d['agrees_note']})" if d.get("agrees_note") else ""))
    for e in r["events"]:
        if e["event"] not in ("gap_clamped",):
            lines.append(f"  t = {e['t_s']:8.3f} s  {e['event']:<20} {e.get('detail', '')}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``helivs hil``: see the module docstring and ``--help``; returns the exit status."""
    from helivs.scenario import ScenarioError, load_scenario
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        cfg = config_from_args(args)
        scenario = load_scenario(args.scenario, duration_s=args.duration)
        if args.budget_only:
            bud = budget_report(scenario, cfg)
            print(bud["table"])
            if bud["verdict"]:
                print(("REFUSED: " if not bud["fits"] else "WARNING: ") + bud["verdict"])
            return EXIT_OK if bud["fits"] else EXIT_USAGE
        out = Path(args.out or f"runs/hil-{scenario.name}")
        print(budget_report(scenario, cfg)["table"], file=sys.stderr)

        def progress(t, err):
            print(f"\r  t = {t:7.2f} s   |dy| = {err:9.3f} px", end="", file=sys.stderr, flush=True)
        report = run_hil(scenario, out, cfg, progress=None if args.quiet else progress)
    except (HilError, ScenarioError) as exc:
        print(f"helivs hil: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not args.quiet:
        print(file=sys.stderr)
    print(summary_text(report))
    print(f"results in {out}/ (hil_report.json, hil_image_error.png)", file=sys.stderr)
    return EXIT_DIVERGED if report["result"]["diverged"] else EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
