"""The HIL report (hil_report.json), its checks (convergence, resume, occlusion) and its plot."""
from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np

import stability
from hil.config import HilConfig
from hil.impair import ImpairedTransport
from run_core.jsonio import strict
from run_core.results import convergence_verdict, read_trajectory

log = logging.getLogger("helivs.hil")

# --- the report ------------------------------------------------------------------------------

def convergence(t: np.ndarray, err: np.ndarray, diverged: bool, window_s: float) -> dict:
    """First vs last window of the image error, judged by run_core.results.convergence_verdict."""
    ok = np.isfinite(err)
    if not ok.any():
        return {"verdict": "diverges" if diverged else "inconclusive", "first_max_px": None, "last_max_px": None}
    tt, ee = t[ok], err[ok]
    first = float(ee[tt <= tt[0] + window_s].max())
    last = float(ee[tt >= t[-1] - window_s].max()) if (tt >= t[-1] - window_s).any() else math.inf
    v = convergence_verdict(first, last, diverged)
    return {"verdict": v, "first_max_px": first, "last_max_px": last, "ratio": last / first,
            "window_s": window_s, "initial_px": float(ee[0]), "final_px": float(ee[-1])}


def _steps(tr: dict, i0: int, i1: int) -> dict:
    """Largest per-period change of the applied inputs over rows i0..i1."""
    u = tr["u"][i0:i1]
    tau = np.column_stack([tr["tau_x"][i0:i1], tr["tau_y"][i0:i1], tr["tau_z"][i0:i1]])
    ok = np.isfinite(u)
    u, tau = u[ok], tau[ok]
    if u.size < 2:
        return {"du_max_n": None, "dtau_max_n": None}
    return {"du_max_n": float(np.abs(np.diff(u)).max()),
            "dtau_max_n": float(np.abs(np.diff(tau, axis=0)).max())}


#: "no jump" bounds (docs/hil.md): per-period input change, N; its ratio to the nominal run's;
#: tilt, deg; height change, m
JUMP_STEP_N, JUMP_RATIO, JUMP_TILT_DEG, JUMP_HEIGHT_M = 0.25, 10.0, 10.0, 0.5


def resume_checks(tr: dict, episodes: list[dict], h: float, blend_s: float,
                  first_fault_s: float | None) -> list[dict]:
    """For each recovered failsafe: did control come back without a jump?

    "No jump" (docs/hil.md), over the handover window from 2 periods before the recovery to
    ``blend_s`` + 0.5 s after it: the largest change of the applied thrust and of each tau from
    one control period to the next is at most JUMP_STEP_N (0.25 N) and at most JUMP_RATIO (10)
    times the largest such change in the nominal flight before the first fault (from t = 0.5 s;
    skipped when there is less than 10 periods of it), the attitude stays within JUMP_TILT_DEG
    (10 deg) of level and the height within JUMP_HEIGHT_M (0.5 m) of where the failsafe took over.
    """
    t = tr["t"]
    nominal = None
    if first_fault_s is not None:
        n0 = int(np.searchsorted(t, first_fault_s))
        k0 = int(np.searchsorted(t, 0.5))        # past the start-up transient
        if n0 - k0 > 10:
            nominal = _steps(tr, k0, n0)
    out = []
    for e in episodes:
        if e.get("recovered_t_s") is None:
            continue
        tr_s = e["recovered_t_s"]
        i0 = int(np.searchsorted(t, tr_s - 2 * h - 1e-9))
        i1 = int(np.searchsorted(t, tr_s + blend_s + 0.5))
        st = _steps(tr, i0, i1)
        tilt = float(np.degrees(np.maximum(np.abs(tr["phi"][i0:i1]), np.abs(tr["theta"][i0:i1])).max()))
        j = int(np.searchsorted(t, e["t_fire_s"]))
        dz = float(np.abs(tr["z"][i0:i1] - tr["z"][j]).max())
        ratio = None
        if nominal and st["du_max_n"] is not None:
            ratio = max(st["du_max_n"] / max(nominal["du_max_n"], 1e-9),
                        st["dtau_max_n"] / max(nominal["dtau_max_n"], 1e-9))
        ok = (st["du_max_n"] is not None and st["du_max_n"] <= JUMP_STEP_N and st["dtau_max_n"] <= JUMP_STEP_N
              and (ratio is None or ratio <= JUMP_RATIO) and tilt <= JUMP_TILT_DEG and dz <= JUMP_HEIGHT_M)
        j0 = int(np.searchsorted(t, e["t_fire_s"] - 2 * h - 1e-9))
        out.append({"recovered_t_s": tr_s, "t_fire_s": e["t_fire_s"], "window_s": [float(t[i0]), float(t[min(i1, len(t) - 1)])],
                    **st, "ratio_to_nominal": ratio, "max_tilt_deg": tilt, "max_height_change_m": dz,
                    "nominal_steps": nominal, "failsafe_entry_steps": _steps(tr, j0, j0 + 6),
                    "no_jump": bool(ok)})
    return out


def occlusion_checks(tr: dict, windows) -> list[dict]:
    """For each ``occlude`` window: how far the vehicle moved while the controller was blind
    (horizontal displacement, height and yaw change), and the horizontal speed at its start."""
    t, out = tr["t"], []
    for w in windows:
        if w.kind != "occlude":
            continue
        i0, i1 = int(np.searchsorted(t, w.start_s)), int(np.searchsorted(t, w.end_s))
        if i1 <= i0 or i0 >= len(t):
            continue
        i1 = min(i1, len(t) - 1)
        x, y, z, psi = (tr[c][i0:i1 + 1] for c in ("x", "y", "z", "psi"))
        out.append({"start_s": w.start_s, "end_s": w.end_s,
                    "horizontal_displacement_m": float(math.hypot(x[-1] - x[0], y[-1] - y[0])),
                    "max_horizontal_excursion_m": float(np.hypot(x - x[0], y - y[0]).max()),
                    "max_height_change_m": float(np.abs(z - z[0]).max()),
                    "max_yaw_change_rad": float(np.abs(psi - psi[0]).max()),
                    "horizontal_speed_at_start_mps": float(math.hypot(tr["vx"][i0], tr["vy"][i0])),
                    "image_error_at_start_px": float(tr["image_error_px"][i0]),
                    "image_error_at_end_px": float(tr["image_error_px"][i1])})
    return out


def auto_delay_margin(scenario, fmu_path=None) -> dict:
    """The sampled delay margin of ``scenario`` from ``stability`` (torque mode), linearised from
    ``fmu_path`` (default ``fmu_plant.ensure_fmu()``)."""
    r = stability.analyse(scenario, fmu_path=fmu_path, paper_notes=False, periods=None, verify_delay=False)
    d = r.delay
    return {"delay_margin_s": float(d.get("sampled_s", d["continuous_s"])),
            "continuous_s": float(d["continuous_s"]), "frequency_rad_s": float(d.get("sampled_frequency_rad_s",
                                                                                   d["continuous_frequency_rad_s"])),
            "source": "stability.analyse (theta-hat frozen at the scenario's estimate)"}


def build_report(scenario, cfg: HilConfig, summary: dict, imp: ImpairedTransport, peers: list[dict],
                 hil_events: list[dict], bud: dict, warnings: list[str], out: Path, device=None,
                 wall_s: float | None = None) -> dict:
    """Assemble hil_report.json (see the module docstring)."""
    h, K = scenario.period_s, cfg.speed
    tr = read_trajectory(out / "trajectory.csv")
    rt = summary.get("realtime") or {}
    # controller timing: every process's statistics; the budget is the wall-clock period h / K
    ctrl = []
    for i, p in enumerate(peers):
        st = p.get("stats") or {}
        ctrl.append({"process": i, "pid": p.get("pid"), "exit_code": p.get("controller_exit_code"),
                     "message": p.get("controller_message"), "steps": st.get("steps"),
                     "compute_us": st.get("compute_us"), "step_us": st.get("step_us"),
                     "compute_cpu_us": st.get("compute_cpu_us"), "off_cpu_us": st.get("off_cpu_us"),
                     "states_skipped": st.get("states_skipped"),
                     "frames_sent": st.get("frames_sent"), "frames_received": st.get("frames_received"),
                     "rejected": st.get("rejected"), "rejections": st.get("rejections"),
                     "clock_offset_s": st.get("clock_offset_s"), "stats_file_found": bool(st)})
    main = ctrl[0] if ctrl else {}
    period_us = h / K * 1e6
    comp = main.get("compute_us")
    cpu = main.get("compute_cpu_us")
    off = main.get("off_cpu_us")
    late = (rt.get("lateness_us") or {}).get("p99")
    timing = {
        "speed": K, "period_s": h, "wall_period_us": period_us,
        "achieved_rate_hz": rt.get("achieved_rate_hz"), "nominal_rate_hz": K / h,
        "achieved_speed": rt.get("achieved_speed"),
        "lateness_us": rt.get("lateness_us"), "interval_jitter_us": rt.get("interval_jitter_us"),
        "overruns": rt.get("overruns"), "slips": rt.get("slips"), "slipped_wall_s": rt.get("slipped_wall_s"),
        "largest_slip": rt.get("largest_slip"), "loop_wall_time_s": summary.get("loop_wall_time_s"),
        "controller_compute_us": comp, "controller_step_us": main.get("step_us"),
        "compute_p99_under_period": (comp["p99"] < period_us) if comp else None,
        "compute_max_under_period": (comp["max"] < period_us) if comp else None,
        "controller_compute_cpu_us": cpu, "controller_off_cpu_us": off,
        "compute_cpu_p99_under_period": (cpu["p99"] < period_us) if cpu else None,
        # did the machine deliver real time to both processes? the plant's own pacing says: no
        # slip, and 99 % of its steps started less than one wall-clock period late; the
        # controller's: 99 % of its steps waited less than half a period for a CPU (else other
        # work had the CPU)
        "schedule_kept": (rt.get("slips") == 0 and late is not None and late < period_us
                          and (off is None or off["p99"] < 0.5 * period_us)) if rt else None,
    }
    # messages
    istats = imp.report()
    plant_rej = summary.get("rejections", {})
    msgs = {
        "plant": {"frames_sent": summary.get("frames_sent"), "frames_received": summary.get("frames_received"),
                  "rejected": summary.get("rejected_messages"), "rejections": plant_rej,
                  "stale_setpoints": summary.get("stale_setpoints"),
                  "send_errors": getattr(imp.inner, "send_errors", 0),
                  "dropped_bytes": getattr(imp.inner, "dropped_bytes", 0)},
        "controller": [{k: c[k] for k in ("process", "frames_sent", "frames_received", "rejected", "rejections")}
                       for c in ctrl],
        "link": istats,
        "corrupted_frames": {d: istats[d]["corrupted_frames"] for d in istats},
        "lost_frames": {d: istats[d]["lost_frames"] for d in istats},
        "rejected_at_plant_link_layer": sum(v for k, v in plant_rej.items()
                                            if k in ("garbage", "truncated", "bad_crc", "malformed", "unknown_id",
                                                     "unsigned", "bad_signature")),
    }
    # events, merged and sorted by time
    events = [dict(e, source="plant") for e in summary.get("events", [])]
    for c, p in zip(ctrl, peers):
        for e in ((p.get("stats") or {}).get("events") or []):
            events.append(dict(e, source=f"controller[{c['process']}]"))
    events += hil_events
    for w in imp.spec.windows:
        what = "outage" if w.kind == "outage" else "occlusion"
        dirs = "" if w.direction == "both" else f" ({w.direction} only)"
        events.append({"t_s": w.start_s, "event": f"{what}_start", "source": "impairment",
                       "detail": f"{w.kind}@{w.start_s:g}:{w.duration_s:g}{dirs}"})
        events.append({"t_s": w.end_s, "event": f"{what}_end", "source": "impairment", "detail": ""})
    t_end = float(tr["t"][-1]) if tr["t"].size else 0.0
    events = sorted((e for e in events if e["t_s"] <= t_end + 1e-9), key=lambda e: e["t_s"])
    # convergence, delay margin
    conv = convergence(tr["t"], tr["image_error_px"], bool(summary.get("diverged")), cfg.convergence_window_s)
    margin = None
    if cfg.delay_margin_s == "auto":
        try:
            margin = auto_delay_margin(scenario, cfg.fmu_path) if cfg.controller_mode == "torque" else None
        except Exception as exc:  # noqa: BLE001 - the report stands without it
            log.warning("delay margin not computed (stability): %r", exc)
            margin = {"delay_margin_s": None, "source": f"stability failed: {exc!r}"}
    elif cfg.delay_margin_s is not None:
        margin = {"delay_margin_s": float(cfg.delay_margin_s), "source": "given (--delay-margin)"}
    age = summary.get("setpoint_age_ms")
    delay = {"setpoint_age_ms": age,
             "note": "age of the applied setpoint (simulation time minus its stamp) per step: the loop's "
                     "input delay compared with the lockstep loop (0), which `helivs stability` analyses"}
    if margin and margin.get("delay_margin_s") and age:
        m = margin["delay_margin_s"]
        pred = "converges" if age["median"] / 1e3 < m else "diverges"
        latched = summary.get("failsafe") is not None and (summary["failsafe"].get("recovered_t_s") is None)
        if latched:
            agrees, why = None, "the run ended in the failsafe: the loop was cut, the comparison does not apply"
        elif conv["verdict"] == "inconclusive":
            agrees, why = None, "the convergence verdict is inconclusive (a longer run decides)"
        else:
            agrees, why = pred == conv["verdict"], ""
        delay.update(margin, loop_delay_s=age["median"] / 1e3, ratio_to_margin=age["median"] / 1e3 / m,
                     predicted=pred, observed=conv["verdict"], agrees=agrees)
        if why:
            delay["agrees_note"] = why
    elif margin:
        delay.update(margin)
    first_fault = min([w.start_s for w in imp.spec.windows] + [f.t_s for f in cfg.faults], default=None)
    episodes = summary.get("failsafe_episodes", [])
    report = {
        "scenario": scenario.name, "duration_s": scenario.duration_s, "link": cfg.link,
        "device": device, "baud": cfg.baud if cfg.link == "serial" else None,
        "impair": imp.spec.to_json(), "faults": [dataclasses.asdict(f) for f in cfg.faults],
        "controller_mode": cfg.controller_mode, "controller_factory": cfg.controller_factory,
        "signed": cfg.signing_key is not None,
        "options": {"setpoint_timeout_s": cfg.setpoint_timeout_s, "failsafe_hold_s": cfg.failsafe_hold_s,
                    "failsafe_duration_s": cfg.failsafe_duration_s, "recover": cfg.recover,
                    "resume_blend_s": cfg.resume_blend_s, "max_gap_s": cfg.max_gap_s,
                    "slip_after_s": cfg.slip_after_s},
        "result": {"reason": summary.get("reason"), "diverged": summary.get("diverged"),
                   "sim_time_s": summary.get("sim_time_s"), "final_image_error_px": summary.get("final_image_error_px"),
                   "final_position_ned_m": summary.get("final_position_ned_m"), "wall_time_s": wall_s},
        "convergence": conv, "delay": delay, "timing": timing, "controllers": ctrl, "messages": msgs,
        "failsafe": summary.get("failsafe"), "failsafe_episodes": episodes,
        "resume": resume_checks(tr, episodes, h, cfg.resume_blend_s, first_fault),
        "occlusions": occlusion_checks(tr, imp.spec.windows),
        "events": events, "link_budget": {k: v for k, v in bud.items()}, "warnings": warnings,
    }
    return strict(report)


# --- the plot --------------------------------------------------------------------------------

def plot_image_error(out: Path, report: dict) -> Path:
    """hil_image_error.png: |y - y_d| over time, impairment windows shaded, events marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr = read_trajectory(out / "trajectory.csv")
    t, e = tr["t"], tr["image_error_px"]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(t, e, lw=1.0, color="k", label="image error")
    colours = {"outage": "tab:red", "occlusion": "tab:purple"}
    spans = {}
    for ev in report["events"]:
        for kind in colours:
            if ev["event"] == f"{kind}_start":
                spans.setdefault(kind, []).append([ev["t_s"], None])
            elif ev["event"] == f"{kind}_end" and spans.get(kind) and spans[kind][-1][1] is None:
                spans[kind][-1][1] = ev["t_s"]
    for kind, ss in spans.items():
        for i, (a, b) in enumerate(ss):
            ax.axvspan(a, b if b is not None else t[-1], color=colours[kind], alpha=0.18,
                       label=kind if i == 0 else None)
    marks = {"failsafe_fired": ("tab:orange", "--"), "failsafe_recovered": ("tab:green", "--"),
             "failsafe_descent": ("tab:brown", "-."), "controller_killed": ("tab:red", ":"),
             "controller_started": ("tab:blue", ":"), "feature_lost": ("tab:purple", ":"),
             "gap_clamped": ("tab:gray", ":")}
    seen = set()
    for ev in report["events"]:
        if ev["event"] in marks:
            c, ls = marks[ev["event"]]
            ax.axvline(ev["t_s"], color=c, ls=ls, lw=1.2, label=None if ev["event"] in seen else ev["event"])
            seen.add(ev["event"])
    imp = report["impair"]
    rand = [f"{k}" for k in ("delay_s", "jitter_s", "loss", "dup", "reorder", "corrupt", "ber")
            if imp["down"].get(k) or imp["up"].get(k)]
    title = f"{report['scenario']} over {report['link']}" + (f" {report['baud']} baud" if report["baud"] else "")
    title += f", K = {report['timing']['speed']:g}"
    if imp["text"]:
        title += f"\nimpair: {imp['text']}"
    if report["faults"]:
        title += "  faults: " + ", ".join(f"{f['kind']}@{f['t_s']:g}" for f in report["faults"])
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("t [s] (simulation)")
    ax.set_ylabel("|y - y_d| [px]")
    finite = e[np.isfinite(e)]
    if finite.size and finite.max() / max(finite.min(), 1e-6) > 50:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    if rand:
        ax.text(0.01, 0.02, "random impairments (whole run): " + ", ".join(rand), transform=ax.transAxes,
                fontsize=7, color="0.3")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = out / "hil_image_error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def summary_text(r: dict) -> str:
    """A few lines for the terminal."""
    tm, c, m = r["timing"], r["convergence"], r["messages"]
    comp = tm.get("controller_compute_us") or {}
    lines = [f"result: {r['result']['reason']} (diverged: {r['result']['diverged']}); convergence: {c['verdict']}"
             + (f" (last/first window max {c['ratio']:.2f})" if c.get("ratio") is not None else ""),
             f"rate: {tm['achieved_rate_hz'] or float('nan'):.1f} Hz of {tm['nominal_rate_hz']:.1f}; lateness p99 "
             f"{(tm['lateness_us'] or {}).get('p99', float('nan')):.0f} us; controller compute p50/p99/max "
             f"{comp.get('p50', float('nan')):.0f}/{comp.get('p99', float('nan')):.0f}/{comp.get('max', float('nan')):.0f} us "
             f"vs period {tm['wall_period_us']:.0f} us"
             + (f"; {tm['slips']} schedule slip(s), {1e3 * tm['slipped_wall_s']:.0f} ms" if tm.get("slips") else ""),
             f"link lost frames down/up {m['lost_frames']['down']}/{m['lost_frames']['up']}, corrupted "
             f"{m['corrupted_frames']['down']}/{m['corrupted_frames']['up']}, rejected at the plant "
             f"{m['plant']['rejected']}"]
    d = r["delay"]
    if d.get("predicted"):
        lines.append(f"loop delay {1e3 * d['loop_delay_s']:.1f} ms vs delay margin {1e3 * d['delay_margin_s']:.0f} ms: "
                     f"predicted {d['predicted']}, observed {d['observed']}"
                     + (f" ({d['agrees_note']})" if d.get("agrees_note") else ""))
    for e in r["events"]:
        if e["event"] not in ("gap_clamped",):
            lines.append(f"  t = {e['t_s']:8.3f} s  {e['event']:<20} {e.get('detail', '')}")
    return "\n".join(lines)
