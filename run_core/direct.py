"""The direct co-simulation loop: FMU and controller stepped in one process (no MAVLink).

One control period h: read the plant outputs at t_k, give the controller the measurement, apply
its command as a zero-order hold over [t_k, t_k + h), step the FMU by h. Time is t_k = k h
(integer step count, no accumulated floating-point drift).

``scenario.input_delay_s`` adds a pure transport delay of d = round(delay / h) periods: the
command computed at t_k is applied over [t_{k+d}, t_{k+d+1}); until the first one arrives the
plant holds the first command (as a link that is late, not one that sends zeros).
"""
from __future__ import annotations

import collections
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from controller import camera_model as cm
from controller import make_controller
from controller.types import MEASUREMENT_LAYOUT, Command, Measurement
from fmu_plant import FMUError, Plant, ensure_fmu, fmi_version_of
from run_core.plots import write_points_figure
from run_core.results import STATE_COLUMNS, RunRecorder
from run_core.scenario import feature_points

#: Attitude beyond which a run is declared diverged (rad): the backstepping needs |phi|, |theta| < pi/2.
ATTITUDE_LIMIT_RAD = math.radians(60.0)


def resolve_fmu(fmu_path: str | Path | None) -> tuple[Path, int | None]:
    """The FMU a run uses (``fmu_path``, default ``fmu_plant.ensure_fmu()``: the FMI 2.0 FMU of
    the cache) and its FMI version (2 or 3; None if the file is not an FMU, which the Plant then
    reports). The summary records the version as ``fmi_version``."""
    fmu = Path(fmu_path) if fmu_path is not None else ensure_fmu()
    try:
        return fmu, fmi_version_of(fmu)
    except ValueError:
        return fmu, None


def measurement_from_outputs(outputs: dict, t: float) -> Measurement:
    """Map FMU outputs (docs/fmu_variables.md) to what the controller measures.

    Parameters
    ----------
    outputs : dict
        FMU output name -> value.
    t : float
        Time stamp of the outputs, s.
    """
    o = outputs
    return Measurement(
        t=t,
        pos_ned=np.array((o["x"], o["y"], o["z"])),
        vel_ned=np.array((o["vx"], o["vy"], o["vz"])),
        euler=np.array((o["phi"], o["theta"], o["psi"])),
        rates_body=np.array((o["p"], o["q"], o["r"])),
        pixel=np.array((o["img_u"], o["img_v"])) if o["visible"] > 0.5 else None,
    )


def steps_per_second(period_s: float) -> int:
    """Control periods in one simulated second, at least 1: the divisor of the once-a-second
    events of a run loop (progress line; the plant node's lockstep heartbeat)."""
    return max(1, int(round(1.0 / period_s)))


#: The plant state the divergence rule checks, in MEASUREMENT_LAYOUT's order (its first 12).
STATE_NAMES = MEASUREMENT_LAYOUT[:12]


def divergence_reason(outputs: dict) -> str | None:
    """Return why the plant state (outputs by name) counts as diverged, or None when it is fine.
    (The feature out of view is not a divergence by itself: see ViewWatch.)"""
    return packed_divergence_reason([outputs[n] for n in STATE_NAMES])


def packed_divergence_reason(z) -> str | None:
    """``divergence_reason`` of a packed measurement z (controller.types.MEASUREMENT_LAYOUT; its
    first 12 entries, the plant state, are the ones checked)."""
    if not math.isfinite(sum(z[:12])):              # one sum: finite iff every entry is (no overflow here)
        for name, v in zip(STATE_NAMES, z):
            if not math.isfinite(v):
                return f"non-finite state: {name}"
    if abs(z[6]) > ATTITUDE_LIMIT_RAD or abs(z[7]) > ATTITUDE_LIMIT_RAD:
        return "attitude beyond limits (|phi| or |theta| > 60 deg)"
    return None


class ViewWatch:
    """Loss of view as a controlled event, not a verdict.

    While the feature is out of view the controllers hold (controller/paper.py, robust.py: no
    image term, zero horizontal velocity reference; height and yaw held) and the run goes on; it
    is called lost only when one out-of-view episode lasts longer than ``max_s``. Every loop
    (direct, plant node, SITL) feeds it each control period.

    Parameters
    ----------
    max_s : float
        Longest allowed episode, s (scenario ``[run] max_out_of_view_s``).
    period_s : float
        Control period, s: each out-of-view sample counts for one period.
    """

    def __init__(self, max_s: float, period_s: float):
        self.max_s, self.h = float(max_s), float(period_s)
        self.total_s = 0.0          # time out of view, s
        self.longest_s = 0.0        # the longest episode so far, s
        self.episodes = 0
        self._since: float | None = None   # start of the current episode, s

    def update(self, t: float, visible: bool) -> str | None:
        """Account the sample at t; return the reason the run is lost, or None."""
        if visible:
            self._since = None
            return None
        if self._since is None:
            self._since = t
            self.episodes += 1
        self.total_s += self.h
        length = t - self._since + self.h
        self.longest_s = max(self.longest_s, length)
        if length > self.max_s + 1e-9:
            return (f"feature out of view for longer than {self.max_s:g} s "
                    f"(since t = {self._since:.3f} s)")
        return None

    def summary(self) -> dict:
        """summary.json entries: time_out_of_view_s, longest_out_of_view_s, out_of_view_episodes,
        max_out_of_view_s."""
        return {"time_out_of_view_s": round(self.total_s, 9), "longest_out_of_view_s": round(self.longest_s, 9),
                "out_of_view_episodes": self.episodes, "max_out_of_view_s": self.max_s}


class PixelNoise:
    """Zero-mean Gaussian pixel noise on the measured feature (the camera's), seeded.

    Parameters
    ----------
    sigma : float
        Standard deviation per pixel coordinate, px (0 = no noise: the measurement is untouched).
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same noise sequence.
    """

    def __init__(self, sigma: float, seed: int = 0):
        self.sigma = float(sigma)
        self._rng = np.random.default_rng(seed)

    def apply(self, meas: Measurement) -> Measurement:
        """The measurement with noise added to its pixel (unchanged if not visible or sigma = 0)."""
        if self.sigma == 0.0 or meas.pixel is None:
            return meas
        return dataclasses.replace(meas, pixel=meas.pixel + self._rng.normal(0.0, self.sigma, 2))

    def apply_packed(self, z: np.ndarray) -> None:
        """``apply`` in place on a packed measurement z (15,): the same draws in the same order."""
        if self.sigma != 0.0 and z[14] >= 0.5:
            z[12:14] += self._rng.normal(0.0, self.sigma, 2)


class PointsTrack:
    """The image of several feature points over a run (variant "partitioned").

    Keeps every ``every``-th step's pixels for ``points.npy`` (steps, n, 2; px; NaN where a point
    is out of view) and fig_points_image.png, and the RMS image error over the points.

    Parameters
    ----------
    points_d : ndarray, shape (n, 2)
        The desired image, px.
    goal : (x, y, z, psi) or None
        The goal pose, NED m and rad, the final pose error is measured against.
    every : int
        Steps between two kept images (10 = 50 Hz at 2 ms).
    """

    def __init__(self, points_d: np.ndarray, goal=None, every: int = 10):
        self.points_d = np.asarray(points_d, float)
        self.goal = goal
        self.every = every
        self.kept: list[np.ndarray] = []
        #: the last recorded (x, y, z, psi), NED m and rad (the loop sets it)
        self.pose: tuple | None = None

    def add(self, k: int, pixels: np.ndarray, visible: np.ndarray) -> float:
        """Account step k; returns the RMS image error over the points, px (NaN if one is out of view)."""
        if k % self.every == 0:
            self.kept.append(np.where(visible[:, None], pixels, np.nan))
        if not visible.all():
            return math.nan
        return math.sqrt(float(np.mean(np.sum((pixels - self.points_d) ** 2, axis=1))))

    def write(self, out_dir: Path, plots: bool) -> None:
        """points.npy, and with ``plots`` fig_points_image.png."""
        a = np.array(self.kept) if self.kept else np.empty((0, len(self.points_d), 2))
        np.save(out_dir / "points.npy", a)
        if plots and len(a):
            write_points_figure(a, self.points_d, out_dir)

    def summary(self) -> dict:
        """summary.json entries: n_points, desired_points_px, goal_pose and final_pose_error
        ([dx, dy, dz] m NED, dpsi rad, last pose minus goal)."""
        out = {"n_points": len(self.points_d), "desired_points_px": self.points_d.tolist()}
        if self.goal is not None:
            out["goal_pose"] = list(self.goal)
            if self.pose is not None:
                d = [float(a - b) for a, b in zip(self.pose, self.goal)]
                out["final_pose_error"] = {"position_m": d[:3], "yaw_rad": d[3]}
        return out


def estimate_quality(theta_hat, camera, points=None) -> dict:
    """How far an estimate theta-hat is from the scenario's TRUE camera (the scenario's side: the
    controller never sees this): ``angle_deg`` between theta-hat and theta_true over the
    estimated entries (38 for one point), up to scale (the issue's metric), and ``rel_error``
    |theta-hat - theta_true| / |theta_true| (n33 = 1 fixed, so the scale counts).

    theta_hat : (38,) or (39,), or the stacked Theta of n points (27 n + 11,) or (27 n + 12,)
    (camera_model, "Several points"); camera : controller.scenario_camera.Camera; points :
    (n, 3) NED m, the true points of a stacked Theta (default: the camera's feature).
    """
    theta_hat = np.asarray(theta_hat, float)
    n = (theta_hat.size - 11) // 27
    free, i33 = cm.points_free(n, 38), cm.points_n33(n)
    pts = camera.feature[None] if points is None else points
    tt = cm.theta_points_from_N(camera.N(True), pts)[free]
    th = cm.points_full(theta_hat, n)
    th = (th / th[i33])[free]
    c = abs(float(th @ tt)) / (float(np.linalg.norm(th)) * float(np.linalg.norm(tt)))
    return {"angle_deg": math.degrees(math.acos(min(1.0, c))),
            "rel_error": float(np.linalg.norm(th - tt) / np.linalg.norm(tt))}


def command_problem(cmd: Command) -> str | None:
    """Return why a command must not be applied (non-finite values), or None."""
    tau = cmd.tau
    if not (math.isfinite(cmd.u) and math.isfinite(tau[0]) and math.isfinite(tau[1])
            and math.isfinite(tau[2])):
        return "controller produced a non-finite command"
    return None


def run_direct(scenario, out_dir: str | Path, progress=None, *, fmu_path: str | Path | None = None,
               plots: bool = True, trajectory: bool = True) -> dict:
    """Run ``scenario`` with the direct transport; write results to ``out_dir``.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
    out_dir : path
    progress : callable(t, image_error_px) or None
        Called about once per simulated second.
    fmu_path : path, optional
        The FMU to run, FMI 2.0 or 3.0 (default: ``fmu_plant.ensure_fmu()``, the FMI 2.0 FMU of
        the cache, built if missing); ``fmi_version`` in the summary says which ran.
    plots, trajectory : bool
        Write the PNG figures / trajectory.csv (summary.json is always written).

    Returns
    -------
    dict
        The summary written to ``out_dir/summary.json``.
    """

    fmu, fmi_version = resolve_fmu(fmu_path)
    h = scenario.period_s
    n_steps = int(round(scenario.duration_s / h))
    rec = RunRecorder(out_dir, scenario.targets, trajectory=trajectory)
    noise = PixelNoise(scenario.pixel_noise_px, scenario.pixel_noise_seed)
    ctrl = make_controller(scenario.controller_cfg)
    true_points = feature_points(scenario.plant_params) if ctrl.theta.size > 39 else None
    q0 = estimate_quality(ctrl.theta, scenario.camera, true_points)
    diverged, reason = False, "completed"
    wall0 = time.perf_counter()
    every = steps_per_second(h)
    delay_steps = int(round(scenario.input_delay_s / h))
    pending: collections.deque = collections.deque()
    view = ViewWatch(scenario.max_out_of_view_s, h)
    points = PointsTrack(scenario.targets.points_d, scenario.goal) if hasattr(ctrl, "step_points") else None
    failure: BaseException | None = None
    try:
        with Plant(fmu, scenario.plant_params) as plant:
            names = plant.output_vector_names
            i_meas = np.array([names.index(n) for n in MEASUREMENT_LAYOUT])
            i_state = np.array([names.index(n) for n in STATE_COLUMNS])
            z, state = np.empty(len(i_meas)), np.empty(len(i_state))
            for k in range(n_steps + 1):
                t = k * h
                y = plant.output_vector()
                y.take(i_meas, out=z)
                y.take(i_state, out=state)
                err_pts = None
                if points is None:
                    bad = packed_divergence_reason(z) or view.update(t, z[14] >= 0.5)
                else:
                    px, depth, vis = plant.features()
                    err_pts = points.add(k, px, vis)
                    bad = packed_divergence_reason(z) or view.update(t, bool(vis.all()))
                cmd = applied = None
                if bad is None:
                    noise.apply_packed(z)
                    cmd = ctrl.step_packed(t, z) if points is None else ctrl.step_points(t, z, px, depth, vis)
                    bad = command_problem(cmd)
                if bad is None:
                    if not pending:
                        pending.extend([cmd] * delay_steps)
                    pending.append(cmd)
                    applied = pending.popleft()
                err = rec.record_state(t, state, applied, ctrl.trace() if cmd is not None else None, err_pts)
                if points is not None:
                    points.pose = (state[0], state[1], state[2], state[8])
                if progress is not None and k % every == 0:
                    progress(t, err)
                if bad:
                    diverged, reason = True, bad
                    break
                if k == n_steps:
                    break
                plant.set_inputs(applied.u, *applied.tau)
                try:
                    plant.do_step(h)
                except FMUError as exc:
                    diverged, reason = True, f"plant rejected the step: {exc}"
                    break
    except FMUError as exc:       # e.g. a parameter the FMU refuses (m <= 0): a bad scenario, not an outcome
        diverged, reason, failure = True, f"plant refused the scenario: {exc}", exc
    except BaseException as exc:  # noqa: BLE001 - record, write what we have, then re-raise
        diverged, failure = True, exc
        reason = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"internal error: {exc!r}"
    finally:
        rec.close()
        if points is not None:
            points.write(Path(out_dir), plots)
    extra = {"transport": "direct", "input_delay_s": delay_steps * h, "pixel_noise_px": noise.sigma, "wall_time_s": time.perf_counter() - wall0,
             "scenario": scenario.name, "controller_variant": scenario.controller_cfg.variant,
             "fmi_version": fmi_version, **view.summary(), **(points.summary() if points is not None else {})}
    q1 = estimate_quality(ctrl.theta, scenario.camera, true_points)
    extra.update(theta_angle_start_deg=q0["angle_deg"], theta_angle_end_deg=q1["angle_deg"],
                 theta_rel_error_start=q0["rel_error"], theta_rel_error_end=q1["rel_error"])
    summary = rec.finish(diverged, reason, extra, plots=plots)
    if failure is not None:
        raise failure
    return summary
