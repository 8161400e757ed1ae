"""Real time under a flood: the plant node (this process) runs the ``hil`` scenario in real time
over UDP with the controller in its own process while a second process on 127.0.0.1 sends
datagrams to the plant's port.

    python benchmarks/bench_flood.py [--kind junk|unsigned|none] [--rate 20000] [--seconds 5]
                                     [--start 1] [--duration 7] [--factory controller:make_controller]

kinds: ``junk`` (unsigned link): garbage datagrams (1 byte, random 2-1400 bytes, cut frames) and
valid frames from strangers' ids (in-range setpoints, a GCS's HEARTBEATs, MAVLink 1 frames);
``unsigned`` (signed link): unsigned frames with the controller's ids (in-range setpoints and
HEARTBEATs); ``none``: a clean run for comparison. Prints one JSON object: what the attacker sent,
what the plant counted, failsafe, setpoint age, step lateness, the timeout in effect, the plant
process's CPU time per received datagram and the convergence verdict (first vs last 2 s).
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_bridge import codec  # noqa: E402
from mavlink_bridge.cosim import ControllerProcess  # noqa: E402
from mavlink_bridge.link import Link, LinkConfig  # noqa: E402
from mavlink_bridge.plant_node import PlantNode, PlantNodeConfig  # noqa: E402
from mavlink_bridge.transport import UdpTransport  # noqa: E402
from run_core.results import convergence_verdict, read_trajectory  # noqa: E402
from run_core.scenario import load_scenario  # noqa: E402
from tests.mavlink_bridge import attacker  # noqa: E402

KEY = bytes(range(7, 39))


def payloads(kind: str) -> list[bytes]:
    if kind == "junk":
        junk, strangers = attacker.junk(600), attacker.stranger_frames()
        return [p for pair in zip(junk, strangers * 2) for p in pair]
    if kind == "unsigned":
        out = []
        for s in range(0, 400 * 2000, 2000):
            out += attacker.frames((1, 191), attacker.setpoint(s) if s % 4000 else codec.heartbeat("controller"))
        return out
    raise ValueError(kind)


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run(kind: str, rate: float, seconds: float, start: float, duration: float, factory: str,
        out: Path) -> dict:
    scenario = load_scenario("hil", duration_s=duration)
    key = KEY if kind == "unsigned" else None
    ours = UdpTransport("127.0.0.1", 0, listen=True)
    port = ours.address[1]
    peer = ControllerProcess(f"udpout:127.0.0.1:{port}", scenario, "torque", key, out / "controller.log", factory)
    result: dict = {}
    cpu: dict = {}
    proc = None
    if kind != "none":
        pfile = out / "payloads.pkl"
        pfile.write_bytes(pickle.dumps(payloads(kind)))

    def progress(t, _err):
        nonlocal proc
        if kind != "none" and proc is None and t >= start:
            cpu["t0"] = cpu_s()
            proc = subprocess.Popen([sys.executable, "-m", "tests.mavlink_bridge.attacker", str(pfile), str(port),
                                     str(rate), str(seconds)], stdout=subprocess.PIPE, text=True,
                                    env={**os.environ, "PYTHONPATH": str(ROOT)})
            threading.Thread(target=lambda: result.update(json.loads(proc.communicate()[0])), daemon=True).start()
        if proc is not None and "t1" not in cpu and t >= start + seconds + 0.5:
            cpu["t1"] = cpu_s()
    try:
        with Link(ours, LinkConfig(1, 1, key, tlog=out / "link.tlog")) as link:
            node = PlantNode(link, PlantNodeConfig(mode="realtime"))
            node.extra_at_end = lambda: peer.stop(5.0)
            base_cpu = cpu_s()
            s = node.run(scenario, out, progress, plots=False)
    finally:
        peer.stop(0.0)
        if proc is not None:
            proc.wait(30)
    tr = read_trajectory(out / "trajectory.csv")
    t, e = tr["t"], tr["image_error_px"]
    first, last = float(np.nanmax(e[t <= 2.0])), float(np.nanmax(e[t >= t[-1] - 2.0]))
    rej = s["rejections"]
    got = sum(rej.values()) + s["foreign_heartbeats"]
    res = {"kind": kind, "rate_asked": rate, "attacker": result, "plant_counted": got,
           "datagrams_received": ours.datagrams_received, "rejections": rej,
           "foreign_heartbeats": s["foreign_heartbeats"], "reason": s["reason"], "failsafe": s["failsafe"],
           "peer_changes": s.get("peer_changes"), "controller_exit_code": s.get("controller_exit_code"),
           "setpoint_age_ms": s.get("setpoint_age_ms"), "lateness_us": s["realtime"]["lateness_us"],
           "achieved_rate_hz": s["realtime"]["achieved_rate_hz"], "setpoint_timeout": s.get("setpoint_timeout"),
           "convergence": {"first_2s_max_px": first, "last_2s_max_px": last,
                           "verdict": convergence_verdict(first, last, s["diverged"])},
           "plant_cpu_s": cpu_s() - base_cpu, "sim_time_s": s["sim_time_s"]}
    if "t1" in cpu and got:
        flood_cpu = cpu["t1"] - cpu["t0"]
        res["plant_cpu_during_flood_s"] = flood_cpu
        res["plant_cpu_per_flood_s"] = flood_cpu / (seconds + 0.5)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", default="junk", choices=("junk", "unsigned", "none"))
    p.add_argument("--rate", type=float, default=20000.0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--start", type=float, default=1.0)
    p.add_argument("--duration", type=float, default=7.0)
    p.add_argument("--factory", default="controller:make_controller")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(run(args.kind, args.rate, args.seconds, args.start, args.duration, args.factory,
                             Path(d)), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
