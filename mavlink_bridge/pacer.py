"""The real-time schedule of a run loop: step k starts at wall time t0 + t_k / K.

:class:`RealtimePacer` waits for each step's start while serving the link, measures how late it
was, and (``slip_after_s``) moves the whole schedule instead of racing to catch up when a step is
very late: the simulated world pauses rather than fast-forwards. Its :meth:`stats` are the
``realtime`` entry of summary.json. Its memory is bounded (streaming statistics,
:mod:`run_core.stats`): exact for runs up to 2^16 steps, estimated quantiles beyond.
"""
from __future__ import annotations

import time
from collections.abc import Callable

from run_core.stats import Samples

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
        self.lateness = Samples()           # per step, wall us
        self.jitter = Samples()             # per step after the first: interval - h / speed, us
        self.first_start: float | None = None   # wall clock of the first / last step start, s
        self.last_start: float | None = None
        self.last_late = 0.0                # lateness of the newest step, wall s
        self.overruns = 0                   # steps later than one period
        self.slips = 0
        self.slipped_wall_s = 0.0
        self.largest_slip: tuple[float, float] | None = None   # (t [s], wall-clock slip [s])
        self._nominal_us = h / speed * 1e6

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
        now = time.perf_counter()
        late_us = late * 1e6
        self.lateness.add(late_us)
        if late_us > self._nominal_us:
            self.overruns += 1
        if self.last_start is not None:
            self.jitter.add((now - self.last_start) * 1e6 - self._nominal_us)
        else:
            self.first_start = now
        self.last_start, self.last_late = now, late
        if self.slip_after_s is not None and late > self.slip_after_s / self.speed:
            self.start += late          # do not race to catch up: slip the schedule
            self.slips += 1
            self.slipped_wall_s += late
            if self.largest_slip is None or late > self.largest_slip[1]:
                self.largest_slip = (t, late)
        return late

    def stats(self) -> dict | None:
        """Achieved rate and speed, lateness, interval jitter, overruns, slips (None if never paced)."""
        late, jit = self.lateness, self.jitter
        if not late:
            return None
        n = late.n
        span_s = self.last_start - self.first_start     # first to last step start
        return {
            "speed": self.speed,
            "achieved_rate_hz": (n - 1) / span_s if n > 1 else None,
            "achieved_speed": (n - 1) * self.h / span_s if n > 1 else None,
            "lateness_us": {"median": late.median(), "p99": late.percentile(99), "max": late.max},
            "interval_jitter_us": ({"std": jit.std(), "p50_abs": jit.abs_median(),
                                    "p99_abs": jit.abs_percentile(99), "max_abs": jit.abs_max}
                                   if jit else None),
            "overruns": self.overruns,
            "slips": self.slips, "slipped_wall_s": float(self.slipped_wall_s),
            "largest_slip": (None if self.largest_slip is None else
                             {"t_s": self.largest_slip[0], "wall_s": self.largest_slip[1]}),
        }
