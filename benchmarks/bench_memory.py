"""Memory of a long run: resident set size (and optionally Python's traced allocations) sampled
once per simulated second of a lockstep run over the memory transport with the hover controller
(``mavlink_bridge.onboard:hover_controller``), no trajectory.csv, no figures.

    python benchmarks/bench_memory.py [--steps 1000000] [--scenario hil] [--tracemalloc]

Prints one JSON object: samples (step, RSS bytes[, traced bytes]), the growth from the first
sample after warm-up (10 % of the run) to the end, and the least-squares slope in bytes per step
over the same span. ``--tracemalloc`` counts Python allocations exactly but slows the run 2-3x.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_bridge.cosim import run_cosim  # noqa: E402
from run_core.scenario import load_scenario  # noqa: E402

HOVER = "mavlink_bridge.onboard:hover_controller"
_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--scenario", default="hil")
    p.add_argument("--transport", default="memory")
    p.add_argument("--tracemalloc", action="store_true")
    args = p.parse_args(argv)
    sc = load_scenario(args.scenario)
    sc = load_scenario(args.scenario, duration_s=args.steps * sc.period_s)
    samples: list[tuple] = []

    def progress(t, _err):
        k = round(t / sc.period_s)
        row = (k, rss_bytes())
        if args.tracemalloc:
            row += (tracemalloc.get_traced_memory()[0],)
        samples.append(row)

    if args.tracemalloc:
        tracemalloc.start()
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        s = run_cosim(sc, out, transport=args.transport, controller_factory=HOVER, progress=progress,
                      plots=False, trajectory=False)
    wall = time.perf_counter() - wall0
    a = np.array(samples, dtype=float)
    warm = a[a[:, 0] >= 0.1 * a[-1, 0]]
    res = {"steps": s["steps"], "reason": s["reason"], "wall_s": round(wall, 1),
           "rss_start_mb": a[0, 1] / 1e6, "rss_after_warmup_mb": warm[0, 1] / 1e6, "rss_end_mb": a[-1, 1] / 1e6,
           "rss_growth_after_warmup_mb": (warm[-1, 1] - warm[0, 1]) / 1e6,
           "rss_slope_bytes_per_step": float(np.polyfit(warm[:, 0], warm[:, 1], 1)[0]) if len(warm) > 2 else None}
    if args.tracemalloc:
        res.update({"traced_after_warmup_mb": warm[0, 2] / 1e6, "traced_end_mb": a[-1, 2] / 1e6,
                    "traced_slope_bytes_per_step": float(np.polyfit(warm[:, 0], warm[:, 2], 1)[0])
                    if len(warm) > 2 else None})
    res["samples"] = [list(map(int, r)) for r in a[:: max(1, len(a) // 50)]]
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
