"""One co-simulation run with every process it needs (``helivs run``).

transport
  ``direct``  run_core.direct.run_direct: FMU and controller in one loop, no MAVLink.
  ``memory``  plant node here, controller node in a thread, MAVLink frames through memory queues.
  ``udp``     plant node here on 127.0.0.1 (a free port), controller in its own process
              (``python -m helivs.commands.controller``, i.e. ``helivs controller``) sending to it.
  ``tcp``     as udp over TCP: the plant a server on 127.0.0.1 (a free port), the controller its
              client (``tcp:127.0.0.1:PORT``).
  ``serial``  as udp over a pty pair: the plant holds the master, the controller opens the slave
              with pyserial (921600 bit/s, which a pty does not enforce).

The controller process gets its (ControllerConfig, period) pickled over its stdin pipe (only this
process can write to it) and the signing key, if any, in the environment (not on its command
line). It runs in its own session (process group); when the plant node ends (completed, diverged,
failsafe, error or Ctrl-C) the controller is given ``grace_s`` to exit on the vehicle's final
HEARTBEAT, then its whole group is terminated, then killed. Its output goes to DIR/controller.log,
its statistics (:meth:`ControllerNode.stats`) to DIR/controller_stats.json at its exit (no
periodic snapshots: they would stall the loop; a killed controller leaves none); summary.json gets
their timing as ``controller_timing`` (``step_us``: the controller library's calls per step,
``compute_us`` / ``compute_cpu_us``: complete state in -> setpoint sent, wall clock / CPU time of
its thread; ``off_cpu_us``: their difference per step, the time it waited for a CPU; percentiles in us;
``busy_wait``: the controller end's :meth:`UdpTransport.busy_wait`, None when it does not spin).
"""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import tty
from pathlib import Path

from mavlink_bridge import codec
from mavlink_bridge.controller_node import (
    ControllerNode,
    ControllerNodeConfig,
)
from mavlink_bridge.link import KEY_ENV, Link, LinkConfig
from mavlink_bridge.observer import DEFAULT_RATE_HZ, Observer
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig
from mavlink_bridge.transport import FdTransport, MemoryTransport, TcpTransport, UdpTransport
from run_core.direct import run_direct

mav = codec.mav
VEHICLE_IDS = (1, mav.MAV_COMP_ID_AUTOPILOT1)
CONTROLLER_IDS = (1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
SERIAL_BAUD = 921600


_TIMING = ("step_us", "compute_us", "compute_cpu_us", "off_cpu_us", "busy_wait")


def controller_timing(stats: dict | None) -> dict | None:
    """The timing entries of a controller node's :meth:`ControllerNode.stats` (None: no stats)."""
    return None if stats is None else {k: stats.get(k) for k in _TIMING}


class ControllerProcess:
    """The controller subprocess: start, wait with grace, terminate its process group."""

    def __init__(self, url: str, scenario, controller_mode: str, key: bytes | None, log_path: Path,
                 factory: str, extra_args: tuple[str, ...] = (), append_log: bool = False):
        cmd = [sys.executable, "-m", "helivs.commands.controller", "--connect", url,
               "--mode", controller_mode, "--target", "%d,%d" % VEHICLE_IDS, "--config-stdin",
               "--factory", factory, *extra_args]
        env = dict(os.environ)
        if key is not None:
            env[KEY_ENV] = key.hex()
            cmd.append("--signing-key-env")
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self.log_path = log_path
        self._log = open(log_path, "ab" if append_log else "wb")
        self.result: dict | None = None
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True)
        try:
            self.proc.stdin.write(pickle.dumps((scenario.controller_cfg, scenario.period_s)))
            self.proc.stdin.close()
        except BrokenPipeError:
            pass                    # it died at once; its log says why

    def stop(self, grace_s: float) -> dict:
        """Wait up to ``grace_s`` for a clean exit, then terminate/kill the group; report it."""
        if self.result is not None:
            return self.result
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.proc.wait()
        self._signal(signal.SIGKILL)          # anything it left behind in its group
        self._log.close()
        lines = self.log_path.read_text(errors="replace").splitlines()
        said = [ln for ln in lines if ln.startswith("helivs controller:")]
        self.result = {"controller_exit_code": self.proc.returncode,
                       "controller_message": (said[-1].split(":", 1)[1].strip() if said
                                              else (lines[-1] if lines else ""))}
        return self.result

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class ControllerThread:
    """The controller node on a thread (memory transport)."""

    def __init__(self, transport, scenario, controller_mode: str, key: bytes | None, factory: str):
        import importlib
        module, _, func = factory.partition(":")
        make_controller = getattr(importlib.import_module(module), func)
        ctrl = make_controller(dataclasses.replace(scenario.controller_cfg, mode=controller_mode))
        link = Link(transport, LinkConfig(*CONTROLLER_IDS, key))
        self.node = ControllerNode(link, ctrl, ControllerNodeConfig(
            mode=controller_mode, target=VEHICLE_IDS, period_s=scenario.period_s))
        self.status: int | None = None
        self.thread = threading.Thread(target=self._run, name="controller", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        with self.node.link:
            try:
                self.status = self.node.run()
            except Exception as exc:  # noqa: BLE001 - reported like a crashed process
                self.status, self.node.message = 1, f"controller thread failed: {exc!r}"

    def alive(self) -> bool:
        return self.thread.is_alive()

    def stop(self, grace_s: float) -> dict:
        self.thread.join(grace_s)
        return {"controller_exit_code": self.status, "controller_message": self.node.message,
                "controller_timing": controller_timing(self.node.stats())}


def run_cosim(scenario, out_dir: str | Path, transport: str = "udp", mode: str = "lockstep",
              controller_mode: str = "torque", progress=None, signing_key: bytes | None = None,
              plant_cfg: PlantNodeConfig | None = None, grace_s: float = 5.0,
              controller_factory: str = "controller:make_controller", *, fmu_path: str | Path | None = None,
              plots: bool = True, trajectory: bool = True, mavlink_out=(),
              mavlink_out_rate_hz: float = DEFAULT_RATE_HZ) -> dict:
    """Run ``scenario`` with every process it needs; write results to ``out_dir``.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
    out_dir : path
        Receives trajectory.csv, summary.json, plots (as the direct run) plus link.tlog and,
        for a controller process, controller.log.
    transport : {"udp", "tcp", "serial", "memory", "direct"}
    mode : {"lockstep", "realtime"}
    controller_mode : {"torque", "rate"}
    progress : callable(t [s], image error [px]) or None
        Called about once per simulated second.
    signing_key : bytes or None
        32-byte MAVLink 2 signing key for both ends; None = unsigned.
    plant_cfg : PlantNodeConfig or None
        Overrides the plant node's defaults (its mode fields are set from ``mode`` and
        ``controller_mode``).
    grace_s : float
        How long the controller may take to exit after the run, s.
    controller_factory : str
        "MODULE:FUNC" building the controller from a ControllerConfig (the controller library).
    fmu_path, plots, trajectory
        As in run_core.direct.run_direct (the FMU to run; write figures / trajectory.csv).
    mavlink_out : sequence of str
        Observer URLs (udpout:, udpin:, tcp:, tcpin:): telemetry for ground stations and their
        requests answered, outside the control loop (:mod:`mavlink_bridge.observer`).
    mavlink_out_rate_hz : float
        Telemetry rate of the observer links, Hz of wall clock.

    Returns
    -------
    dict
        The summary written to ``out_dir/summary.json``.
    """
    if transport == "direct":
        if mavlink_out:
            raise ValueError("--mavlink-out needs a MAVLink transport (udp, serial, memory)")
        return run_direct(scenario, out_dir, progress=progress, fmu_path=fmu_path, plots=plots,
                          trajectory=trajectory)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tlog = out / "link.tlog"
    tlog.unlink(missing_ok=True)
    stats_path = out / "controller_stats.json"
    stats_path.unlink(missing_ok=True)
    cfg = dataclasses.replace(plant_cfg or PlantNodeConfig(), mode=mode, controller_mode=controller_mode,
                              controller_ids=CONTROLLER_IDS)
    plant_cfg_link = LinkConfig(*VEHICLE_IDS, signing_key, tlog=tlog)
    slave_fd = None
    if transport == "memory":
        ours, theirs = MemoryTransport.pair()
    elif transport == "udp":
        ours = UdpTransport("127.0.0.1", 0, listen=True)
        url = "udpout:127.0.0.1:%d" % ours.address[1]
    elif transport == "tcp":
        ours = TcpTransport("127.0.0.1", 0, listen=True)
        url = "tcp:127.0.0.1:%d" % ours.address[1]
    elif transport == "serial":
        master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)            # no echo / line editing before the controller opens it
        ours = FdTransport(master_fd)
        url = f"serial:{os.ttyname(slave_fd)}:{SERIAL_BAUD}"
    else:
        raise ValueError(f"unknown transport {transport!r} (udp|tcp|serial|memory|direct)")
    peer = observer = None
    try:
        observer = Observer(mavlink_out, mavlink_out_rate_hz, VEHICLE_IDS) if mavlink_out else None
        with Link(ours, plant_cfg_link) as link:
            if transport == "memory":
                peer = ControllerThread(theirs, scenario, controller_mode, signing_key, controller_factory)
            else:
                spin = ("--spin", repr(cfg.lockstep_spin_s)) if mode == "lockstep" else ()
                peer = ControllerProcess(url, scenario, controller_mode, signing_key, out / "controller.log",
                                          controller_factory, ("--stats", str(stats_path), "--stats-interval", "0",
                                                               *spin))
            node = PlantNode(link, cfg)
            node.observer = observer
            node.peer_alive = peer.alive
            node.extra_at_end = lambda: _peer_end(peer, grace_s, transport, stats_path)
            return node.run(scenario, out, progress=progress, fmu_path=fmu_path, plots=plots,
                            trajectory=trajectory)
    finally:
        if peer is not None:
            peer.stop(0.0)
        if observer is not None:
            observer.close()
        if slave_fd is not None:
            os.close(slave_fd)


def _peer_end(peer, grace_s: float, transport: str, stats_path: Path) -> dict:
    """The controller's exit (given ``grace_s``) and timing, for summary.json."""
    end = {"transport": transport, **peer.stop(grace_s)}
    if "controller_timing" not in end:
        try:
            end["controller_timing"] = controller_timing(json.loads(stats_path.read_text()))
        except (OSError, ValueError):
            end["controller_timing"] = None     # killed before its first snapshot
    return end
