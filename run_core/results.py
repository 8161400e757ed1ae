"""Run results: ``trajectory.npy`` streamed in blocks, ``trajectory.csv``, ``summary.json``, figures.

The recorder is transport-agnostic: the direct loop and the MAVLink plant node both feed it
one row per control period. Rows go into a block of ``BLOCK_ROWS`` rows in memory (no
formatting on the loop); each full block is appended to ``trajectory.npy`` (float64, the
``COLUMNS`` order) and the file's header is rewritten to count it, so the file is a valid
``.npy`` after every block: a killed process loses at most the rows of the block being filled
(``BLOCK_ROWS`` = 64 rows = 0.128 s of a 2 ms run, 13 KB) and never leaves a half row.
Why 64: the MAVLink plant node writes a row while the controller computes the next step, and a
64-row block (24 us) fits in that time; a 256-row one (44 us hot, ~160 us in the loop) stalled
one lockstep step in 256 and made over a third of the round trip's slowest 1 %.
``finish`` appends the last partial block, always writes the summary, then exports
``trajectory.csv`` from the binary file (the same rows, ``%r`` = shortest exact decimal,
bit-for-bit round trip). ``read_trajectory`` reads either file.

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
_I_IMG_U, _I_IMG_V, _I_VISIBLE, _I_Z = (COLUMNS.index(c) for c in ("img_u", "img_v", "visible", "z"))


#: Rows held for the figures (6.5 MB); longer runs are decimated by 2 each time it fills up.
PLOT_ROWS = 1 << 15

#: Rows of one block of trajectory.npy (module docstring: what a hard crash can lose).
BLOCK_ROWS = 64

#: Bytes of the .npy header (format 1.0, padded): fixed, so it can be rewritten in place.
_NPY_HEADER_BYTES = 128
_NPY_MAGIC = b"\x93NUMPY\x01\x00" + (_NPY_HEADER_BYTES - 10).to_bytes(2, "little")


class TrajectoryFile:
    """``trajectory.npy`` (rows of ``ncols`` float64) appended one block at a time; the header
    is rewritten after each block so the file on disk is always a valid .npy of the rows so far."""

    def __init__(self, path: Path, ncols: int):
        self.path, self.ncols, self.rows = Path(path), ncols, 0
        self._f = open(self.path, "wb")
        self._fd = self._f.fileno()
        self._header()

    def header(self, rows: int) -> bytes:
        """The .npy 1.0 header of ``rows`` rows, byte for byte what
        ``numpy.lib.format.write_array_header_1_0`` writes, padded to ``_NPY_HEADER_BYTES``."""
        body = "{'descr': '<f8', 'fortran_order': False, 'shape': (%d, %d), }" % (rows, self.ncols)
        pad = _NPY_HEADER_BYTES - 10 - len(body) - 1
        if pad < 0:                                      # cannot happen below 1e80 rows
            raise RuntimeError(f"npy header of {len(body) + 11} bytes")
        return _NPY_MAGIC + (body + " " * pad + "\n").encode("latin1")

    def _header(self) -> None:
        os.pwrite(self._fd, self.header(self.rows), 0)

    def append(self, block: np.ndarray) -> None:
        """Append rows (n, ncols), then count them in the header (two ``pwrite`` calls: the OS
        has the rows before the header counts them)."""
        os.pwrite(self._fd, np.ascontiguousarray(block, dtype="<f8").tobytes(),
                  _NPY_HEADER_BYTES + 8 * self.ncols * self.rows)
        self.rows += len(block)
        self._header()

    def close(self) -> None:
        """Flush to disk and close (idempotent)."""
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def export_csv(npy_path: str | Path, csv_path: str | Path, columns=COLUMNS) -> int:
    """Write the rows of a trajectory.npy as trajectory.csv (header line + one line per row).

    Returns the number of rows. The values are written as ``%r`` (shortest exact decimal).
    """
    data = np.load(npy_path, mmap_mode="r")
    fmt = ",".join(["%r"] * len(columns)) + "\n"
    with open(csv_path, "w", encoding="ascii", newline="\n") as f:
        f.write(",".join(columns) + "\n")
        for i in range(0, len(data), 4096):
            f.write("".join([fmt % tuple(r) for r in data[i:i + 4096].tolist()]))
        f.flush()
        os.fsync(f.fileno())
    return len(data)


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
        Created if missing. Receives ``trajectory.npy`` while the run goes, ``trajectory.csv``
        at :meth:`close`, and ``summary.json`` and PNGs at :meth:`finish`.
    targets : Targets
        What the run is scored against.
    trajectory : bool
        False: no trajectory files (e.g. for campaigns); the summary and figures are the same.
    plot_rows : int
        Rows held for the figures (module docstring).
    """

    def __init__(self, out_dir: str | Path, targets: Targets, trajectory: bool = True,
                 plot_rows: int = PLOT_ROWS):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.targets = targets
        self._yd = (float(targets.y_d[0]), float(targets.y_d[1]))
        self._file = TrajectoryFile(self.out_dir / "trajectory.npy", len(COLUMNS)) if trajectory else None
        self._block = np.empty((BLOCK_ROWS, len(COLUMNS)))
        self._in_block = 0                  # rows of _block in use
        self._plot = np.empty((max(2, plot_rows), len(COLUMNS)))   # rows for the figures
        self._held = 0                      # rows of _plot in use: those with k % stride == 0
        self._stride = 1
        self._count = 0                     # rows recorded
        self._first_t: float | None = None
        self._last: np.ndarray | None = None     # the last row (a view into the block until it is flushed)
        self._last_above_1px: float | None = None
        self._first_after_above: float | None = None   # t of the first row after the last >= 1 px
        self._max_dz = 0.0

    def record(self, t: float, outputs: dict, command: Command | None, diag: dict | tuple | None,
               image_error: float | None = None) -> float:
        """Append one row from the plant outputs by name; returns the image error |y - y_d| in px
        (NaN if not visible; ``image_error`` as in :meth:`record_state`)."""
        return self.record_state(t, [outputs[c] for c in STATE_COLUMNS], command, diag, image_error)

    def record_state(self, t: float, state, command: Command | None, diag: dict | tuple | None,
                     image_error: float | None = None) -> float:
        """``record`` with the plant outputs as a sequence in STATE_COLUMNS order (16,).

        ``image_error`` (px) replaces |y - y_d| of the one feature as the row's image_error_px
        (several points: their RMS error, NaN while one is out of view)."""
        row = self._block[self._in_block]
        row[0] = t
        row[1:17] = state
        if command is None:
            row[17:21] = math.nan
        else:
            row[17] = command.u
            row[18:21] = command.tau
        row[22:26] = diag_row(diag)
        if image_error is not None:
            err = image_error
        else:
            err = (math.hypot(row[_I_IMG_U] - self._yd[0], row[_I_IMG_V] - self._yd[1])
                   if row[_I_VISIBLE] > 0.5 else math.nan)
        row[21] = err
        dz = abs(row[_I_Z] - self.targets.z_bar)
        self._in_block += 1
        self._count += 1
        self._last = row
        if self._in_block == BLOCK_ROWS:
            self._flush_block()
        if self._first_t is None:
            self._first_t = float(t)
        if not err < 1.0:          # NaN (not visible) counts as not converged
            self._last_above_1px = t
            self._first_after_above = None
        elif self._first_after_above is None:
            self._first_after_above = float(t)
        if dz > self._max_dz:
            self._max_dz = float(dz)
        return err

    def _flush_block(self) -> None:
        """Hand the filled rows of the block to the file and to the figures' rows."""
        rows = self._block[:self._in_block]
        if self._file is not None:
            self._file.append(rows)
        k = np.arange(self._count - self._in_block, self._count)   # the rows' indices
        while True:
            sel = rows[k % self._stride == 0]
            if self._held + len(sel) <= len(self._plot):
                break
            half = self._plot[:self._held:2].copy()     # full: keep every other row, hold half as often
            self._plot[:len(half)] = half
            self._held, self._stride = len(half), 2 * self._stride
        self._plot[self._held:self._held + len(sel)] = sel
        self._held += len(sel)
        self._last = rows[-1].copy()        # the block is about to be reused
        self._in_block = 0

    def plot_rows(self) -> np.ndarray:
        """The rows the figures are drawn from (every row up to ``plot_rows``; always the last)."""
        if self._in_block:
            self._flush_block()
        rows = self._plot[:self._held]
        if self._count and (self._count - 1) % self._stride:
            rows = np.vstack([rows, np.asarray(self._last, dtype=float)])
        return rows

    def close(self) -> None:
        """Append the last rows and close trajectory.npy (idempotent)."""
        self.plot_rows()                # flushes the partial block
        if self._file is not None:
            self._file.close()

    def summary(self, diverged: bool, reason: str, extra: dict | None = None) -> dict:
        """The run's figures of merit (see README, summary.json)."""
        if self._last is None:
            base = {"final_image_error_px": None, "time_to_1px_s": None, "max_abs_height_error_m": None,
                    "final_yaw_rad": None, "final_position_ned_m": None, "sim_time_s": 0.0, "steps": 0}
        else:
            last = tuple(float(v) for v in self._last)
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
        """Close trajectory.npy, write ``summary.json``, export trajectory.csv (written aside and
        renamed, so an interrupted export leaves no partial file), draw the figures; return the
        summary."""
        self.close()
        summary = self.summary(diverged, reason, extra)
        write_json(self.out_dir / "summary.json", summary)
        if self._file is not None:
            part = self.out_dir / "trajectory.csv.part"
            export_csv(self._file.path, part)
            os.replace(part, self.out_dir / "trajectory.csv")
        if plots and self._count:
            write_figures(self.plot_rows(), COLUMNS, self.targets, self.out_dir)
        return summary


def read_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trajectory written by :class:`RunRecorder`: column name -> float array.

    ``path`` is trajectory.npy (read directly; after a hard crash: the complete blocks) or
    trajectory.csv (rows of the wrong width, a final line cut by a crash, are skipped; a file
    with only the header gives arrays of length 0).
    """
    path = Path(path)
    if path.suffix == ".npy":
        a = np.load(path)
        return {c: a[:, i].copy() for i, c in enumerate(COLUMNS)}
    lines = path.read_text(encoding="ascii").splitlines()
    header = tuple(lines[0].split(",")) if lines else COLUMNS
    rows = [ln.split(",") for ln in lines[1:]]
    a = np.array([r for r in rows if len(r) == len(header)], dtype=float).reshape(-1, len(header))
    return {c: a[:, i] for i, c in enumerate(header)}
