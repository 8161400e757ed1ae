"""Wall time of one scenario (default: the 60 s paper run): lockstep over UDP with the controller
in its own process vs. the direct transport, in the same invocation; the message round trip
against the floor of the machine; and the difference between the two trajectories (the float32
quantisation of MAVLink fields).

    python benchmarks/bench_link.py [--duration 60] [--transports direct,udp] [--repeat 1] [--out DIR]

Prints one JSON object. ``ratio_<t>`` = wall(t) / wall(direct) of the loop (after start-up);
``realtime_factor_<t>`` = simulated time / wall time; ``cpu_<t>_s`` = CPU time of this process
and its children during the run (start-up and plots included): on a loaded machine the wall time
of a lockstep run also holds the waits for a free CPU, the CPU time does not.

The floor, measured first in the same invocation: the round trip of a raw two-process UDP
ping-pong in Python (a child process of this script echoing, for each datagram of the size of a
lockstep state datagram, a reply of the size of the setpoint datagram, both packed and unpacked
with ``struct``; median and p99 over ``--pingpong`` round trips), twice: ``pingpong_udp_spin_us``
with both ends busy-waiting on a non-blocking ``recv`` (the wait the lockstep loop uses: its
fair floor) and ``pingpong_udp_us`` with both ends blocking in ``recv`` (a wake-up per datagram:
on a VM several times the spinning one). ``pingpong_udp_spin_after_us``: the spinning one again
after the runs; a host that changed speed during the runs shows here.
``controller_step_<t>_us``: the controller library's calls per step as the controller process
measured them (summary.json ``controller_timing.step_us``); ``overhead_<t>_us`` = median round
trip - that median: what the link costs per step; ``overhead_ratio_<t>`` = overhead / spinning
ping-pong median (``overhead_ratio_blocking_<t>``: / the blocking one, the figure this script
printed as ``overhead_ratio`` before 2026-12-17 15:50 UTC). ``step_<t>_us`` = loop wall time /
steps (the mean step, host stalls included); ``step_in_pingpongs_<t>`` = that / spinning
ping-pong median: the step in units of the machine's own floor, comparable across hosts whose
syscalls cost differently.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.types import Command  # noqa: E402
from mavlink_bridge import codec  # noqa: E402
from mavlink_bridge.cosim import run_cosim  # noqa: E402
from run_core.scenario import load_scenario  # noqa: E402

STATE = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v")


def _datagram_sizes() -> tuple[int, int]:
    """Bytes of one lockstep state datagram and of one setpoint + diagnostics datagram (unsigned)."""
    m = codec.mav.MAVLink(None, 1, 1)
    out = {n: 0.123 for n in STATE} | {"visible": 1.0}
    state = sum(len(w.pack(m, v)) for w, v in codec.state_fields(out, 1.234))
    cmd = Command(45.0, (0.1, -0.2, 0.03), (0.0, 0.0, 0.0))
    reply = [codec.setpoint_fields(cmd, 1_234_000, "torque", codec.SetpointLimits(), (1, 1)),
             codec.diagnostics_fields((1.0, 2.0, 3.0, 4.0), 1_234_000)]
    return state, sum(len(w.pack(m, v)) for w, v in reply)


def _floats(size: int) -> struct.Struct:
    return struct.Struct(f"<{size // 4}f{size % 4}x")


def _receiver(sock: socket.socket, spin: bool):
    """``recv()`` of one datagram of ``sock``: blocking, or (``spin``) retrying a non-blocking
    ``recv`` until it comes (busy wait); sets the socket's blocking mode accordingly."""
    sock.setblocking(not spin)
    if not spin:
        return lambda: sock.recv(2048)

    def recv_spinning() -> bytes:
        while True:
            try:
                return sock.recv(2048)
            except BlockingIOError:
                pass
    return recv_spinning


def _echo(port: int, size: int, reply_size: int, spin: int) -> None:
    """The ping-pong child: unpack each datagram, answer with a packed reply, until a 1-byte one;
    ``spin``: busy-wait for each datagram instead of blocking."""
    rx, tx = _floats(size), _floats(reply_size)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    values = (0.5,) * (reply_size // 4)
    sock.send(b"ready")
    recv = _receiver(sock, bool(spin))
    while len(data := recv()) > 1:
        rx.unpack(data)
        sock.send(tx.pack(*values))


def pingpong(n: int, spin: bool = False) -> dict:
    """Round trips of the raw two-process UDP ping-pong (module docstring), us; ``spin``: both
    ends busy-wait for the other's datagram."""
    size, reply_size = _datagram_sizes()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    child = subprocess.Popen([sys.executable, __file__, "--echo", "%d,%d,%d,%d" % (
        sock.getsockname()[1], size, reply_size, int(spin))])
    try:
        sock.settimeout(30.0)
        _, peer = sock.recvfrom(16)
        sock.connect(peer)
        recv = _receiver(sock, spin)
        tx, rx = _floats(size), _floats(reply_size)
        values = (0.25,) * (size // 4)
        rtt = []
        for _ in range(n + n // 10):                 # the first tenth warms up and is dropped
            t0 = time.perf_counter()
            sock.send(tx.pack(*values))
            rx.unpack(recv())
            rtt.append((time.perf_counter() - t0) * 1e6)
        sock.setblocking(True)
        sock.send(b"x")
        rtt = np.sort(rtt[n // 10:])
    finally:
        child.wait(10)
        sock.close()
    return {"median": round(float(np.median(rtt)), 1), "p99": round(float(np.percentile(rtt, 99)), 1),
            "n": n, "state_bytes": size, "reply_bytes": reply_size}


def _loop_time(summary: dict) -> float:
    return summary.get("loop_wall_time_s") or summary["wall_time_s"]


def _cpu_s() -> float:
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper")
    p.add_argument("--duration", type=float, default=None, help="s of simulated time (default: the scenario's)")
    p.add_argument("--transports", default="direct,udp", help="comma list of direct, udp, serial, memory")
    p.add_argument("--repeat", type=int, default=1, help="runs per transport; the fastest counts")
    p.add_argument("--out", help="keep the run folders here")
    p.add_argument("--pingpong", type=int, default=20000, help="round trips of the raw UDP floor")
    p.add_argument("--echo", help=argparse.SUPPRESS)       # PORT,SIZE,REPLY_SIZE,SPIN: the ping-pong child
    args = p.parse_args(argv)
    if args.echo:
        _echo(*map(int, args.echo.split(",")))
        return 0
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_link_"))
    result: dict = {"scenario": scenario.name, "sim_time_s": scenario.duration_s, "period_s": scenario.period_s,
                    "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    result["pingpong_udp_us"] = pingpong(args.pingpong)
    floor = result["pingpong_udp_spin_us"] = pingpong(args.pingpong, spin=True)
    best: dict[str, dict] = {}
    for transport in args.transports.split(","):
        for i in range(args.repeat):
            cpu0 = _cpu_s()
            s = run_cosim(scenario, root / f"{transport}{i}", transport=transport)
            s["cpu_s"] = _cpu_s() - cpu0
            if transport not in best or _loop_time(s) < _loop_time(best[transport]):
                best[transport] = {**s, "dir": str(root / f"{transport}{i}")}
    direct = best.get("direct")
    for transport, s in best.items():
        result[f"wall_{transport}_s"] = round(_loop_time(s), 3)
        result[f"realtime_factor_{transport}"] = round(scenario.duration_s / _loop_time(s), 1)
        result[f"cpu_{transport}_s"] = round(s["cpu_s"], 3)
        result[f"final_image_error_{transport}_px"] = s["final_image_error_px"]
        result[f"reason_{transport}"] = s["reason"]
        if s.get("round_trip_us"):
            rt = result[f"round_trip_{transport}_us"] = {k: round(v, 1) for k, v in s["round_trip_us"].items()}
            step = ((s.get("controller_timing") or {}).get("step_us")) or None
            if step:
                result[f"controller_step_{transport}_us"] = {k: round(step[k], 1) for k in ("p50", "p99")}
                overhead = rt["median"] - step["p50"]
                result[f"overhead_{transport}_us"] = round(overhead, 1)
                result[f"overhead_ratio_{transport}"] = round(overhead / floor["median"], 1)
                result[f"overhead_ratio_blocking_{transport}"] = round(
                    overhead / result["pingpong_udp_us"]["median"], 1)
            step_us = _loop_time(s) / round(scenario.duration_s / scenario.period_s) * 1e6
            result[f"step_{transport}_us"] = round(step_us, 1)
            result[f"step_in_pingpongs_{transport}"] = round(step_us / floor["median"], 2)
        if direct is not None and transport != "direct":
            result[f"ratio_{transport}"] = round(_loop_time(s) / _loop_time(direct), 2)
            a = np.genfromtxt(Path(direct["dir"]) / "trajectory.csv", delimiter=",", names=True)
            b = np.genfromtxt(Path(s["dir"]) / "trajectory.csv", delimiter=",", names=True)
            n = min(len(a), len(b))
            result[f"max_abs_diff_vs_direct_{transport}"] = {
                c: float(np.max(np.abs(a[c][:n] - b[c][:n]))) for c in STATE}
    result["pingpong_udp_spin_after_us"] = pingpong(args.pingpong, spin=True)
    result["load_avg_1min_after"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
