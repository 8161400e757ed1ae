"""Scenario files (TOML) -> a :class:`Scenario` (plant parameters + controller configuration).

A scenario file has the sections ``[run]`` (duration_s, period_s), ``[plant]`` (FMU parameter
overrides by modelDescription name), ``[targets]`` (z_bar m NED, psi_bar rad, y_d px),
``[controller]`` (variant, mode and gains), ``[estimator]`` / ``[robust]`` / ``[partitioned]`` (the
options of controller.config.EstimatorOptions / RobustOptions / PartitionedOptions, by field name)
and ``[estimate]`` (how the
initial estimate theta0 is built from the true camera: error, magnitude, seed). See
``scenarios/paper.toml``.

The true camera and feature are taken from the plant parameters, so the controller's "30 % off"
is relative to the very camera the FMU renders.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller import (
    CALIBRATED,
    STACKED_VARIANTS,
    ControllerConfig,
    EstimatorOptions,
    Gains,
    PartitionedOptions,
    RobustOptions,
    Targets,
    VehicleModel,
)
from controller.backstepping import euler_to_R
from controller.camera_model import project
from controller.scenario_camera import Camera, initial_theta, initial_theta_points
from fmu_plant import PARAMETER_DEFAULTS
from fmu_plant.variables import FEATURE_POSITION_NAMES
from run_core import results
from run_core.schema import problems_text, scenario_problems
from run_core.userfiles import read_user_file

#: The shipped scenarios: package data of run_core (``run_core/scenarios/*.toml``; the repository's
#: top-level ``scenarios/`` is a symbolic link to it), so they are found by name from a wheel too.
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
_MATRIX_GAINS = {"K1", "K2", "K5", "K1_rate", "K2_rate"}
#: Default of ``[run] max_out_of_view_s``, s: longer than the 2.1 s the robust variant needs to
#: bring the feature back from an image-edge start (docs/controller.md, "Loss of view").
DEFAULT_MAX_OUT_OF_VIEW_S = 5.0


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or names an unknown field."""


@dataclass
class Scenario:
    """One run's configuration.

    name : str; plant_params : FMU parameter name -> value (complete: defaults filled in);
    controller_cfg : controller.ControllerConfig; targets : run_core.results.Targets;
    period_s : control period, s; duration_s : simulated time, s; camera : the true camera;
    input_delay_s : pure delay added between controller and plant inputs, s (rounded to whole
    control periods; 0 = none), for delay-margin checks; pixel_noise_px, pixel_noise_seed :
    Gaussian noise on the measured pixel (std, px; direct transport), 0 = none;
    max_out_of_view_s : how long the feature may stay out of view without a break before the
    run is called lost, s (run_core.direct.ViewWatch); goal : (x, y, z, psi) NED m, rad, the
    pose whose image the variant "partitioned" servoes to, or None.
    """

    name: str
    plant_params: dict[str, float]
    controller_cfg: ControllerConfig
    targets: results.Targets
    period_s: float
    duration_s: float
    camera: Camera
    source: str = ""
    input_delay_s: float = 0.0
    pixel_noise_px: float = 0.0
    pixel_noise_seed: int = 0
    max_out_of_view_s: float = DEFAULT_MAX_OUT_OF_VIEW_S
    goal: tuple[float, float, float, float] | None = None


def scenario_names() -> list[str]:
    """The shipped scenarios' names (``scenarios/*.toml``)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def resolve_path(spec: str | Path) -> Path:
    """A scenario file path, or a shipped scenario's name (``paper`` -> scenarios/paper.toml).

    A bare name (no ``.toml``, no folder) is looked up among the shipped scenarios first; anything
    else must be an existing regular file. Raises ScenarioError naming what is wrong.
    """
    p = Path(spec)
    bare = p.suffix != ".toml" and p.name == str(spec)
    candidate = SCENARIO_DIR / f"{spec}.toml"
    if bare and candidate.is_file():
        return candidate
    if p.is_file():
        return p
    if p.is_dir():
        raise ScenarioError(f"{spec}: is a directory, not a scenario file")
    if p.exists():
        raise ScenarioError(f"{spec}: not a regular file")
    raise ScenarioError(f"no scenario file {str(spec)!r}: give a path to a .toml file or the name of "
                        f"a shipped one: {', '.join(scenario_names())} (in {SCENARIO_DIR})")


def estimate_camera(camera: Camera, est: dict) -> Camera:
    """The camera the initial estimate is built on (``[estimate]`` mount_roll_deg, mount_pitch_deg,
    mount_yaw_deg; default 0): the true mount is rotated by R = Rz(yaw) Ry(pitch) Rx(roll) (body
    axes) from this one, Rc_true = R Rc_est, so Rc_est = R^T Rc_true (tc and the intrinsics as true)."""
    angles = [math.radians(float(est.get(f"mount_{a}_deg", 0.0))) for a in ("roll", "pitch", "yaw")]
    if not any(angles):
        return camera
    return dataclasses.replace(camera, Rc=euler_to_R(*angles).T @ camera.Rc)


def camera_from_params(params: dict[str, float] | None = None) -> Camera:
    """The true camera and feature as the FMU renders them: FMU parameters (names of
    docs/fmu_variables.md) over the variable table's defaults; ``camera_from_params()`` is the
    paper's camera of Sec. IV. The one place a Camera is built from parameters."""
    p = {**PARAMETER_DEFAULTS, **(params or {})}
    rc = np.array([[p[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    return Camera(a_u=p["a_u"], a_v=p["a_v"], u0=p["u0"], v0=p["v0"], Rc=rc,
                  tc=np.array([p["tc_x"], p["tc_y"], p["tc_z"]]),
                  feature=np.array([p["feat_x"], p["feat_y"], p["feat_z"]]))


def feature_points(params: dict[str, float]) -> np.ndarray:
    """NED positions (n_features, 3), m, of the FMU's active feature points (parameters
    feat_x/y/z and feat_k_x/y/z, docs/fmu.md "Several feature points")."""
    p = {**PARAMETER_DEFAULTS, **params}
    n = int(p.get("n_features", 1))
    return np.array([[p[name] for name in FEATURE_POSITION_NAMES[k]] for k in range(n)])


def goal_image(camera: Camera, points: np.ndarray, goal, image_size: tuple[float, float],
               source: str = "") -> np.ndarray:
    """The desired image (n, 2), px: the points seen by the true camera from the level goal pose
    ``goal`` = [x, y, z, psi] (NED m, rad), as a picture taken there ("teach by showing"; the
    controller gets the pixels, never the camera). Raises ScenarioError when a point would be
    behind the camera or outside the ``image_size`` = (width, height) px image from there."""
    x, y, z, psi = (float(v) for v in goal)
    R, xi, N = euler_to_R(0.0, 0.0, psi), np.array([x, y, z]), camera.N()
    pixels = []
    for k, pt in enumerate(points, start=1):
        pixel, depth = project(N, pt, R, xi)
        u, v = pixel if depth > 0 else (math.nan, math.nan)
        if not (0 <= u < image_size[0] and 0 <= v < image_size[1]):
            where = f"{source}: " if source else ""
            raise ScenarioError(f"{where}targets.goal: feature point {k} is not in the image from the goal "
                                f"pose {list(goal)} (pixel {u:.1f}, {v:.1f}); move the goal or the points")
        pixels.append((u, v))
    return np.array(pixels)


def _gains(values: dict) -> Gains:
    kw = {}
    for k, v in values.items():
        kw[k] = np.diag(np.broadcast_to(np.asarray(v, float), (2,))) if k in _MATRIX_GAINS else float(v)
    return Gains(**kw)


def check_document(doc, source: str = "") -> None:
    """Raise ScenarioError listing every problem of a parsed scenario document (run_core.schema:
    every section, key, type, enum value and range), or return when there is none."""
    problems = scenario_problems(doc)
    if problems:
        raise ScenarioError(problems_text(problems, source))


def build_scenario(doc: dict, source: str = "") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document (see the module docstring).

    The document is checked first (:func:`check_document`): one ScenarioError lists every problem.
    """
    check_document(doc, source)
    run = dict(doc.get("run", {}))
    plant = dict(PARAMETER_DEFAULTS)
    plant.update({k: float(v) for k, v in doc.get("plant", {}).items()})
    tg = doc.get("targets", {})
    camera = camera_from_params(plant)
    targets = Targets(z_bar=float(tg.get("z_bar", plant["z0"])), psi_bar=float(tg.get("psi_bar", 0.0)),
                      y_d=np.asarray(tg.get("y_d", (plant["u0"], plant["v0"])), float))
    if "goal" in tg:
        points_d = goal_image(camera, feature_points(plant), tg["goal"],
                              (plant["img_width"], plant["img_height"]), source)
        targets = dataclasses.replace(targets, points_d=points_d, y_d=points_d.mean(axis=0))
    ctl = dict(doc.get("controller", {}))
    variant = ctl.pop("variant", "paper")
    mode = ctl.pop("mode", "torque")
    estimator = EstimatorOptions(**doc.get("estimator", {}))
    robust = RobustOptions(**doc.get("robust", {}))
    partitioned = PartitionedOptions(**doc.get("partitioned", {}))
    vehicle = VehicleModel(m=plant["m"], g=plant["g"], I=np.diag([plant["Ixx"], plant["Iyy"], plant["Izz"]]),
                           l1=plant["l1"], l2=plant["l2"], l3=plant["l3"], c1=plant["c1"], c2=plant["c2"])
    est = doc.get("estimate", {})
    kw = dict(kind=est.get("error", "true"), frac=float(est.get("magnitude", 0.3)), seed=est.get("seed"),
              n_params=estimator.n_params)
    if variant in STACKED_VARIANTS:          # one shared camera, every point's products
        theta0 = initial_theta_points(estimate_camera(camera, est), feature_points(plant), **kw)
    else:
        theta0 = initial_theta(estimate_camera(camera, est), **kw)
    cfg = ControllerConfig(variant=variant, mode=mode, theta0=theta0,
                           true_camera=camera if variant in CALIBRATED else None,
                           vehicle=vehicle, targets=targets, gains=_gains(ctl),
                           estimator=estimator, robust=robust, partitioned=partitioned)
    period = float(run.get("period_s", 0.002))
    duration = float(run.get("duration_s", 60.0))
    delay = float(run.get("input_delay_s", 0.0))
    noise = float(run.get("pixel_noise_px", 0.0))
    return Scenario(name=str(doc.get("name", "scenario")), plant_params=plant, controller_cfg=cfg,
                    targets=targets,
                    period_s=period, duration_s=duration, camera=camera, source=source,
                    input_delay_s=delay, pixel_noise_px=noise,
                    pixel_noise_seed=int(run.get("pixel_noise_seed", 0)),
                    max_out_of_view_s=float(run.get("max_out_of_view_s", DEFAULT_MAX_OUT_OF_VIEW_S)),
                    goal=tuple(float(v) for v in tg["goal"]) if "goal" in tg else None)


def read_document(path: str | Path) -> dict:
    """Parse a TOML file (UTF-8); every way it can fail (missing, a directory, unreadable, not
    UTF-8, not TOML) is a ScenarioError naming the file."""
    path = Path(path)
    raw = read_user_file(path, str(path), ScenarioError)
    try:
        text = raw.decode("utf-8")
        return tomllib.loads(text)
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {exc.start}); TOML files are UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None


def load_scenario(spec: str | Path | None = None, duration_s: float | None = None,
                  overrides: dict | None = None) -> Scenario:
    """Load a scenario by path or name (default ``paper``).

    Parameters
    ----------
    spec : path or name, optional
    duration_s : float, optional
        Overrides ``[run].duration_s``.
    overrides : dict, optional
        Section -> {key: value} merged over the file (e.g. ``{"estimate": {"seed": 3}}``).
    """
    path = resolve_path(spec or "paper")
    doc = read_document(path)
    for section, values in (overrides or {}).items():
        if isinstance(values, dict) and isinstance(doc.get(section, {}), dict):
            doc.setdefault(section, {}).update(values)
        else:
            doc[section] = values
    if duration_s is not None:
        run = doc.setdefault("run", {})
        if isinstance(run, dict):
            run["duration_s"] = duration_s
    return build_scenario(doc, source=str(path))
