"""run_core.direct.run_direct: options used by the analysis and campaigns (delay, noise, outputs)."""
import csv
import json

import pytest

from run_core.direct import run_direct
from run_core.scenario import load_scenario


def rows(path):
    return list(csv.DictReader(open(path)))


def test_rerun_is_bit_identical(tmp_path):
    s = load_scenario("paper", duration_s=0.5)
    run_direct(s, tmp_path / "a", plots=False)
    run_direct(s, tmp_path / "b", plots=False)
    assert (tmp_path / "a" / "trajectory.csv").read_bytes() == (tmp_path / "b" / "trajectory.csv").read_bytes()


def test_input_delay_shifts_the_applied_commands_by_whole_periods(tmp_path):
    plain = load_scenario("paper", duration_s=0.2)
    delayed = load_scenario("paper", duration_s=0.2, overrides={"run": {"input_delay_s": 0.01}})
    run_direct(plain, tmp_path / "p", plots=False)
    s = run_direct(delayed, tmp_path / "d", plots=False)
    assert s["input_delay_s"] == pytest.approx(0.01)
    p, d = rows(tmp_path / "p" / "trajectory.csv"), rows(tmp_path / "d" / "trajectory.csv")
    # the first command is held for the 5 delay periods, then the plant gets k-5's command; both
    # runs see the same plant until the delayed inputs differ, so compare the first 6 rows
    assert [r["tau_y"] for r in d[:6]] == [p[0]["tau_y"]] * 6
    assert d[5]["u"] == p[0]["u"]
    # the plant saw the same input over [0, h), so the command computed at t = h is the same in
    # both runs; the delayed run applies it 5 periods later
    assert p[1]["u"] != p[0]["u"] and d[6]["u"] == p[1]["u"] and d[6]["tau_y"] == p[1]["tau_y"]


def test_pixel_noise_is_seeded_and_changes_only_the_measurement(tmp_path):
    def run(name, seed, sigma=0.5):
        s = load_scenario("paper", duration_s=0.2,
                          overrides={"run": {"pixel_noise_px": sigma, "pixel_noise_seed": seed}})
        run_direct(s, tmp_path / name, plots=False)
        return (tmp_path / name / "trajectory.csv").read_bytes()
    assert run("a", 1) == run("b", 1)
    assert run("c", 2) != run("a", 1)
    # noise enters the controller, not the plant's own pixel output at t = 0
    assert rows(tmp_path / "a" / "trajectory.csv")[0]["img_u"] == rows(tmp_path / "c" / "trajectory.csv")[0]["img_u"]
    assert run("z", 1, sigma=0.0) != run("a", 1)


def test_no_trajectory_no_plots_still_writes_the_summary(tmp_path):
    s = run_direct(load_scenario("paper", duration_s=0.1), tmp_path, plots=False, trajectory=False)
    assert not list(tmp_path.glob("trajectory.*")) and not list(tmp_path.glob("*.png"))
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == s["steps"] == 50


def test_fmu_path_is_used(tmp_path):
    with pytest.raises(Exception):
        run_direct(load_scenario("paper", duration_s=0.1), tmp_path, fmu_path=tmp_path / "missing.fmu")


@pytest.mark.parametrize("transport", ["direct", "udp"])
def test_a_parameter_the_fmu_refuses_raises_and_still_writes_the_summary(tmp_path, transport):
    """A bad scenario is an error, not an outcome (campaigns record it as failed, not diverged)."""
    from fmu_plant import FMUError
    from mavlink_bridge.cosim import run_cosim
    s = load_scenario("paper", duration_s=0.5, overrides={"plant": {"m": -1.0}})
    with pytest.raises(FMUError, match="m = -1"):
        run_cosim(s, tmp_path, transport=transport)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["diverged"] and summary["steps"] == 0
    assert summary["reason"].startswith("plant refused the scenario") and "m = -1" in summary["reason"]


def test_cli_reports_a_refused_scenario_without_a_traceback(tmp_path):
    import subprocess
    import sys
    toml = tmp_path / "bad.toml"
    toml.write_text('name = "bad"\n[plant]\nm = -1.0\n')
    r = subprocess.run([sys.executable, "-m", "helivs", "run", str(toml), "--transport", "direct",
                        "--out", str(tmp_path / "out"), "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "refused the scenario" in r.stderr and "Traceback" not in r.stderr
