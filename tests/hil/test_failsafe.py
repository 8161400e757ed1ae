"""Faults in a hardware-in-the-loop rehearsal: link outages (0.5 s: failsafe, then recovery without
a jump; 5 s: controlled descent), the controller killed (descent, nothing written before it lost)
or restarted (recovery), the feature hidden from the camera, corrupted bytes (rejected by CRC and
counted, never applied).

Speed factor K = 2 where the timing is not the point (every time below is simulation time);
scenario scenarios/hil.toml, shortened where the fault is early.

Retry rule (a busy machine): a CPU stall of the controller longer than the setpoint timeout (0.1 s
of simulation, 50 ms of wall clock at K = 2) fires a failsafe episode of its own. If such an
episode is still active when the injected fault begins (the fault's own episode is then merged
into the stall's), or one never recovers (the run then ends in a descent no fault caused), the
attempt is void and the rehearsal is run again at K = 1 (where a stall must last twice as long to
fire), at most 3 attempts in all (:func:`rehearse`). Every check is then
made, unchanged, on the first attempt where the fault met a controlled loop; episodes of stalls
that recovered are allowed around it (and are in the report).
"""
from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from hil import config, rehearsal, report
from hil.impair import ImpairSpec
from mavlink_bridge import dialect
from run_core.results import COLUMNS
from run_core.scenario import load_scenario

pytestmark = pytest.mark.realtime     # runs the plant in real time: alone under pytest-xdist (tests/conftest.py)

H = 0.002           # control period of scenarios/hil.toml, s
TIMEOUT = 0.1       # setpoint timeout (the default), s


def scenario(duration_s: float | None = None):
    return load_scenario("hil", duration_s=duration_s)


ATTEMPTS = 3


def first_fault_s(cfg: config.HilConfig) -> float | None:
    """Simulation time of the first injected fault (an outage or a controller kill), if any."""
    ts = [w.start_s for w in cfg.impair.windows if w.kind == "outage"] + [f.t_s for f in cfg.faults]
    return min(ts) if ts else None


def rehearse(sc, path, cfg: config.HilConfig) -> dict:
    """run_hil under the retry rule of the module docstring: a void attempt (a stall's failsafe
    episode met the fault, or one never recovered) is rerun at K = 1, at most ATTEMPTS in all."""
    fault_t = first_fault_s(cfg)
    for attempt in range(1, ATTEMPTS + 1):
        if path.exists():
            shutil.rmtree(path)
        r = rehearsal.run_hil(sc, path, cfg)
        eps = r["failsafe_episodes"]
        faults = [e for e in eps if e["t_fire_s"] >= fault_t][:1] if fault_t is not None else []
        stalls = [e for e in eps if e not in faults]
        void = [e for e in stalls if e["recovered_t_s"] is None
                or (fault_t is not None and e["t_fire_s"] < fault_t <= e["recovered_t_s"])]
        if not void:
            return r
        cfg = dataclasses.replace(cfg, speed=1.0)
    pytest.fail(f"{ATTEMPTS} attempts void: a stall's failsafe episode met the fault or never recovered: {void}")


def run(tmp_path, duration=None, **kw):
    cfg = config.HilConfig(**{"speed": 2.0, "delay_margin_s": None, **kw})
    return rehearse(scenario(duration), tmp_path, cfg)


def rows(path) -> np.ndarray:
    lines = (path / "trajectory.csv").read_text().splitlines()
    assert lines[0].split(",") == list(COLUMNS)
    return np.array([ln.split(",") for ln in lines[1:]], dtype=float)


def col(a, name):
    return a[:, COLUMNS.index(name)]


def events(r, name):
    return [e for e in r["events"] if e["event"] == name]


def fault_episode(r, fault_t):
    """The failsafe episode the fault caused. On a loaded shared machine a CPU stall of the
    controller longer than the timeout (50 ms of wall clock at K = 2) can fire a short episode of
    its own; it must have recovered, and it is reported (hil_report.json: failsafe_episodes)."""
    eps = r["failsafe_episodes"]
    before = [e for e in eps if e["t_fire_s"] < fault_t]
    assert all(e["recovered_t_s"] is not None for e in before), eps
    after = [e for e in eps if e["t_fire_s"] >= fault_t]
    assert after, eps
    # the fault's episode is the first from the fault on; any later one is a stall's, recovered
    assert all(e["recovered_t_s"] is not None for e in after[1:]), eps
    return after[0]


def assert_fired_within_timeout(fs, fault_t):
    """The failsafe fires on the first step whose held setpoint is older than the timeout."""
    age = fs["t_fire_s"] - fs["last_setpoint_t_s"]
    assert TIMEOUT < age <= TIMEOUT + H + 1e-9, fs
    assert fault_t - 0.05 <= fs["last_setpoint_t_s"] <= fault_t + 1e-9, fs     # the last one before the fault
    assert fs["t_fire_s"] <= fault_t + TIMEOUT + H + 1e-9


def assert_controlled_descent(r, path):
    fs = r["failsafe"]
    assert r["result"]["diverged"] and "controller link lost" in r["result"]["reason"]
    assert fs["recovered_t_s"] is None and fs["descent_t_s"] == pytest.approx(fs["t_fire_s"] + 2.0, abs=1.5 * H)
    a = rows(path)
    t = col(a, "t")
    assert t[-1] == pytest.approx(fs["t_fire_s"] + 5.0, abs=1.5 * H)          # 5 s of failsafe flight
    hold = (t > fs["t_fire_s"] + 0.5) & (t < fs["descent_t_s"])
    assert np.abs(col(a, "vz")[hold]).max() < 0.1                              # hover-hold
    after = t > fs["t_fire_s"] + 1.0
    assert np.abs(col(a, "phi")[after]).max() < 0.05 and np.abs(col(a, "theta")[after]).max() < 0.05   # level
    assert col(a, "vz")[-1] == pytest.approx(1.0, abs=0.2)                     # 1 m/s down
    assert col(a, "z")[-1] > col(a, "z")[t <= fs["descent_t_s"]][-1] + 1.5     # it came down
    assert events(r, "failsafe_descent")
    assert not [e for e in events(r, "failsafe_recovered") if e["t_s"] >= fs["t_fire_s"]]   # (a stall's before)
    return a


def test_half_second_outage_fires_the_failsafe_within_its_timeout_and_recovers(tmp_path):
    r = run(tmp_path, impair=ImpairSpec.parse("outage@3:0.5"))
    # recovered: the reason says so (and the run is not diverged)
    assert r["result"]["reason"].startswith("completed; recovered from") and not r["result"]["diverged"]
    ep = fault_episode(r, 3.0)
    assert_fired_within_timeout(ep, 3.0)
    assert ep["descent_t_s"] is None and 3.5 < ep["recovered_t_s"] < 3.7, ep     # back once the link is
    names = [e["event"] for e in r["events"] if e["source"] in ("plant", "impairment") and e["t_s"] >= 3.0]
    assert names == ["outage_start", "failsafe_fired", "outage_end", "failsafe_recovered"]
    [gap] = [e for e in events(r, "gap_clamped") if e["t_s"] > 3.0]             # controller side
    assert gap["gap_s"] == pytest.approx(0.5, abs=0.06) and 3.45 < gap["t_s"] < 3.6
    # resume without a jump (docs/hil.md: per-period input change <= 0.25 N and <= 10 x nominal)
    [res] = [x for x in r["resume"] if x["t_fire_s"] == ep["t_fire_s"]]
    assert res["no_jump"] and res["ratio_to_nominal"] <= report.JUMP_RATIO, res
    assert res["max_tilt_deg"] < 1.0 and res["max_height_change_m"] < 0.1
    # and the run recovers: the visual servo goes on converging
    assert r["convergence"]["verdict"] == "converges", r["convergence"]
    assert r["messages"]["lost_frames"]["down"] > 0.4 / H * 3 and r["messages"]["link"]["down"]["dropped"].keys() == {"outage"}


def test_five_second_outage_ends_in_the_controlled_descent(tmp_path):
    r = run(tmp_path, impair=ImpairSpec.parse("outage@2:5"))
    assert fault_episode(r, 2.0)["t_fire_s"] == r["failsafe"]["t_fire_s"]
    assert_fired_within_timeout(r["failsafe"], 2.0)
    assert_controlled_descent(r, tmp_path)
    assert r["convergence"]["verdict"] != "converges"


def test_killing_the_controller_ends_in_the_descent_and_loses_nothing(tmp_path):
    r = run(tmp_path, link="serial", faults=(config.Fault("kill", 3.0),))
    [kill] = events(r, "controller_killed")
    assert 3.0 <= kill["t_s"] < 3.1
    fs = r["failsafe"]
    assert fault_episode(r, kill["t_s"])["t_fire_s"] == fs["t_fire_s"]
    assert_fired_within_timeout(fs, kill["t_s"])
    a = assert_controlled_descent(r, tmp_path)
    assert r["controllers"][0]["exit_code"] == -9
    # nothing written before the fault is lost: every step's row, in order, up to the end
    t = col(a, "t")
    assert np.allclose(np.diff(t), H, atol=1e-9) and t[0] == 0.0
    assert np.isfinite(col(a, "u")[:-1]).all()
    # the plant's tlog has every setpoint it applied; the controller's tlog every one it sent
    plant = dialect.read_tlog(tmp_path / "link.tlog")
    ctrl = dialect.read_tlog(tmp_path / "controller.tlog")
    assert "BAD_DATA" not in {m.get_type() for m in plant + ctrl}
    got = [m.time_usec for m in plant if m.get_type() == "THRUST_TORQUE_SETPOINT"]
    sent = [m.time_usec for m in ctrl if m.get_type() == "THRUST_TORQUE_SETPOINT" and m.get_srcComponent() == 191]
    assert max(got) == round(fs["last_setpoint_t_s"] * 1e6) and max(sent) >= max(got)
    assert set(got) <= set(sent) and len(sent) >= 0.5 * kill["t_s"] / H     # (stalls skip states)
    # the controller's statistics snapshot (written every 0.5 s of wall clock) survived the kill
    st = r["controllers"][0]
    assert st["stats_file_found"] and st["steps"] > 0


def test_controller_restart_recovers(tmp_path):
    # K = 1 and a 4 s hover-hold: a new Python process needs ~0.3-1.5 s to start on a loaded machine
    r = run(tmp_path, duration=6.0, link="serial", speed=1.0, failsafe_hold_s=4.0,
            faults=(config.Fault("restart", 2.0, 0.5),))
    assert r["result"]["reason"].startswith("completed") and not r["result"]["diverged"], r["result"]
    [killed], [started] = events(r, "controller_killed"), events(r, "controller_started")
    ep = fault_episode(r, killed["t_s"])
    assert_fired_within_timeout(ep, killed["t_s"])
    assert started["t_s"] == pytest.approx(2.5, abs=0.05) and started["t_s"] < ep["recovered_t_s"] < 6.0
    [res] = [x for x in r["resume"] if x["t_fire_s"] == ep["t_fire_s"]]
    assert res["no_jump"], res
    first, second = r["controllers"]
    assert first["exit_code"] == -9 and second["exit_code"] == 0 and second["steps"] > 0
    assert (tmp_path / "controller_stats.1.json").exists() and (tmp_path / "controller.1.tlog").stat().st_size > 0


def test_feature_lost_from_view_is_passed_on_as_none_logged_and_not_chased(tmp_path):
    spec = ImpairSpec.parse("occlude@3:3")
    r = run(tmp_path / "hold", duration=7.0, impair=spec)
    assert r["result"]["reason"].startswith("completed") and all(e["recovered_t_s"] for e in r["failsafe_episodes"])
    [lost], [back] = events(r, "feature_lost"), events(r, "feature_regained")
    assert lost["t_s"] == pytest.approx(3.0, abs=0.01) and back["t_s"] == pytest.approx(6.0, abs=0.01)
    assert lost["source"] == back["source"] == "controller[0]"
    seen = [m for m in dialect.read_tlog(tmp_path / "hold" / "controller.tlog") if m.get_type() == "IMAGE_FEATURES"]
    blind = [m.visible for m in seen if 3.0 <= m.time_usec / 1e6 < 6.0]
    assert blind and set(blind) == {0} and {m.visible for m in seen if m.time_usec < 2_990_000} == {1}
    [occ] = r["occlusions"]
    assert occ["max_height_change_m"] < 0.1 and occ["max_yaw_change_rad"] < 0.005   # height and yaw held
    # not chasing: the same controller fed the last seen pixel instead drifts about twice as far
    # (measured 0.060 m vs 0.124 m over the 3 s) and turns more
    r2 = run(tmp_path / "stale", duration=7.0, impair=spec, controller_factory="hil.rehearsal:stale_pixel_controller")
    [chase] = r2["occlusions"]
    assert occ["horizontal_displacement_m"] < 0.7 * chase["horizontal_displacement_m"], (occ, chase)
    assert occ["max_yaw_change_rad"] < chase["max_yaw_change_rad"]


@pytest.mark.parametrize("link", ["udp", "serial"])
def test_corrupted_bytes_are_rejected_by_crc_counted_and_never_applied(tmp_path, link):
    r = run(tmp_path, duration=4.0, link=link, impair=ImpairSpec.parse("corrupt=2%,seed=5"))
    assert r["result"]["reason"].startswith("completed") and all(e["recovered_t_s"] for e in r["failsafe_episodes"])
    m = r["messages"]
    hit_up, hit_down = m["corrupted_frames"]["up"], m["corrupted_frames"]["down"]
    assert hit_up > 20 and hit_down > 20
    link_layer = ("garbage", "truncated", "bad_crc", "malformed", "unknown_id")
    at_plant = sum(m["plant"]["rejections"].get(k, 0) for k in link_layer)
    at_ctrl = sum(m["controller"][0]["rejections"].get(k, 0) for k in link_layer)
    assert at_plant >= 0.9 * hit_up and at_ctrl >= 0.9 * hit_down, (m["plant"]["rejections"], hit_up)
    assert m["plant"]["rejections"]["bad_crc"] >= 0.5 * hit_up
    assert m["controller"][0]["rejections"]["bad_crc"] >= 0.5 * hit_down
    # never applied: every thrust/torque the FMU got is one the controller sent, bit for bit
    sent = {(s.thrust, *s.tau) for s in dialect.read_tlog(tmp_path / "controller.tlog")
            if s.get_type() == "THRUST_TORQUE_SETPOINT" and s.get_srcComponent() == 191}
    a = rows(tmp_path)
    t = col(a, "t")
    own = np.ones(len(t), bool)              # rows flown by the plant's own law (a stall-induced
    for e in r["failsafe_episodes"]:         # failsafe and its blend back) are not setpoints
        own &= ~((t >= e["t_fire_s"] - 1e-9) & (t <= e["recovered_t_s"] + 0.2 + 1e-9))
    applied = {tuple(x) for x in a[own][:, [COLUMNS.index(c) for c in ("u", "tau_x", "tau_y", "tau_z")]]
               if np.isfinite(x).all()}
    assert len(applied) > 500 and applied <= sent


def test_the_blend_is_what_makes_the_resume_jump_free_from_a_tilted_state(tmp_path):
    # the paper's far start: at t = 1 s the vehicle is tilted and moving; the failsafe levels it,
    # and on recovery the controller's command differs from the hover-hold's. K = 1, not 2: here
    # the timing is the point. The verdict compares the handover with the nominal flight, and on
    # a busy machine at K = 2 late setpoints delay the recovery (5 fresh in a row) by up to 50
    # periods, while the controller integrates commands nobody applies: its blend got steeper,
    # 2.4-7.6x the nominal under three CPU hogs (bound 10, crossed once in a parallel suite run);
    # at K = 1 under the same hogs it recovered within 3 periods of the idle run, 1.3-2.7x
    sc = load_scenario("paper", duration_s=3.0)
    res = {}
    for name, blend, gap in (("blend", 0.2, "timeout"), ("raw", 0.0, None)):
        cfg = config.HilConfig(speed=1.0, delay_margin_s=None, impair=ImpairSpec.parse("outage@1:0.5"),
                            resume_blend_s=blend, max_gap_s=gap)
        r = rehearse(sc, tmp_path / name, cfg)
        ep = fault_episode(r, 0.9)
        [res[name]] = [x for x in r["resume"] if x["t_fire_s"] == ep["t_fire_s"]]
    assert res["blend"]["no_jump"] and res["blend"]["ratio_to_nominal"] < report.JUMP_RATIO, res["blend"]
    assert not res["raw"]["no_jump"] and res["raw"]["ratio_to_nominal"] > report.JUMP_RATIO, res["raw"]
    assert res["raw"]["dtau_max_n"] > 3 * res["blend"]["dtau_max_n"]
