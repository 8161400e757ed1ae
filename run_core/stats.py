"""Bounded-memory statistics of per-step quantities (timings, ages) for runs of any length.

:class:`Samples` keeps exact streaming counts (n, max, min, sum, Welford mean and variance) and a
fixed-size reservoir (uniform sample, Algorithm R, seeded: the same sequence gives the same
result) for quantiles. Up to ``capacity`` values it holds every value, so its median, percentiles,
mean and standard deviation are exactly numpy's over the full list (the figures of a 60 s run at
500 Hz are the same as before); beyond that the quantiles are estimates from the reservoir and
mean / std come from the streaming sums. Memory: ``capacity`` float64s, allocated once.

:class:`BoundedLog` is a list of events that keeps the first ``capacity`` entries and counts the
rest.
"""
from __future__ import annotations

import math
import random

import numpy as np

#: values a Samples holds exactly (2^16: a 131 s run at 500 Hz); 512 KiB each
DEFAULT_CAPACITY = 1 << 16


class Samples:
    """Streaming statistics of a sequence of floats with a bounded reservoir for quantiles.

    Parameters
    ----------
    capacity : int
        Reservoir size: the quantiles are exact up to this many values.
    seed : int
        Seed of the reservoir's replacement choices.
    """

    __slots__ = ("capacity", "n", "max", "min", "_mean", "_m2", "_buf", "_rng")

    def __init__(self, capacity: int = DEFAULT_CAPACITY, seed: int = 0):
        self.capacity = int(capacity)
        self.n = 0
        self.max = -math.inf
        self.min = math.inf
        self._mean = 0.0
        self._m2 = 0.0
        self._buf = np.empty(self.capacity, dtype=float)
        self._rng = random.Random(seed)

    def __len__(self) -> int:
        return self.n

    def __bool__(self) -> bool:
        return self.n > 0

    def add(self, x: float) -> None:
        """Add one value."""
        x = float(x)
        n = self.n
        if n < self.capacity:
            self._buf[n] = x
        else:
            j = self._rng.randrange(n + 1)
            if j < self.capacity:
                self._buf[j] = x
        self.n = n + 1
        if x > self.max:
            self.max = x
        if x < self.min:
            self.min = x
        d = x - self._mean                 # Welford
        self._mean += d / self.n
        self._m2 += d * (x - self._mean)

    @property
    def exact(self) -> bool:
        """True while every value is held (quantiles, mean and std are exact)."""
        return self.n <= self.capacity

    def values(self) -> np.ndarray:
        """The held values (all of them while :attr:`exact`, else the reservoir), in no fixed order."""
        return self._buf[:min(self.n, self.capacity)]

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.values(), q))

    def median(self) -> float:
        return float(np.median(self.values()))

    def mean(self) -> float:
        return float(self.values().mean()) if self.exact else self._mean

    def std(self) -> float:
        """Population standard deviation (numpy's ``std``)."""
        return float(self.values().std()) if self.exact else math.sqrt(self._m2 / self.n)

    def abs_percentile(self, q: float) -> float:
        return float(np.percentile(np.abs(self.values()), q))

    def abs_median(self) -> float:
        return float(np.median(np.abs(self.values())))

    @property
    def abs_max(self) -> float:
        return max(abs(self.max), abs(self.min))


class BoundedLog(list):
    """A list that keeps its first ``capacity`` appended items and counts the rest (``dropped``)."""

    def __init__(self, capacity: int = 1000):
        super().__init__()
        self.capacity = capacity
        self.dropped = 0

    def append(self, item) -> None:
        if len(self) < self.capacity:
            super().append(item)
        else:
            self.dropped += 1
