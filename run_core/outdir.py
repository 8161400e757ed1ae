"""Result folders: checked before a run starts, one run per folder.

:func:`prepare_out_dir` turns a ``--out DIR`` into a folder a run can write to, or raises
:class:`OutputDirError` (a path that is a file, lies under a file, or cannot be created or
written) before anything has run.
"""
from __future__ import annotations

import os
from pathlib import Path

#: The file every result folder helivs makes carries (what ``--force`` is allowed to clear).
MARKER = ".helivs-run"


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


def _make(p: Path, opt: str) -> None:
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".helivs-write-test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except PermissionError:
        raise OutputDirError(f"{opt} {p}: not writable (permission denied)") from None
    except OSError as exc:
        raise OutputDirError(f"{opt} {p}: cannot be created or written ({exc.strerror or exc})") from None


def prepare_out_dir(path: str | Path, opt: str = "--out", *, marker: bool = True) -> Path:
    """Create ``path`` (parents too) and check it can be written; return it as a Path.

    Raises OutputDirError naming ``opt`` and the path when it is a file, lies under a file, or
    cannot be created or written (a read-only parent or folder). ``marker``: write
    :data:`MARKER` (a result folder of one run) in it.
    """
    p = Path(path)
    _check_path(p, opt)
    _make(p, opt)
    if marker:
        (p / MARKER).write_text("a helivs result folder (helivs --force may clear it)\n")
    return p
