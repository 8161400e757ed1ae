"""Run results: streamed ``trajectory.csv``, ``summary.json`` and the paper's figures.

The recorder is transport-agnostic: the direct loop and the MAVLink plant node both feed it
one row per control period. The CSV is line-buffered: every row reaches the OS as one whole
line when it is recorded, so a killed process loses no recorded row (and leaves no half line);
``finish`` always writes the summary.

Memory is bounded whatever the run's length: the summary's figures are kept as streaming values
(last row, time to 1 px, height error), and the rows the figures are drawn from sit in a
fixed-size array of ``PLOT_ROWS`` rows. A run with more rows keeps every 2nd, then every 4th, ...
row (and always the last), so the figures of runs up to ``PLOT_ROWS`` rows (a 65 s run at 500 Hz)
are drawn from every row, as before, and longer runs from at least ``PLOT_ROWS / 2`` of them.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from controller.config import Targets
from controller.types import Command
from run_core.jsonio import write_json
from run_core.plots import write_figures

#: Plant outputs written to the trajectory, FMU variable names (see docs/fmu_variables.md).
STATE_COLUMNS = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r",
                 "img_u", "img_v", "depth", "visible")
#: Controller inputs to the plant (FMU input names).
INPUT_COLUMNS = ("u", "tau_x", "tau_y", "tau_z")
#: Controller diagnostics (NaN when the controller side did not report them).
DIAG_COLUMNS = ("theta_hat_norm", "e_norm", "e1_u", "e1_v")
COLUMNS = ("t",) + STATE_COLUMNS + INPUT_COLUMNS + ("image_error_px",) + DIAG_COLUMNS


#: Rows held for the figures (6.5 MB); longer runs are decimated by 2 each time it fills up.
PLOT_ROWS = 1 << 15

#: One CSV row: %r of a float is its shortest exact decimal form (round-trips bit for bit).
_ROW_FORMAT = ",".join(["%r"] * len(COLUMNS)) + "\n"


def convergence_verdict(first_max_px: float, last_max_px: float, diverged: bool) -> str:
    """The project's one trend criterion on the image error of a short run.

    "converges": not diverged and the largest error over the last window is below half the
    largest over the first; "diverges": diverged, or the last window is worse than the first;
    otherwise "inconclusive". (Used by the stability cross-checks and the HIL rehearsal.)
    """
    if not diverged and last_max_px < 0.5 * first_max_px:
        return "converges"
    if diverged or last_max_px > first_max_px:
        return "diverges"
    return "inconclusive"


def diag_row(diag: dict | tuple | None) -> tuple[float, float, float, float]:
    """Map controller diagnostics onto ``DIAG_COLUMNS`` (NaN where absent).

    ``diag`` is a ``diagnostics()`` dict, or already the 4-tuple of a controller's ``trace()``.
    """
    if not diag:
        return (math.nan,) * 4
    if isinstance(diag, tuple):
        return diag
    e1 = diag.get("e1")
    e1u, e1v = (float(e1[0]), float(e1[1])) if e1 is not None else (math.nan, math.nan)
    return (float(diag.get("theta_hat_norm", math.nan)), float(diag.get("e_norm", math.nan)), e1u, e1v)


class RunRecorder:
    """Stream a run to ``out_dir`` and summarise it.

    Parameters
    ----------
    out_dir : path
        Created if missing. Receives ``trajectory.csv`` now and ``summary.json`` and PNGs at
        :meth:`finish`.
    targets : Targets
        What the run is scored against.
    trajectory : bool
        False: no trajectory.csv (e.g. for campaigns); the summary and figures are the same.
    plot_rows : int
        Rows held for the figures (module docstring).
    """

    def __init__(self, out_dir: str | Path, targets: Targets, trajectory: bool = True,
                 plot_rows: int = PLOT_ROWS):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.targets = targets
        self._csv = None
        if trajectory:
            self._csv = open(self.out_dir / "trajectory.csv", "w", encoding="ascii", newline="\n",
                             buffering=1)
            self._csv.write(",".join(COLUMNS) + "\n")
        self._plot = np.empty((max(2, plot_rows), len(COLUMNS)))   # rows for the figures
        self._held = 0                      # rows of _plot in use
        self._stride = 1                    # row k is held when k % stride == 0
        self._count = 0                     # rows recorded
        self._first_t: float | None = None
        self._last: tuple[float, ...] | None = None
        self._last_above_1px: float | None = None
        self._first_after_above: float | None = None   # t of the first row after the last >= 1 px
        self._max_dz = 0.0

    def record(self, t: float, outputs: dict, command: Command | None, diag: dict | tuple | None) -> float:
        """Append one row; returns the image error |y - y_d| in px (NaN if not visible)."""
        visible = outputs["visible"] > 0.5
        err = (math.hypot(outputs["img_u"] - self.targets.y_d[0], outputs["img_v"] - self.targets.y_d[1])
               if visible else math.nan)
        if command is None:
            inputs = (math.nan,) * 4
        else:
            inputs = (command.u, command.tau[0], command.tau[1], command.tau[2])
        row = ((float(t),) + tuple([float(outputs[c]) for c in STATE_COLUMNS])
               + tuple([float(v) for v in inputs]) + (err,) + tuple(map(float, diag_row(diag))))
        if self._csv is not None:
            self._csv.write(_ROW_FORMAT % row)
        self._hold(row)
        if not err < 1.0:          # NaN (not visible) counts as not converged
            self._last_above_1px = t
            self._first_after_above = None
        elif self._first_after_above is None:
            self._first_after_above = row[0]
        self._max_dz = max(self._max_dz, abs(outputs["z"] - self.targets.z_bar))
        return err

    def _hold(self, row: tuple[float, ...]) -> None:
        k, self._count = self._count, self._count + 1
        if self._first_t is None:
            self._first_t = row[0]
        self._last = row
        if k % self._stride:
            return
        if self._held == len(self._plot):   # full: keep every other row, hold half as often
            half = self._plot[::2].copy()
            self._plot[:len(half)] = half
            self._held, self._stride = len(half), 2 * self._stride
            if k % self._stride:
                return
        self._plot[self._held] = row
        self._held += 1

    def plot_rows(self) -> np.ndarray:
        """The rows the figures are drawn from (every row up to ``plot_rows``; always the last)."""
        rows = self._plot[:self._held]
        if self._count and (self._count - 1) % self._stride:
            rows = np.vstack([rows, np.asarray(self._last, dtype=float)])
        return rows

    def close(self) -> None:
        """Flush and close the CSV (idempotent)."""
        if self._csv is not None and not self._csv.closed:
            self._csv.flush()
            os.fsync(self._csv.fileno())
            self._csv.close()

    def summary(self, diverged: bool, reason: str, extra: dict | None = None) -> dict:
        """The run's figures of merit (see README, summary.json)."""
        if self._last is None:
            base = {"final_image_error_px": None, "time_to_1px_s": None, "max_abs_height_error_m": None,
                    "final_yaw_rad": None, "final_position_ned_m": None, "sim_time_s": 0.0, "steps": 0}
        else:
            last = self._last
            col = {c: i for i, c in enumerate(COLUMNS)}
            final_err = last[col["image_error_px"]]
            ttp = None
            if final_err < 1.0:
                ttp = self._first_t if self._last_above_1px is None else self._first_after_above
            base = {
                "final_image_error_px": None if math.isnan(final_err) else final_err,
                "time_to_1px_s": ttp,
                "max_abs_height_error_m": self._max_dz,
                "final_yaw_rad": last[col["psi"]],
                "final_position_ned_m": [last[col["x"]], last[col["y"]], last[col["z"]]],
                "sim_time_s": last[0],
                "steps": self._count - 1,
            }
        base.update({"diverged": bool(diverged), "reason": reason})
        base.update(extra or {})
        return base

    def finish(self, diverged: bool, reason: str, extra: dict | None = None, plots: bool = True) -> dict:
        """Close the CSV, write ``summary.json`` (and the figures); return the summary."""
        self.close()
        summary = self.summary(diverged, reason, extra)
        write_json(self.out_dir / "summary.json", summary)
        if plots and self._count:
            write_figures(self.plot_rows(), COLUMNS, self.targets, self.out_dir)
        return summary


def read_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``trajectory.csv`` written by :class:`RunRecorder`: column name -> float array.

    Rows of the wrong width (a final line cut by a crash) are skipped; a file with only the
    header gives arrays of length 0.
    """
    lines = Path(path).read_text(encoding="ascii").splitlines()
    header = tuple(lines[0].split(",")) if lines else COLUMNS
    rows = [ln.split(",") for ln in lines[1:]]
    a = np.array([r for r in rows if len(r) == len(header)], dtype=float).reshape(-1, len(header))
    return {c: a[:, i] for i, c in enumerate(header)}
