"""Build the plant FMU: generate modelDescription.xml + variables_gen.h, compile, zip.

Two FMUs from the same equations (model.c), the same variable table (variables.py) and the
shared FMI glue (fmi_common.c):

- FMI 2.0 (``fmi_version=2``, the default): ``Helicopter.fmu``, glue fmi2_glue.c,
  binary ``binaries/linux64/Helicopter.so``.
- FMI 3.0 (``fmi_version=3``): ``Helicopter3.fmu``, glue fmi3_glue.c, binary
  ``binaries/x86_64-linux/Helicopter.so``, sources described by ``sources/buildDescription.xml``.

Both have modelIdentifier ``Helicopter``; they differ in file name only, so both live in the same
directory. ``build_fmu(out_dir, fmi_version)`` always rebuilds; ``ensure_fmu(fmi_version=v)``
returns that FMU of the current sources from the user's cache (built there once per source
digest); ``ensure_fmu(out_dir, v)`` rebuilds ``out_dir/<name>`` only when it is missing or older
than any input (C sources, variables table, this build code).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from . import codegen

PACKAGE_DIR = Path(__file__).resolve().parent
SRC_DIR = PACKAGE_DIR / "src"
C_SOURCES = ("model.c", "fmi_common.c", "fmi2_glue.c")  # FMI 2.0
C_SOURCES_FMI3 = ("model.c", "fmi_common.c", "fmi3_glue.c")
C_HEADERS = ("model.h", "fmi_common.h")
FMU_NAME = f"{codegen.MODEL_IDENTIFIER}.fmu"  # FMI 2.0
FMU3_NAME = f"{codegen.MODEL_IDENTIFIER}3.fmu"  # FMI 3.0
FMI_VERSIONS = (2, 3)

CFLAGS = [
    "-shared",
    "-fPIC",
    "-O2",
    "-std=c99",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-pedantic",
    "-fvisibility=hidden",  # export the fmi2* / fmi3* API only (FMIx_Export = visibility default)
    "-fno-fast-math",
]

__all__ = [
    "build_fmu",
    "ensure_fmu",
    "fmu_file_name",
    "fmi_version_of",
    "cache_dir",
    "sources_digest",
    "fmi_headers_dir",
    "inputs_of_build",
    "BuildError",
]


class BuildError(RuntimeError):
    """The C compiler failed (its output is in the message)."""


def fmi_headers_dir() -> Path:
    """The FMI 2.0 and 3.0 headers shipped with FMPy (fmpy/c-code)."""
    import fmpy

    d = Path(fmpy.__file__).resolve().parent / "c-code"
    for h in ("fmi2Functions.h", "fmi3Functions.h"):
        if not (d / h).is_file():
            raise BuildError(f"FMI headers not found in {d} ({h})")
    return d


def _check_version(fmi_version: int) -> int:
    if fmi_version not in FMI_VERSIONS:
        raise ValueError(f"fmi_version must be 2 or 3, not {fmi_version!r}")
    return int(fmi_version)


def fmu_file_name(fmi_version: int = 2) -> str:
    """``Helicopter.fmu`` (FMI 2.0) or ``Helicopter3.fmu`` (FMI 3.0)."""
    return FMU_NAME if _check_version(fmi_version) == 2 else FMU3_NAME


def fmi_version_of(fmu_path: str | os.PathLike[str]) -> int:
    """2 or 3: the ``fmiVersion`` of the FMU's modelDescription.xml (read from the zip, nothing
    extracted or loaded). Raises ValueError for a file that is not an FMI 2.0 / 3.0 FMU."""
    import xml.etree.ElementTree as ET

    try:
        with zipfile.ZipFile(fmu_path) as zf:
            root = ET.fromstring(zf.read("modelDescription.xml"))
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError) as exc:
        raise ValueError(f"{fmu_path}: not an FMU ({exc})") from None
    v = str(root.get("fmiVersion", ""))
    if v.startswith("2."):
        return 2
    if v.startswith("3."):
        return 3
    raise ValueError(f"{fmu_path}: fmiVersion {v!r} (expected 2.0 or 3.0)")


def inputs_of_build() -> list[Path]:
    """Every file whose change must trigger a rebuild."""
    files = [p for p in SRC_DIR.iterdir() if p.is_file() and p.suffix in (".c", ".h")]
    files += [PACKAGE_DIR / n for n in ("variables.py", "codegen.py", "build.py")]
    return sorted(files)


def _compiler() -> str:
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return cand
    raise BuildError("no C compiler found (set CC, or install gcc)")


def _platform_dir(fmi_version: int = 2) -> str:
    import platform

    if fmi_version == 3:  # FMI 3.0 platform tuple <arch>-<sys>
        arch = {"AMD64": "x86_64", "arm64": "aarch64"}.get(platform.machine(), platform.machine())
        system = "linux" if sys.platform.startswith("linux") else {"darwin": "darwin"}.get(sys.platform, "windows")
        return f"{arch}-{system}"
    if sys.platform.startswith("linux"):
        return "linux64" if platform.machine() in ("x86_64", "AMD64", "aarch64") else "linux32"
    if sys.platform == "darwin":
        return "darwin64"
    return "win64"


def _shared_ext() -> str:
    return {"darwin": ".dylib", "win32": ".dll"}.get(sys.platform, ".so")


def build_fmu(out_dir: str | os.PathLike[str] = "build", fmi_version: int = 2) -> Path:
    """Compile the C sources with the system C compiler and write ``out_dir/Helicopter.fmu``
    (``fmi_version=2``) or ``out_dir/Helicopter3.fmu`` (``fmi_version=3``).

    Returns the path of the FMU. Raises :class:`BuildError` if the compiler fails.
    """
    v = _check_version(fmi_version)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    name = fmu_file_name(v)
    fmu_path = out / name
    sources = C_SOURCES if v == 2 else C_SOURCES_FMI3
    md = codegen.model_description([*sources]) if v == 2 else codegen.model_description_fmi3()
    header = codegen.c_header()
    binary_name = codegen.MODEL_IDENTIFIER + _shared_ext()

    with tempfile.TemporaryDirectory(prefix="helicopter_fmu_") as tmp_s:
        tmp = Path(tmp_s)
        gen = tmp / "gen"
        gen.mkdir()
        (gen / "variables_gen.h").write_text(header)
        so = tmp / binary_name
        cmd = [
            _compiler(),
            *CFLAGS,
            f"-I{gen}",
            f"-I{SRC_DIR}",
            f"-I{fmi_headers_dir()}",
            *(str(SRC_DIR / s) for s in sources),
            "-o",
            str(so),
            "-lm",
        ]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise BuildError(f"C compilation failed ({' '.join(cmd)}):\n{res.stdout}{res.stderr}")

        # zip into a temporary file first so that a concurrent reader never sees half an FMU
        part = out / (name + f".part{os.getpid()}")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", md)
            zf.write(so, f"binaries/{_platform_dir(v)}/{binary_name}")
            for s in (*sources, *C_HEADERS):
                zf.write(SRC_DIR / s, f"sources/{s}")
            zf.writestr("sources/variables_gen.h", header)
            if v == 3:
                zf.writestr("sources/buildDescription.xml", codegen.build_description_fmi3([*sources]))
            zf.writestr(
                "documentation/README.txt",
                f"Helicopter plant FMU (helivs), FMI {v}.0. Variables: docs/fmu_variables.md of the\n"
                f"helivs repository{' (FMI 3.0: docs/fmi3.md)' if v == 3 else ''}. Rebuild from "
                f"sources/: cc -shared -fPIC -std=c99\n-I<FMI {v}.0 headers> -Isources "
                + " ".join(f"sources/{s}" for s in sources)
                + " -lm\n",
            )
        os.replace(part, fmu_path)
    return fmu_path


#: Environment variable naming the cache folder (default ``$XDG_CACHE_HOME/helivs`` or
#: ``~/.cache/helivs``).
CACHE_ENV = "HELIVS_CACHE_DIR"


def cache_dir() -> Path:
    """The folder runs build their FMU into (``$HELIVS_CACHE_DIR``, else the XDG cache)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "helivs"


def _fmi_headers() -> list[Path]:
    """The FMI 2.0 and 3.0 headers the glue compiles against (fmi2*.h, fmi3*.h of FMPy)."""
    d = fmi_headers_dir()
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix == ".h" and p.name[:4] in ("fmi2", "fmi3"))


def sources_digest() -> str:
    """SHA-256 (hex) of every input of the build (names and contents: model.c, fmi_common.c/.h,
    fmi2_glue.c, fmi3_glue.c, ..., the variable table and this build code) and the FMI 2.0 and
    3.0 headers used. One digest for both FMI versions: their file names differ
    (:func:`fmu_file_name`), so both live in the same cache folder."""
    h = hashlib.sha256()
    for p in inputs_of_build() + _fmi_headers():
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def ensure_fmu(out_dir: str | os.PathLike[str] | None = None, fmi_version: int = 2) -> Path:
    """The FMU of the current sources (``Helicopter.fmu`` for FMI 2.0, ``Helicopter3.fmu`` for
    FMI 3.0), built if needed; returns its path.

    ``out_dir`` None (what every run uses): ``cache_dir()/fmu/<digest>/<name>``, keyed by
    :func:`sources_digest`, so it is built once per version of the sources and never in the
    current directory. With ``out_dir``: ``out_dir/<name>``, rebuilt when missing or older than
    a source.
    """
    name = fmu_file_name(fmi_version)
    if out_dir is None:
        fmu_path = cache_dir() / "fmu" / sources_digest()[:20] / name
        return fmu_path if fmu_path.is_file() else build_fmu(fmu_path.parent, fmi_version)
    fmu_path = Path(out_dir).resolve() / name
    if fmu_path.is_file():
        t = fmu_path.stat().st_mtime
        if all(p.stat().st_mtime <= t for p in inputs_of_build()):
            return fmu_path
    return build_fmu(out_dir, fmi_version)
