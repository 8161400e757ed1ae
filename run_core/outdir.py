"""Result folders: checked before a run starts, one run per folder, never an earlier run's
results overwritten or mixed with a new run's.

- :func:`fresh_out_dir` makes the default folder of a run, new each time:
  ``runs/<name>-<YYYYmmdd-HHMMSS>`` (``-2``, ``-3``, ... if that exists already).
- :func:`prepare_out_dir` takes an explicit ``--out DIR``: created if missing; refused when it
  already holds anything, unless ``force``, which first clears it, and only if it is a helivs
  result folder (it has :data:`MARKER` or a summary.json, trajectory.csv or hil_report.json), so
  ``--force`` never wipes a folder helivs did not make. Also refused: a path that is a file, lies
  under a file, or cannot be created or written (a read-only parent or folder).

Every refusal is an :class:`OutputDirError` (exit status 2) raised before anything has run.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

#: The file every result folder helivs makes carries (what ``--force`` is allowed to clear).
MARKER = ".helivs-run"
#: Files that also identify a result folder of helivs (older ones, made before the marker).
RESULT_FILES = ("summary.json", "trajectory.csv", "hil_report.json")


class OutputDirError(ValueError):
    """A result folder that cannot be used: the user's to fix (another --out, --force)."""


def _check_path(p: Path, opt: str) -> None:
    if p.exists() and not p.is_dir():
        raise OutputDirError(f"{opt} {p}: exists and is not a directory")
    for parent in p.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputDirError(f"{opt} {p}: {parent} is a file, not a directory")
            break


def _writable(p: Path, opt: str) -> None:
    try:
        probe = p / f".helivs-write-test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except PermissionError:
        raise OutputDirError(f"{opt} {p}: not writable (permission denied)") from None
    except OSError as exc:
        raise OutputDirError(f"{opt} {p}: cannot be written ({exc.strerror or exc})") from None


def _mkdir(p: Path, opt: str, exist_ok: bool = True) -> None:
    try:
        p.mkdir(parents=True, exist_ok=exist_ok)
    except FileExistsError:
        raise
    except PermissionError:
        raise OutputDirError(f"{opt} {p}: not writable (permission denied)") from None
    except OSError as exc:
        raise OutputDirError(f"{opt} {p}: cannot be created ({exc.strerror or exc})") from None


def is_result_folder(p: Path) -> bool:
    """Whether ``p`` is a folder helivs wrote a run into."""
    return (p / MARKER).is_file() or any((p / f).is_file() for f in RESULT_FILES)


def _clear(p: Path, opt: str) -> None:
    if not is_result_folder(p):
        raise OutputDirError(f"{opt} {p}: --force clears only a helivs result folder (one with {MARKER}, "
                             f"summary.json, trajectory.csv or hil_report.json); this one is not: "
                             f"choose another --out or empty it yourself")
    try:
        for child in p.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    except OSError as exc:
        raise OutputDirError(f"{opt} {p}: could not be cleared ({exc.strerror or exc})") from None


def _mark(p: Path) -> None:
    (p / MARKER).write_text("a helivs result folder: one run's outputs (helivs --force may clear it)\n")


def prepare_out_dir(path: str | Path, opt: str = "--out", *, force: bool = False, marker: bool = True,
                    allow_existing: bool = False) -> Path:
    """Make ``path`` ready for one run's outputs; return it as a Path (see the module docstring).

    force : clear a non-empty result folder first (instead of refusing it).
    marker : write :data:`MARKER` (False for folders that are not one run's, e.g. ``--plots``).
    allow_existing : keep what is there (folders of figures or JSON files that are meant to be
        rewritten, such as ``helivs stability --plots``).
    """
    p = Path(path)
    _check_path(p, opt)
    if p.is_dir() and not allow_existing and any(p.iterdir()):
        if not force:
            raise OutputDirError(f"{opt} {p}: not empty (an earlier run's results?); choose a new folder, "
                                 f"leave --out out for a fresh one, or add --force to clear it first")
        _clear(p, opt)
    _mkdir(p, opt)
    _writable(p, opt)
    if marker:
        _mark(p)
    return p


def fresh_out_dir(root: str | Path, name: str, opt: str = "--out") -> Path:
    """A new, empty result folder ``root/name-YYYYmmdd-HHMMSS`` (``-2``, ``-3``, ... when taken)."""
    root = Path(root)
    _check_path(root, opt)
    _mkdir(root, opt)
    base = f"{name.replace('/', '_')}-{time.strftime('%Y%m%d-%H%M%S')}"
    for n in range(1, 10_000):
        p = root / (base if n == 1 else f"{base}-{n}")
        try:
            _mkdir(p, opt, exist_ok=False)
        except FileExistsError:
            continue
        _writable(p, opt)
        _mark(p)
        return p
    raise OutputDirError(f"{opt}: no free folder name {root / base}-N")
