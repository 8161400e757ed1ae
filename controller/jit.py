"""The one switch between compiled and interpreted controller math.

Every per-step function of the controller (the chain of eqs. 8-32, the interaction matrix of
eq. 6, the regressor of eq. 37, the two variants' step kernels) is written once, in plain
Python on floats, tuples and small NumPy arrays, and compiled by numba's ``njit`` on first use.
``cache=True`` stores the machine code next to the sources (or, where that folder is read-only,
in numba's user cache, ``NUMBA_CACHE_DIR``): the first process on a machine pays the compile
(measured in benchmarks/bench_controller.py: a few seconds), later processes only load it.

``NUMBA_DISABLE_JIT=1`` runs the very same functions interpreted, for debugging with pdb or
print; tests/controller/test_jit.py keeps both modes' closed-loop trajectories identical.
"""
from __future__ import annotations

from numba import njit as _njit


def njit(fn):
    """Compile ``fn`` (no Python objects, machine code cached on disk, GIL released)."""
    return _njit(cache=True, nogil=True)(fn)
