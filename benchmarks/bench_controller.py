"""Controller step cost: median / p99 (microseconds) per variant, in the paper's 60 s closed loop.

    python benchmarks/bench_controller.py [--variants paper,robust] [--duration 60]
                                          [--baseline-steps 1500] [--json]

Each variant flies the paper scenario (Sec. IV, 2 ms control period, ZOH) around the plant FMU
(fmu_plant.Plant, built on first use into the FMU cache); only ``controller.step`` is timed
(time.perf_counter = wall clock, and time.thread_time = CPU time of this thread, which excludes
preemption by other processes on a shared machine), and the loop's real-time factor too.

In the same run, as baselines: the same functions interpreted (NUMBA_DISABLE_JIT=1, in a child
process, the first ``--baseline-steps`` steps) -> ``speedup_vs_interpreted``; and the compile
costs (controller.jit): a child with an empty numba cache (cold: compile every kernel) and a
second child on that cache (cached: load the machine code), each timed from interpreter start
to the first command of every variant.
Targets: issue 3, p99 < 200 us (10 % of the period); issue 17, p99 <= 30 us, median <= 8 us.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from controller import ControllerConfig, make_controller
from controller import scenario_camera as sc
from run_core.direct import measurement_from_outputs
from run_core.scenario import camera_from_params


def bench(variant: str, duration: float = 60.0, h: float = 0.002, fmu: str | None = None,
          estimate: str = "uniform_low") -> dict:
    """Fly ``variant`` for ``duration`` s; returns step-cost statistics (us) and the RTF."""
    import fmu_plant
    fmu = fmu or str(fmu_plant.ensure_fmu())
    cam = camera_from_params()
    cfg = ControllerConfig(variant=variant, theta0=sc.initial_theta(cam, estimate),
                           true_camera=cam if variant == "ibvs-calibrated" else None)
    ctrl = make_controller(cfg)
    n = int(round(duration / h))
    cost = np.empty(n)
    cpu = np.empty(n)
    t_wall = time.perf_counter()
    k_done = n
    with fmu_plant.Plant(fmu) as p:
        for k in range(n):
            m = measurement_from_outputs(p.outputs(), k * h)
            if m.pixel is None:
                k_done = k
                break
            c0 = time.thread_time()
            t0 = time.perf_counter()
            c = ctrl.step(k * h, m)
            cost[k] = time.perf_counter() - t0
            cpu[k] = time.thread_time() - c0
            if not (math.isfinite(c.u) and np.all(np.isfinite(c.tau))):
                k_done = k + 1
                break
            p.set_inputs(c.u, *c.tau)
            p.do_step(h)
    wall = time.perf_counter() - t_wall
    us = cost[:k_done] * 1e6
    cus = cpu[:k_done] * 1e6
    return dict(variant=variant, steps=int(k_done), median_us=float(np.median(us)),
                p99_us=float(np.percentile(us, 99)), p999_us=float(np.percentile(us, 99.9)),
                max_us=float(us.max()), cpu_median_us=float(np.median(cus)),
                cpu_p99_us=float(np.percentile(cus, 99)), sim_time_s=k_done * h,
                wall_time_s=wall, real_time_factor=k_done * h / wall,
                load_avg_1min=os.getloadavg()[0])


_REPO = Path(__file__).resolve().parents[1]


def _child(code: str, env: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1800,
                       env={**os.environ, "PYTHONPATH": str(_REPO), **env})
    if p.returncode:
        raise RuntimeError(p.stderr)
    return json.loads(p.stdout.splitlines()[-1])


def interpreted(variant: str, steps: int) -> dict:
    """``bench`` of the first ``steps`` steps with the controller interpreted (NUMBA_DISABLE_JIT=1)."""
    code = ("import json, sys; sys.path.insert(0, %r); from bench_controller import bench; "
            "print(json.dumps(bench(%r, %r)))" % (str(_REPO / "benchmarks"), variant, steps * 0.002))
    return _child(code, {"NUMBA_DISABLE_JIT": "1"})


def compile_costs(variants) -> dict:
    """Seconds from interpreter start to the first command of every variant: cold, then cached."""
    code = ("import time; t0 = time.perf_counter(); import json, numpy as np\n"
            "from controller import ControllerConfig, make_controller\n"
            "from controller import scenario_camera as sc\n"
            "from controller.types import Measurement\n"
            "from run_core.scenario import camera_from_params\n"
            "cam = camera_from_params(); m = Measurement(0.0, np.array([13.0, -55.0, -55.0]), "
            "np.zeros(3), np.zeros(3), np.zeros(3), np.array([500.0, 300.0]))\n"
            f"for v in {list(variants)!r}:\n"
            "    make_controller(ControllerConfig(variant=v, theta0=sc.initial_theta(cam, 'uniform_low'),"
            " true_camera=cam if v == 'ibvs-calibrated' else None)).step(0.0, m)\n"
            "print(json.dumps({'s': time.perf_counter() - t0}))\n")
    with tempfile.TemporaryDirectory() as cache:
        cold = _child(code, {"NUMBA_CACHE_DIR": cache})["s"]
        cached = _child(code, {"NUMBA_CACHE_DIR": cache})["s"]
    return {"cold_s": cold, "cached_s": cached}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="paper,paper-noadapt,ibvs-calibrated,robust")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--baseline-steps", type=int, default=1500,
                    help="steps of the interpreted baseline per variant (0 = skip it)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    variants = a.variants.split(",")
    costs = compile_costs(variants)
    rows = [bench(v, a.duration) for v in variants]
    for r in rows:
        if a.baseline_steps:
            b = interpreted(r["variant"], a.baseline_steps)
            r["interpreted_median_us"] = b["median_us"]
            r["speedup_vs_interpreted"] = b["median_us"] / r["median_us"]
    if a.json:
        print(json.dumps({"compile": costs, "variants": rows}, indent=2))
        return
    print(f"compile (interpreter start -> first command of {len(variants)} variants): "
          f"cold {costs['cold_s']:.1f} s, cached {costs['cached_s']:.2f} s")
    print(f"{'variant':16s} {'steps':>6s} {'wall med':>9s} {'wall p99':>9s} {'cpu med':>8s} "
          f"{'cpu p99':>8s} {'interp':>8s} {'x':>5s} {'RTF':>6s} {'load':>5s}   (us per step)")
    for r in rows:
        print(f"{r['variant']:16s} {r['steps']:6d} {r['median_us']:9.1f} {r['p99_us']:9.1f} "
              f"{r['cpu_median_us']:8.1f} {r['cpu_p99_us']:8.1f} "
              f"{r.get('interpreted_median_us', math.nan):8.1f} {r.get('speedup_vs_interpreted', math.nan):5.1f} "
              f"{r['real_time_factor']:6.1f} {r['load_avg_1min']:5.2f}")


if __name__ == "__main__":
    main()
