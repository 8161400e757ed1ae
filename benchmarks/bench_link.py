"""Wall time of one scenario (default: the 60 s paper run): lockstep over UDP with the controller
in its own process vs. the direct transport, in the same invocation; median message round trip;
and the difference between the two trajectories (the float32 quantisation of MAVLink fields).

    python benchmarks/bench_link.py [--duration 60] [--transports direct,udp] [--repeat 1] [--out DIR]

Prints one JSON object. ``ratio_<t>`` = wall(t) / wall(direct) of the loop (after start-up);
``realtime_factor_<t>`` = simulated time / wall time; ``cpu_<t>_s`` = CPU time of this process
and its children during the run (start-up and plots included): on a loaded machine the wall time
of a lockstep run also holds the waits for a free CPU, the CPU time does not.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_bridge.cosim import run_cosim  # noqa: E402
from run_core.scenario import load_scenario  # noqa: E402

STATE = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v")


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
    args = p.parse_args(argv)
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_link_"))
    result: dict = {"scenario": scenario.name, "sim_time_s": scenario.duration_s, "period_s": scenario.period_s,
                    "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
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
            result[f"round_trip_{transport}_us"] = {k: round(v, 1) for k, v in s["round_trip_us"].items()}
        if direct is not None and transport != "direct":
            result[f"ratio_{transport}"] = round(_loop_time(s) / _loop_time(direct), 2)
            a = np.genfromtxt(Path(direct["dir"]) / "trajectory.csv", delimiter=",", names=True)
            b = np.genfromtxt(Path(s["dir"]) / "trajectory.csv", delimiter=",", names=True)
            n = min(len(a), len(b))
            result[f"max_abs_diff_vs_direct_{transport}"] = {
                c: float(np.max(np.abs(a[c][:n] - b[c][:n]))) for c in STATE}
    result["load_avg_1min_after"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
