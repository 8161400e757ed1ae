"""The one switch between compiled and interpreted controller math.

Every per-step function of the controller (the chain of eqs. 8-32, the interaction matrix of
eq. 6, the regressor of eq. 37, the two variants' step kernels) is written once, in plain
Python on floats, tuples and small NumPy arrays, and compiled by numba's ``njit`` on first use.
The machine code is cached on disk: the first process pays the compile (measured in
benchmarks/bench_controller.py: ~30 s for all four variants on the 2-core machine), later
processes only load it (~1 s).

Where: ``cache_dir()``, i.e. ``$HELIVS_CACHE_DIR/numba/<digest>`` (default
``~/.cache/helivs/numba/<digest>``, beside the FMU cache), ``<digest>`` being a hash of every
source file of this package. numba itself checks only the file a function is defined in, so a
kernel that inlines a function of another file would otherwise keep running stale machine code
after that file changes; keyed by the digest, any change of the controller's sources compiles
afresh. ``NUMBA_CACHE_DIR``, when set, is used instead, as numba documents.

``NUMBA_DISABLE_JIT=1`` runs the very same functions interpreted, for debugging with pdb or
print; tests/controller/test_jit.py keeps both modes' closed-loop trajectories equal.

The bridge's compiled codec (mavlink_bridge/loopjit.py) uses the same ``njit``; its functions
are all in that one file and call nothing outside it, so numba's own check of that file keeps
its cache fresh.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba
from numba import njit as _njit

_SOURCES = Path(__file__).resolve().parent


def sources_digest() -> str:
    """16 hex digits of SHA-256 over this package's ``*.py`` files (names and contents)."""
    h = hashlib.sha256()
    for p in sorted(_SOURCES.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path | None:
    """The folder of the compiled kernels (module docstring); None when NUMBA_CACHE_DIR is set."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    root = os.environ.get("HELIVS_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME")
                                                      or Path.home() / ".cache") / "helivs"
    return Path(root).expanduser() / "numba" / sources_digest()


_CACHE_DIR = cache_dir()


def njit(fn):
    """Compile ``fn`` (no Python objects, machine code cached in ``cache_dir()``, GIL released).

    numba reads its cache folder when the function is decorated, so it is set for this
    decoration only and the process's numba configuration is left as it was."""
    saved = numba.config.CACHE_DIR
    try:
        if _CACHE_DIR is not None:
            numba.config.CACHE_DIR = str(_CACHE_DIR)
        return _njit(cache=True, nogil=True)(fn)
    finally:
        numba.config.CACHE_DIR = saved
