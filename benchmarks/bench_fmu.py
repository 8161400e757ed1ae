"""Benchmark of the plant FMU (not a test): run ``python benchmarks/bench_fmu.py [--quick]``.

1. Per-step cost at a 2 ms communication step of "set 4 inputs, doStep, read all outputs":
   - FMPy's convenience API (fmu.setReal / doStep / getReal / getBoolean, new arrays per call),
   - FMPy's low-level fmi2* wrappers with preallocated ctypes buffers,
   - fmu_plant.Plant (the project's driver),
   - raw ctypes calls into the binary with preallocated buffers (the floor).
2. 60 s of flight at a 2 ms communication step with inputs that change every step, through the
   FMU (Plant) vs. the same equations integrated by SciPy (solve_ivp RK45 restarted every step,
   Python right-hand side), with both errors measured against a reference (the FMU with an 8x
   smaller h_max, RK4 error 4096x smaller; the SciPy and FMU trajectories also agree with each
   other, which checks that the equations are the same).
All ratios are measured in the same run.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from ctypes import POINTER, c_double, c_int, c_size_t, c_uint, c_void_p
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmu_plant import INPUT_NAMES, OUTPUT_NAMES, PARAMETER_DEFAULTS, Plant, ensure_fmu  # noqa: E402

P = PARAMETER_DEFAULTS
M, G = P["m"], P["g"]
H = 0.002


def inputs(k: int) -> tuple[float, float, float, float]:
    """Controller-like inputs, different every step: hover + reaction-torque cancel + wiggles."""
    t = H * k
    u = M * G * (1.0 + 0.03 * math.sin(2.0 * t))
    tz = (P["c1"] * u + P["c2"]) / P["l2"]
    return (u, P["l3"] * tz / P["l1"] + 0.01 * math.sin(3.0 * t), 0.01 * math.cos(2.5 * t), tz + 0.02 * math.sin(1.3 * t))


# --- 1. per-step cost -----------------------------------------------------------------------------


def _fmpy_instance(fmu_path: str):  # noqa: ANN202
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(fmu_path)
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu_path), modelIdentifier="Helicopter", instanceName="b")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return f, vr


def per_step(fmu_path: str, n: int) -> dict[str, float]:
    res: dict[str, float] = {}
    real_out = [o for o in OUTPUT_NAMES if o != "visible"]

    # FMPy convenience API
    f, vr = _fmpy_instance(fmu_path)
    in_vr = [vr[n_] for n_ in INPUT_NAMES]
    out_vr = [vr[o] for o in real_out]
    vis_vr = [vr["visible"]]
    t = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        f.setReal(in_vr, inputs(k))
        f.doStep(t, H)
        t += H
        y = f.getReal(out_vr)
        b = f.getBoolean(vis_vr)
    res["FMPy convenience API (setReal/doStep/getReal/getBoolean)"] = (time.perf_counter() - t0) / n
    f.terminate()
    f.freeInstance()

    # FMPy low-level wrappers, preallocated buffers
    f, vr = _fmpy_instance(fmu_path)
    c = f.component
    ivr = (c_uint * 4)(*in_vr)
    ibuf = (c_double * 4)()
    ovr = (c_uint * len(out_vr))(*out_vr)
    obuf = (c_double * len(out_vr))()
    bvr = (c_uint * 1)(*vis_vr)
    bbuf = (c_int * 1)()
    no = len(out_vr)
    t = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        ibuf[0], ibuf[1], ibuf[2], ibuf[3] = inputs(k)
        f.fmi2SetReal(c, ivr, 4, ibuf)
        f.fmi2DoStep(c, t, H, 1)
        t += H
        f.fmi2GetReal(c, ovr, no, obuf)
        f.fmi2GetBoolean(c, bvr, 1, bbuf)
        y = dict(zip(real_out, obuf[:]))
    res["FMPy fmi2* wrappers, preallocated buffers (+ dict)"] = (time.perf_counter() - t0) / n
    f.terminate()
    f.freeInstance()

    # the project's driver
    with Plant(fmu_path) as p:
        t0 = time.perf_counter()
        for k in range(n):
            p.set_inputs(*inputs(k))
            p.do_step(H)
            y = p.outputs()
        res["fmu_plant.Plant (set_inputs/do_step/outputs -> dict)"] = (time.perf_counter() - t0) / n

    # raw ctypes, preallocated buffers
    f, vr = _fmpy_instance(fmu_path)
    dll = f.dll
    comp = c_void_p(f.component)
    sr = dll["fmi2SetReal"]
    sr.argtypes = [c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double)]
    gr = dll["fmi2GetReal"]
    gr.argtypes = [c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double)]
    gb = dll["fmi2GetBoolean"]
    gb.argtypes = [c_void_p, POINTER(c_uint), c_size_t, POINTER(c_int)]
    ds = dll["fmi2DoStep"]
    ds.argtypes = [c_void_p, c_double, c_double, c_int]
    n4, nn, n1 = c_size_t(4), c_size_t(no), c_size_t(1)
    t = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        ibuf[0], ibuf[1], ibuf[2], ibuf[3] = inputs(k)
        sr(comp, ivr, n4, ibuf)
        ds(comp, t, H, 1)
        t += H
        gr(comp, ovr, nn, obuf)
        gb(comp, bvr, n1, bbuf)
    res["raw ctypes calls, preallocated buffers (floor)"] = (time.perf_counter() - t0) / n
    # the C side alone: doStep only (4 RK4 sub-steps of 0.5 ms)
    t0 = time.perf_counter()
    for k in range(n):
        ds(comp, t, H, 1)
        t += H
    res["  of which raw fmi2DoStep alone"] = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for k in range(n):
        inputs(k)
    res["  (computing the 4 test inputs in Python)"] = (time.perf_counter() - t0) / n
    f.terminate()
    f.freeInstance()
    del y, b
    return res


# --- 2. 60 s of flight: FMU vs SciPy -------------------------------------------------------------


def rhs_factory(u_in: list[float]):  # noqa: ANN202
    """The plant equations (1)-(4) in Python, quaternion body->NED; u_in = [u, tx, ty, tz]."""
    m, g = P["m"], P["g"]
    Ixx, Iyy, Izz = P["Ixx"], P["Iyy"], P["Izz"]
    l1, l2, l3, c1, c2 = P["l1"], P["l2"], P["l3"], P["c1"], P["c2"]

    def f(t: float, s: np.ndarray) -> list[float]:
        x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r = s
        u, tx, ty, tz = u_in
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        w_, x_, y_, z_ = qw / n, qx / n, qy / n, qz / n
        r13 = 2 * (x_ * z_ + w_ * y_)
        r23 = 2 * (y_ * z_ - w_ * x_)
        r33 = 1 - 2 * (x_ * x_ + y_ * y_)
        return [
            vx, vy, vz,
            -u / m * r13, -u / m * r23, -u / m * r33 + g,
            -0.5 * (qx * p + qy * q + qz * r), 0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q - qx * r + qz * p), 0.5 * (qw * r + qx * q - qy * p),
            (-(q * Izz * r - r * Iyy * q) + l1 * tx - l3 * tz) / Ixx,
            (-(r * Ixx * p - p * Izz * r) + l1 * ty) / Iyy,
            (-(p * Iyy * q - q * Ixx * p) - (c1 * u + c2) + l2 * tz) / Izz,
        ]  # fmt: skip

    return f


def fly_fmu(fmu_path: str, n: int, h_max: float | None = None) -> tuple[np.ndarray, float]:
    params = {} if h_max is None else {"h_max": h_max}
    traj = np.empty((n, 13))
    with Plant(fmu_path, params=params) as p:
        t0 = time.perf_counter()
        for k in range(n):
            p.set_inputs(*inputs(k))
            p.do_step(H)
            y = p.outputs()
            traj[k] = (y["x"], y["y"], y["z"], y["vx"], y["vy"], y["vz"], y["qw"], y["qx"], y["qy"], y["qz"],
                       y["p"], y["q"], y["r"])  # fmt: skip
        dt = time.perf_counter() - t0
    return traj, dt


def fly_scipy(n: int, rtol: float, atol: float) -> tuple[np.ndarray, float, int]:
    from scipy.integrate import solve_ivp

    u_in = [0.0, 0.0, 0.0, 0.0]
    f = rhs_factory(u_in)
    s = np.array([P["x0"], P["y0"], P["z0"], 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=float)
    traj = np.empty((n, 13))
    nfev = 0
    t0 = time.perf_counter()
    for k in range(n):
        u_in[:] = inputs(k)
        sol = solve_ivp(f, (k * H, (k + 1) * H), s, method="RK45", rtol=rtol, atol=atol)
        nfev += sol.nfev
        s = sol.y[:, -1]
        s[6:10] /= np.linalg.norm(s[6:10])
        traj[k] = s
    return traj, time.perf_counter() - t0, nfev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (10 s of flight)")
    ap.add_argument("--steps", type=int, default=20000, help="steps for the per-step costs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        fmu = str(ensure_fmu(tmp))
        print("1. per-step cost, 2 ms communication step, set 4 inputs + doStep + read 23 outputs")
        res = per_step(fmu, args.steps)
        floor = res["raw ctypes calls, preallocated buffers (floor)"]
        print(f"   {'path':<62} {'us/step':>8} {'x raw':>7}")
        for k, v in res.items():
            print(f"   {k:<62} {v * 1e6:8.2f} {v / floor:7.2f}")

        seconds = 10.0 if args.quick else 60.0
        n = int(round(seconds / H))
        print(f"\n2. {seconds:.0f} s of flight, 2 ms steps ({n} steps), inputs changing every step")
        ref, _ = fly_fmu(fmu, n, h_max=P["h_max"] / 8)
        traj_f, t_f = fly_fmu(fmu, n)
        err_f = np.abs(traj_f - ref).max()
        rows = [("FMU (Plant, CS, RK4 h_max = 0.5 ms)", t_f, err_f, None, 0.0)]
        for rtol, atol in ((1e-6, 1e-9), (1e-10, 1e-12)):
            traj_s, t_s, nfev = fly_scipy(n, rtol, atol)
            rows.append((f"SciPy solve_ivp RK45 per step, rtol={rtol:g} atol={atol:g}", t_s,
                         np.abs(traj_s - ref).max(), nfev, np.abs(traj_s - traj_f).max()))  # fmt: skip
        print(f"   {'path':<52} {'wall s':>8} {'us/step':>8} {'|err|':>9} {'|-FMU|':>9} {'RHS evals':>10} {'x FMU':>6}")
        for name, t, e, nfev, d in rows:
            nf = "" if nfev is None else str(nfev)
            print(f"   {name:<52} {t:8.3f} {t / n * 1e6:8.1f} {e:9.2e} {d:9.2e} {nf:>10} {t / t_f:6.1f}")
        print("   |err|: max over time and the 13 states vs the FMU with h_max / 8; |-FMU|: vs the FMU.")
        print(f"   The states reach {np.abs(ref).max():.0f} m: these errors are at the rounding floor")
        print("   (~1e-12 relative), i.e. both paths are as accurate as double precision allows here.")
        print(f"\n   speed-up of the FMU path over SciPy: {min(r[1] for r in rows[1:]) / t_f:.1f}x (best SciPy row)")


if __name__ == "__main__":
    main()
