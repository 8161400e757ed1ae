"""The one strict-JSON writer: atomic (write a temporary file, then rename) and NaN-free.

Every JSON document helivs writes (summary.json, hil_report.json, stability.json, controller
statistics, campaign manifests) goes through :func:`write_json`, so a reader never sees a half
file and never meets the non-standard ``NaN``/``Infinity`` tokens.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["write_json", "json_default", "strict"]


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays, complex numbers and paths."""
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, complex):
        return [o.real, o.imag]
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def strict(x: Any) -> Any:
    """``x`` with every NaN/inf float replaced by None, recursively (strict JSON has neither)."""
    if isinstance(x, dict):
        return {k: strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [strict(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_json(path: str | Path, doc: Any, *, indent: int | None = 2, default=json_default) -> Path:
    """Write ``doc`` to ``path`` as strict JSON, atomically; return the path.

    NaN and inf become null (see :func:`strict`); numpy values are converted (``default``:
    the ``json.dumps`` fallback for other types). The document goes
    to ``path.<pid>.tmp`` first and is renamed over ``path``, so readers see the old or the new
    file, never a partial one.
    """
    path = Path(path)
    text = json.dumps(strict(doc), indent=indent, allow_nan=False, default=default) + "\n"
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
