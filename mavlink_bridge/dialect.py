"""The helivs MAVLink dialect: generated with pymavlink's mavgen at first use, then cached.

``dialects/helivs.xml`` includes ``common.xml``.  :func:`load` runs mavgen (Python 3, MAVLink 2.0
wire protocol) into a cache directory and imports the result.  The cache file name carries a hash of
every input (our XML, the included pymavlink XML files, the pymavlink version), so a changed input
regenerates and the same inputs always give the same module.  Generation writes into a private
temporary directory and publishes with an atomic ``os.replace``: two processes starting at once
both generate identical text and neither can import a half-written file.  The compiled code object
is cached beside it (marshal, per interpreter cache tag, published the same way), because the
1.7 MB module takes ~0.25 s to compile and PYTHONDONTWRITEBYTECODE may forbid __pycache__.

Cache directory: ``$HELIVS_CACHE_DIR/mavlink`` if set, else ``$XDG_CACHE_HOME/helivs/mavlink``,
else ``~/.cache/helivs/mavlink``.

Stock tools (``mavlogdump.py``, ``mavloss.py``, MAVProxy) find a dialect the way pymavlink's
``mavutil.set_dialect`` does: the module ``pymavlink.dialects.v20.<name>``, chosen by
``--dialect NAME`` or ``$MAVLINK_DIALECT``, with ``$MAVLINK20`` set for the MAVLink 2 modules.
:func:`install` (``helivs dialect --install``) writes the generated module there as
``helivs.py`` (with its XML beside it, as pymavlink ships its own); :data:`ENV_ROUTE` is the
environment that selects it.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import marshal
import os
import re
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

import pymavlink
from pymavlink.generator import mavgen, mavparse

DIALECT_XML = Path(__file__).with_name("dialects") / "helivs.xml"
_PYMAVLINK_XML_DIR = Path(pymavlink.__file__).parent / "dialects" / "v20"
_INCLUDE_RE = re.compile(r"<include>\s*([^<\s]+)\s*</include>")
_lock = threading.Lock()
_module: ModuleType | None = None


def cache_dir() -> Path:
    """Directory of generated dialect modules (see module docstring)."""
    if os.environ.get("HELIVS_CACHE_DIR"):
        return Path(os.environ["HELIVS_CACHE_DIR"]) / "mavlink"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "helivs" / "mavlink"


def _xml_inputs() -> dict[str, bytes]:
    """Our XML and, recursively, the pymavlink XML files it includes: {file name: bytes}."""
    files: dict[str, bytes] = {DIALECT_XML.name: DIALECT_XML.read_bytes()}
    todo = [files[DIALECT_XML.name]]
    while todo:
        for name in _INCLUDE_RE.findall(todo.pop().decode()):
            if name not in files:
                files[name] = (_PYMAVLINK_XML_DIR / name).read_bytes()
                todo.append(files[name])
    return files


def _digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256(getattr(pymavlink, "__version__", "").encode())
    h.update(Path(mavgen.__file__).read_bytes())
    for name in sorted(files):
        h.update(name.encode() + b"\0" + files[name] + b"\0")
    return h.hexdigest()[:16]


def _generate(target: Path, files: dict[str, bytes]) -> None:
    """Run mavgen in a private directory and publish ``target`` atomically."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".gen-") as tmp:
        for name, data in files.items():
            Path(tmp, name).write_bytes(data)
        out = Path(tmp, target.name)
        opts = mavgen.Opts(str(out), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3",
                           validate=True)
        log = io.StringIO()
        with contextlib.redirect_stdout(log):
            ok = mavgen.mavgen(opts, [str(Path(tmp, DIALECT_XML.name))])
        if not ok or not out.exists():
            raise RuntimeError(f"mavgen failed for {DIALECT_XML}:\n{log.getvalue()}")
        os.replace(out, target)


def _code(source: Path):
    """The compiled code of ``source``, from (or else into) its marshal cache."""
    cached = source.with_name(f"{source.stem}.{sys.implementation.cache_tag}.code")
    if cached.exists():
        try:
            return marshal.loads(cached.read_bytes())
        except (EOFError, ValueError, TypeError):
            pass                                  # unreadable: compile again and replace it
    code = compile(source.read_bytes(), str(source), "exec")
    with tempfile.NamedTemporaryFile(dir=source.parent, prefix=".code-", delete=False) as tmp:
        tmp.write(marshal.dumps(code))
    os.replace(tmp.name, cached)
    return code


def load() -> ModuleType:
    """Return the generated dialect module (generated on first use, then imported once).

    Returns
    -------
    module
        A mavgen Python module: ``MAVLink`` class, ``MAVLink_*_message`` classes, enums as
        module constants (``MAV_TYPE_ONBOARD_CONTROLLER``, ``MAVLINK_MSG_ID_IMAGE_FEATURES``, ...).
    """
    global _module
    with _lock:
        if _module is not None:
            return _module
        files = _xml_inputs()
        name = f"helivs_mavlink_{_digest(files)}"
        target = cache_dir() / f"{name}.py"
        if not target.exists():
            _generate(target, files)
        module = ModuleType(name)
        module.__file__ = str(target)
        sys.modules[name] = module
        exec(_code(target), module.__dict__)  # noqa: S102 - our own generated, hash-named module
        _module = module
        return module


#: the environment with which pymavlink's tools use the installed dialect
ENV_ROUTE = {"MAVLINK20": "1", "MAVLINK_DIALECT": "helivs"}
INSTALLED_NAME = "helivs"


def install_dir() -> Path:
    """Where pymavlink looks for MAVLink 2 dialect modules: ``<pymavlink>/dialects/v20``."""
    return _PYMAVLINK_XML_DIR


def install(target: str | Path | None = None) -> Path:
    """Write the generated dialect as ``helivs.py`` (and ``helivs.xml``) into ``target``
    (default :func:`install_dir`), atomically; returns the module's path. The module is the one
    :func:`load` uses, byte for byte; only its name differs (pymavlink imports it as
    ``pymavlink.dialects.v20.helivs``)."""
    load()
    directory = Path(target) if target is not None else install_dir()
    source = Path(_module.__file__)
    out = directory / f"{INSTALLED_NAME}.py"
    for src, dst in ((source, out), (DIALECT_XML, directory / f"{INSTALLED_NAME}.xml")):
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".helivs-", delete=False) as tmp:
            tmp.write(src.read_bytes())
        os.replace(tmp.name, dst)
    return out


def installed() -> bool:
    """True when :func:`install_dir` holds the module of the current dialect."""
    load()
    out = install_dir() / f"{INSTALLED_NAME}.py"
    return out.exists() and out.read_bytes() == Path(_module.__file__).read_bytes()


def clear_cache() -> None:
    """Delete the cache directory (tests use it to check regeneration)."""
    shutil.rmtree(cache_dir(), ignore_errors=True)


def read_tlog(path: str | Path) -> list:
    """Every message of a tlog (8-byte big-endian us time + frame), decoded with this dialect.

    Parameters
    ----------
    path : path
        A ``link.tlog`` / ``controller.tlog`` written by the bridge (or any MAVLink 2 tlog).

    Returns
    -------
    list of pymavlink messages, in file order.
    """
    from pymavlink import mavutil

    saved, mavutil.mavlink = mavutil.mavlink, load()
    try:
        log, out = mavutil.mavlink_connection(str(path)), []
        while (m := log.recv_match()) is not None:
            out.append(m)
        return out
    finally:
        mavutil.mavlink = saved
