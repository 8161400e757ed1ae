"""Lockstep co-simulation of the paper scenario: bit-identical across transports and reruns;
the direct transport differs only by the float32 rounding of the MAVLink fields."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from controller import make_controller
from controller.types import Measurement
from fmu_plant import Plant, ensure_fmu
from mavlink_bridge.cosim import run_cosim
from run_core.scenario import load_scenario

DURATION = 2.0
STATE = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r", "img_u", "img_v"]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper", duration_s=DURATION)


@pytest.fixture(scope="module")
def runs(scenario, tmp_path_factory):
    """udp twice, memory, serial: {name: (summary, csv bytes, out dir)}."""
    out = {}
    for name, transport in (("udp", "udp"), ("udp2", "udp"), ("memory", "memory"), ("serial", "serial")):
        d = tmp_path_factory.mktemp(name)
        summary = run_cosim(scenario, d, transport=transport)
        out[name] = (summary, (d / "trajectory.csv").read_bytes(), d)
    return out


def table(path):
    return np.genfromtxt(path, delimiter=",", names=True)


def test_every_run_completes_with_a_clean_link(runs):
    for name, (s, _, d) in runs.items():
        assert s["reason"] == "completed" and not s["diverged"], name
        assert s["steps"] == round(DURATION / 0.002) and s["rejected_messages"] == 0, name
        assert s["controller_exit_code"] == 0 and s["failsafe"] is None, name
        assert s["round_trip_us"]["n"] == s["steps"] + 1
        timing = s["controller_timing"]              # measured in the controller process / thread
        assert timing["step_us"]["n"] == s["steps"] + 1, name
        assert 0 < timing["step_us"]["p50"] <= timing["compute_us"]["p50"], name
        if name.startswith("udp"):               # both ends busy-wait; every step waits at least once
            for bw in (s["busy_wait"], timing["busy_wait"]):
                assert bw["spin_s"] > 0 and bw["caught"] + bw["empty"] + bw["blocked"] >= s["steps"], name
        else:
            assert "busy_wait" not in s and timing["busy_wait"] is None, name
        assert json.loads((d / "summary.json").read_text()) == s
        assert (d / "link.tlog").stat().st_size > 0 and list(d.glob("*.png"))


def test_udp_is_bit_identical_to_memory_serial_and_a_rerun(runs):
    udp = runs["udp"][1]
    assert udp == runs["udp2"][1]
    assert udp == runs["memory"][1]
    assert udp == runs["serial"][1]


def _quantised_direct(scenario):
    """The direct loop with exactly the MAVLink path's roundings (float32 fields, us stamps)."""
    f = lambda v: float(np.float32(v))  # noqa: E731
    ctrl = make_controller(scenario.controller_cfg)
    h, rows = scenario.period_s, []
    with Plant(ensure_fmu(), scenario.plant_params) as plant:
        for k in range(round(scenario.duration_s / h) + 1):
            y = plant.outputs()
            rows.append([y[c] for c in STATE])
            o = {c: f(y[c]) for c in STATE}
            meas = Measurement(round(k * h * 1e6) / 1e6, np.array((o["x"], o["y"], o["z"])),
                               np.array((o["vx"], o["vy"], o["vz"])), np.array((o["phi"], o["theta"], o["psi"])),
                               np.array((o["p"], o["q"], o["r"])),
                               np.array((o["img_u"], o["img_v"])) if y["visible"] > 0.5 else None)
            cmd = ctrl.step(meas.t, meas)
            plant.set_inputs(f(cmd.u), *(f(v) for v in cmd.tau))
            plant.do_step(h)
    return np.array(rows)


def test_direct_differs_only_by_float32_quantisation(scenario, runs, tmp_path):
    link = table(runs["memory"][2] / "trajectory.csv")
    mavlink_states = np.column_stack([link[c] for c in STATE])
    quantised = _quantised_direct(scenario)
    assert np.array_equal(quantised, mavlink_states)          # bit for bit: nothing else differs
    run_cosim(scenario, tmp_path, transport="direct")
    direct = table(tmp_path / "trajectory.csv")
    diff = {c: float(np.max(np.abs(direct[c] - link[c]))) for c in STATE}
    # measured over the first 2 s of the paper run (docs/mavlink.md): position 2e-8 m, pixel 1e-5 px
    assert 0 < diff["x"] < 1e-6 and diff["z"] < 1e-6
    assert diff["img_u"] < 1e-3 and diff["img_v"] < 1e-3
    assert max(diff[c] for c in ("phi", "theta", "psi")) < 1e-6


def test_rate_mode_runs_through_the_onboard_rate_loop(scenario, tmp_path):
    s = run_cosim(scenario, tmp_path, transport="memory", controller_mode="rate")
    assert s["reason"] == "completed" and s["rejected_messages"] == 0
    assert s["controller_mode"] == "rate"
    t = table(tmp_path / "trajectory.csv")
    assert np.isfinite(t["tau_x"]).all() and abs(t["z"] + 55.0).max() < 1.0


@pytest.mark.parametrize("command", ["bridge", "controller"])
def test_command_line_help(command):
    r = subprocess.run([sys.executable, "-m", "helivs", command, "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "--connect" in r.stdout and "--signing-key-file" in r.stdout


@pytest.mark.slow
def test_paper_run_converges_the_same_way_over_udp_as_direct(tmp_path):
    scenario = load_scenario("paper")                                 # the full 60 s
    direct = run_cosim(scenario, tmp_path / "direct", transport="direct")
    udp = run_cosim(scenario, tmp_path / "udp", transport="udp")
    assert udp["reason"] == direct["reason"] == "completed" and udp["rejected_messages"] == 0
    assert udp["final_image_error_px"] == pytest.approx(direct["final_image_error_px"], abs=1e-3)
    a, b = table(tmp_path / "direct" / "trajectory.csv"), table(tmp_path / "udp" / "trajectory.csv")
    assert udp["final_image_error_px"] < 0.05 * b["image_error_px"][0]   # converging
    assert max(float(np.max(np.abs(a[c] - b[c]))) for c in ("x", "y", "z")) < 1e-4
