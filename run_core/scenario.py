"""Scenario files (TOML) -> a :class:`Scenario` (plant parameters + controller configuration).

A scenario file has the sections ``[run]`` (duration_s, period_s), ``[plant]`` (FMU parameter
overrides by modelDescription name), ``[targets]`` (z_bar m NED, psi_bar rad, y_d px),
``[controller]`` (variant, mode and gains), ``[estimator]`` / ``[robust]`` (the options of
controller.config.EstimatorOptions / RobustOptions, by field name) and ``[estimate]`` (how the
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
    ControllerConfig,
    EstimatorOptions,
    Gains,
    RobustOptions,
    Targets,
    VehicleModel,
)
from controller.scenario_camera import Camera, initial_theta
from fmu_plant import PARAMETER_DEFAULTS
from run_core import results

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
_SECTIONS = {"name", "description", "run", "plant", "targets", "controller", "estimator", "robust", "estimate"}
_MATRIX_GAINS = {"K1", "K2", "K5", "K1_rate", "K2_rate"}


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
    Gaussian noise on the measured pixel (std, px; direct transport), 0 = none.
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


def resolve_path(spec: str | Path) -> Path:
    """A TOML path, or a scenario name looked up in ``scenarios/`` (``paper`` -> paper.toml)."""
    p = Path(spec)
    if p.suffix == ".toml" and p.exists():
        return p
    candidate = SCENARIO_DIR / f"{spec}.toml"
    if candidate.exists():
        return candidate
    raise ScenarioError(f"no scenario file {spec!r} (nor {candidate})")


def camera_from_params(params: dict[str, float] | None = None) -> Camera:
    """The true camera and feature as the FMU renders them: FMU parameters (names of
    docs/fmu_variables.md) over the variable table's defaults; ``camera_from_params()`` is the
    paper's camera of Sec. IV. The one place a Camera is built from parameters."""
    p = {**PARAMETER_DEFAULTS, **(params or {})}
    rc = np.array([[p[f"Rc_{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    return Camera(a_u=p["a_u"], a_v=p["a_v"], u0=p["u0"], v0=p["v0"], Rc=rc,
                  tc=np.array([p["tc_x"], p["tc_y"], p["tc_z"]]),
                  feature=np.array([p["feat_x"], p["feat_y"], p["feat_z"]]))


def _options(cls, values: dict, section: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ScenarioError(f"[{section}]: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    return cls(**values)


def _gains(values: dict) -> Gains:
    kw = {}
    for k, v in values.items():
        kw[k] = np.diag(np.broadcast_to(np.asarray(v, float), (2,))) if k in _MATRIX_GAINS else float(v)
    return _options(Gains, kw, "controller")


def build_scenario(doc: dict, source: str = "") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document (see the module docstring)."""

    unknown = set(doc) - _SECTIONS
    if unknown:
        raise ScenarioError(f"unknown top-level key(s) {sorted(unknown)}")
    run = dict(doc.get("run", {}))
    plant = dict(PARAMETER_DEFAULTS)
    bad = set(doc.get("plant", {})) - set(plant)
    if bad:
        raise ScenarioError(f"[plant]: not FMU parameters: {sorted(bad)}")
    plant.update({k: float(v) for k, v in doc.get("plant", {}).items()})
    tg = doc.get("targets", {})
    targets = Targets(z_bar=float(tg.get("z_bar", plant["z0"])), psi_bar=float(tg.get("psi_bar", 0.0)),
                      y_d=np.asarray(tg.get("y_d", (plant["u0"], plant["v0"])), float))
    if not (np.isfinite(targets.y_d).all() and targets.y_d.shape == (2,)
            and math.isfinite(targets.z_bar) and math.isfinite(targets.psi_bar)):
        raise ScenarioError(f"[targets]: need finite z_bar, psi_bar and a 2-vector y_d, got {tg}")
    ctl = dict(doc.get("controller", {}))
    variant = ctl.pop("variant", "paper")
    mode = ctl.pop("mode", "torque")
    estimator = _options(EstimatorOptions, doc.get("estimator", {}), "estimator")
    robust = _options(RobustOptions, doc.get("robust", {}), "robust")
    vehicle = VehicleModel(m=plant["m"], g=plant["g"], I=np.diag([plant["Ixx"], plant["Iyy"], plant["Izz"]]),
                           l1=plant["l1"], l2=plant["l2"], l3=plant["l3"], c1=plant["c1"], c2=plant["c2"])
    camera = camera_from_params(plant)
    est = doc.get("estimate", {})
    theta0 = initial_theta(camera, kind=est.get("error", "true"), frac=float(est.get("magnitude", 0.3)),
                           seed=est.get("seed"), n_params=estimator.n_params)
    cfg = ControllerConfig(variant=variant, mode=mode, theta0=theta0,
                           true_camera=camera if variant == "ibvs-calibrated" else None,
                           vehicle=vehicle, targets=targets, gains=_gains(ctl),
                           estimator=estimator, robust=robust)
    period = float(run.get("period_s", 0.002))
    duration = float(run.get("duration_s", 60.0))
    delay = float(run.get("input_delay_s", 0.0))
    noise = float(run.get("pixel_noise_px", 0.0))
    if not all(math.isfinite(v) for v in (period, duration, delay, noise)) or not (
            period > 0 and duration >= 0 and delay >= 0 and noise >= 0):
        raise ScenarioError(f"[run]: need period_s > 0 and duration_s, input_delay_s, pixel_noise_px >= 0, "
                            f"got {period}, {duration}, {delay}, {noise}")
    unknown = set(run) - {"period_s", "duration_s", "input_delay_s", "pixel_noise_px", "pixel_noise_seed"}
    if unknown:
        raise ScenarioError(f"[run]: unknown field(s) {sorted(unknown)}")
    return Scenario(name=str(doc.get("name", "scenario")), plant_params=plant, controller_cfg=cfg,
                    targets=targets,
                    period_s=period, duration_s=duration, camera=camera, source=source,
                    input_delay_s=delay, pixel_noise_px=noise,
                    pixel_noise_seed=int(run.get("pixel_noise_seed", 0)))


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
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: {exc}") from exc
    for section, values in (overrides or {}).items():
        if isinstance(values, dict):
            doc.setdefault(section, {}).update(values)
        else:
            doc[section] = values
    if duration_s is not None:
        doc.setdefault("run", {})["duration_s"] = duration_s
    return build_scenario(doc, source=str(path))
