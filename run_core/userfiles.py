"""Reading a file the user named, with every way it can fail explained in one line."""
from __future__ import annotations

from pathlib import Path

__all__ = ["read_user_file"]


def read_user_file(path: str | Path, what: str, error: type[Exception]) -> bytes:
    """The bytes of ``path``; ``error(f"{what}: <why>")`` if it is missing, a directory, not
    readable or cannot be read (``what`` names the file for the user, e.g. "signing key file 'k'")."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise error(f"{what}: no such file") from None
    except IsADirectoryError:
        raise error(f"{what}: is a directory") from None
    except PermissionError:
        raise error(f"{what}: not readable (permission denied)") from None
    except OSError as exc:
        raise error(f"{what}: cannot be read ({exc.strerror or exc})") from None
