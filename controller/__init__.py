"""helivs controller: pure-math adaptive visual servoing of the paper, baselines, robust variant.

``make_controller(cfg) -> Controller`` with ``step(t, meas) -> Command``, ``reset()``,
``diagnostics() -> dict``.  See docs/INTERFACES.md and the module docstrings.
"""
from __future__ import annotations

from .config import (
    STACKED_VARIANTS,
    VARIANTS,
    ControllerConfig,
    EstimatorOptions,
    Gains,
    PartitionedOptions,
    RobustOptions,
    Targets,
    VehicleModel,
)
from .paper import PaperController
from .paper_points import PaperPointsController
from .partitioned import CalibratedPointsController, PartitionedController

#: the variants that are given the true camera (the baselines)
CALIBRATED = ("ibvs-calibrated", "ibvs-calibrated-points")
from .robust import RobustController
from .types import Command, Measurement

__all__ = ["make_controller", "STACKED_VARIANTS", "ControllerConfig", "EstimatorOptions", "Gains", "PartitionedOptions", "RobustOptions",
           "Targets", "VehicleModel", "VARIANTS", "Command", "Measurement"]


def make_controller(cfg: ControllerConfig):
    """Build the controller of ``cfg.variant``.

    Only the CALIBRATED baselines may be given ``cfg.true_camera``; for every other variant it is
    refused (ValueError), so those controllers can only ever see theta0.
    """
    if cfg.variant not in VARIANTS:
        raise ValueError(f"unknown variant {cfg.variant!r}; expected one of {VARIANTS}")
    if cfg.mode not in ("torque", "rate"):
        raise ValueError(f"unknown mode {cfg.mode!r}")
    if cfg.variant not in CALIBRATED and cfg.true_camera is not None:
        raise ValueError(f"variant {cfg.variant!r} must not be given the true camera")
    if cfg.variant == "robust":
        return RobustController(cfg)
    if cfg.variant == "partitioned":
        return PartitionedController(cfg)
    if cfg.variant == "ibvs-calibrated-points":
        return CalibratedPointsController(cfg)
    if cfg.variant in STACKED_VARIANTS:
        return PaperPointsController(cfg)
    return PaperController(cfg)
