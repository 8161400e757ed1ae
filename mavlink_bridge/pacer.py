"""The real-time schedule of a run loop: step k starts at wall time t0 + t_k / K.

:class:`RealtimePacer` waits for each step's start while serving the link, measures how late it
was, and (``slip_after_s``) moves the whole schedule instead of racing to catch up when a step is
very late: the simulated world pauses rather than fast-forwards. Its :meth:`stats` are the
``realtime`` entry of summary.json.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

__all__ = ["RealtimePacer"]


class RealtimePacer:
    """Pace steps of period ``h`` [s, simulation] at ``speed`` simulation s per wall s.

    Parameters
    ----------
    h : float
        Control period, s of simulation time.
    speed : float
        Speed factor K (1 = real time).
    slip_after_s : float or None
        A step later than this (simulation s) shifts the schedule by its lateness; None = always
        catch up.
    serve : callable(timeout_s) -> None
        Called with the time left while waiting (the link is served, not slept on).
    """

    def __init__(self, h: float, speed: float, slip_after_s: float | None, serve: Callable[[float], None]):
        self.h, self.speed, self.slip_after_s, self.serve = h, speed, slip_after_s, serve
        self.start: float | None = None     # wall clock of t = 0 (moves when the schedule slips), s
        self.lateness: list[float] = []     # per step, wall s
        self.step_starts: list[float] = []  # wall clock of each step's start, s
        self.slips: list[tuple[float, float]] = []   # (t [s], wall-clock slip [s])

    def begin(self, wall: float | None = None) -> float:
        """Start the schedule now (or at ``wall``); returns the wall clock of t = 0."""
        self.start = time.perf_counter() if wall is None else wall
        return self.start

    def wait(self, t: float) -> float:
        """Serve until the start of the step of simulation time ``t``; returns its lateness, s."""
        deadline = self.start + t / self.speed
        while (left := deadline - time.perf_counter()) > 0:
            self.serve(left)
        late = -left
        self.lateness.append(late)
        self.step_starts.append(time.perf_counter())
        if self.slip_after_s is not None and late > self.slip_after_s / self.speed:
            self.start += late          # do not race to catch up: slip the schedule
            self.slips.append((t, late))
        return late

    def stats(self) -> dict | None:
        """Achieved rate and speed, lateness, interval jitter, overruns, slips (None if never paced)."""
        if not self.lateness:
            return None
        h, speed = self.h, self.speed
        late = np.asarray(self.lateness) * 1e6
        starts = np.asarray(self.step_starts)
        span_s = starts[-1] - starts[0]     # first to last step start
        jit = np.diff(starts) * 1e6 - h / speed * 1e6   # step interval minus its nominal h / speed, us
        return {
            "speed": speed,
            "achieved_rate_hz": (len(late) - 1) / span_s if len(late) > 1 else None,
            "achieved_speed": (len(late) - 1) * h / span_s if len(late) > 1 else None,
            "lateness_us": {"median": float(np.median(late)), "p99": float(np.percentile(late, 99)),
                            "max": float(late.max())},
            "interval_jitter_us": ({"std": float(jit.std()), "p50_abs": float(np.median(np.abs(jit))),
                                    "p99_abs": float(np.percentile(np.abs(jit), 99)),
                                    "max_abs": float(np.abs(jit).max())} if jit.size else None),
            "overruns": int((late > h / speed * 1e6).sum()),
            "slips": len(self.slips), "slipped_wall_s": float(sum(s for _, s in self.slips)),
            "largest_slip": (None if not self.slips else
                             {"t_s": max(self.slips, key=lambda x: x[1])[0],
                              "wall_s": max(s for _, s in self.slips)}),
        }
