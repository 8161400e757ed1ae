"""Campaign throughput: runs per minute on a Dask LocalCluster with 1 and 2 workers, one session.

    python benchmarks/bench_campaign.py [--runs 24] [--duration 10] [--repeat 1] [--json FILE]

Each configuration runs the same ``--runs`` co-simulations (paper scenario, uniformly-low 30 %
estimate, x0 sampled in [12.5, 13.5] m so that every run goes the full ``--duration`` simulated
seconds). 24 runs (12 per worker with 2) by default: with 8, each worker's 4 runs of ~0.4 s
left the cluster's start of the steady window, the first run's kernel load and a single host
stall a large share of a 2-3 s window (1.42-1.82x for the same code minutes apart, 2026-12-17);
a long campaign's steady rate is what the figure claims. Reported per configuration:

* steady: runs / minute from the moment the cluster is up and the FMU shipped to the last
  result (what a long campaign sees);
* end-to-end: including LocalCluster start-up and shutdown (what a tiny campaign sees);
* CPU share (task CPU time / task wall time: below 1 when other processes take the core) and
  utilisation (time the workers spent inside tasks / workers x steady time: the scheduling
  overhead), hence the speed-up the scheduling would give on otherwise idle cores.

Configurations alternate (1, 2, 1, 2, ... with ``--repeat``) so that a change of background
load hits both. The speed-up printed is steady(2) / steady(1), medians over repeats. The load
average is printed too: on a shared machine, other processes steal the second core.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from campaign.runner import dask_results, fmu_bytes_of  # noqa: E402
from campaign.spec import build_campaign  # noqa: E402


def spec_for(runs: int, duration: float):
    return build_campaign({
        "name": "bench", "scenario": "paper", "seed": 1, "runs": runs,
        "base": {"run.duration_s": duration},
        "params": {"plant.x0": {"dist": "uniform", "low": 12.5, "high": 13.5}}})


def measure(workers: int, runs: int, duration: float) -> dict:
    spec = spec_for(runs, duration)
    tasks = spec.tasks()
    _, data = fmu_bytes_of(None)
    marks: dict[str, float] = {}
    t0 = time.perf_counter()
    recs = []
    for _, rec in dask_results(tasks, data, workers=workers, retries=0,
                               info=lambda msg: marks.setdefault("up", time.perf_counter())):
        recs.append(rec)
        marks["last"] = time.perf_counter()
    t_end = time.perf_counter()
    bad = [r for r in recs if r["status"] != "ok"]
    if bad or len(recs) != runs:
        raise RuntimeError(f"benchmark runs failed: {bad[:1]}")
    steady = marks["last"] - marks["up"]
    return {"workers": workers, "runs": runs, "duration_s": duration,
            "steady_s": steady, "steady_runs_per_min": 60.0 * runs / steady,
            "end_to_end_s": t_end - t0, "end_to_end_runs_per_min": 60.0 * runs / (t_end - t0),
            "mean_task_wall_s": statistics.mean(r["task_wall_s"] for r in recs),
            "mean_task_cpu_s": statistics.mean(r["task_cpu_s"] for r in recs),
            "distinct_workers": len({r["worker"] for r in recs}),
            # fraction of the workers' time spent inside tasks (1 = no scheduling gaps)
            "utilisation": sum(r["task_wall_s"] for r in recs) / (workers * steady)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=24, help="runs per configuration (default 24)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run (default 10)")
    p.add_argument("--repeat", type=int, default=1, help="alternating repeats of (1, 2) workers (default 1)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    a = p.parse_args(argv)
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} before; "
          f"{a.runs} runs x {a.duration:g} s simulated per configuration", flush=True)
    rows = []
    for rep in range(a.repeat):
        for w in (1, 2):
            r = measure(w, a.runs, a.duration)
            rows.append(r)
            print(f"  {w} worker(s): {r['steady_runs_per_min']:6.1f} runs/min steady "
                  f"({r['steady_s']:.1f} s), {r['end_to_end_runs_per_min']:6.1f} runs/min end-to-end "
                  f"({r['end_to_end_s']:.1f} s), {r['mean_task_wall_s']:.2f} s wall / "
                  f"{r['mean_task_cpu_s']:.2f} s CPU per run, "
                  f"{r['distinct_workers']} worker(s) used, utilisation {r['utilisation']:.2f}", flush=True)
    med = {w: statistics.median(r["steady_runs_per_min"] for r in rows if r["workers"] == w) for w in (1, 2)}
    e2e = {w: statistics.median(r["end_to_end_runs_per_min"] for r in rows if r["workers"] == w) for w in (1, 2)}
    ratio, ratio_e2e = med[2] / med[1], e2e[2] / e2e[1]
    cpu_share = {w: statistics.median(r["mean_task_cpu_s"] / r["mean_task_wall_s"] for r in rows if r["workers"] == w)
                 for w in (1, 2)}
    print(f"CPU share of a worker while it runs a task: {cpu_share[1]:.2f} (1 worker), {cpu_share[2]:.2f} (2 workers); "
          f"below 1 = the core was taken by other processes")
    util = {w: statistics.median(r["utilisation"] for r in rows if r["workers"] == w) for w in (1, 2)}
    print(f"speed-up the scheduling allows on free cores: 2 x {util[2]:.2f} / {util[1]:.2f} = "
          f"{2 * util[2] / util[1]:.2f}x")
    print(f"load average {os.getloadavg()[0]:.2f} after")
    print(f"speed-up 2 vs 1 workers: {ratio:.2f}x steady, {ratio_e2e:.2f}x end-to-end (target >= 1.7x steady)")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "speedup_steady": ratio, "speedup_end_to_end": ratio_e2e,
                                            "cpu_share": cpu_share, "utilisation": util,
                                            "loadavg_after": os.getloadavg()}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
