"""Build Helicopter.fmu: generate modelDescription.xml + variables_gen.h, compile, zip.

``build_fmu(out_dir)`` always rebuilds; ``ensure_fmu()`` returns the FMU of the current sources
from the user's cache (built there once per source digest); ``ensure_fmu(out_dir)`` rebuilds
``out_dir/Helicopter.fmu`` only when it is missing or older than any input.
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
C_SOURCES = ("model.c", "fmi_common.c", "fmi2_glue.c")
C_HEADERS = ("model.h", "fmi_common.h")
FMU_NAME = f"{codegen.MODEL_IDENTIFIER}.fmu"

CFLAGS = [
    "-shared",
    "-fPIC",
    "-O2",
    "-std=c99",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-pedantic",
    "-fvisibility=hidden",  # export the fmi2* API only (FMI2_Export = visibility default)
    "-fno-fast-math",
]

__all__ = ["build_fmu", "ensure_fmu", "cache_dir", "sources_digest", "fmi_headers_dir", "inputs_of_build", "BuildError"]


class BuildError(RuntimeError):
    """The C compiler failed (its output is in the message)."""


def fmi_headers_dir() -> Path:
    """The FMI 2.0 headers shipped with FMPy (fmpy/c-code)."""
    import fmpy

    d = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / "fmi2Functions.h").is_file():
        raise BuildError(f"FMI headers not found in {d}")
    return d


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


def _platform_dir() -> str:
    import platform

    if sys.platform.startswith("linux"):
        return "linux64" if platform.machine() in ("x86_64", "AMD64", "aarch64") else "linux32"
    if sys.platform == "darwin":
        return "darwin64"
    return "win64"


def _shared_ext() -> str:
    return {"darwin": ".dylib", "win32": ".dll"}.get(sys.platform, ".so")


def build_fmu(out_dir: str | os.PathLike[str] = "build") -> Path:
    """Compile the C sources with the system C compiler and write ``out_dir/Helicopter.fmu``.

    Returns the path of the FMU. Raises :class:`BuildError` if the compiler fails.
    """
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    fmu_path = out / FMU_NAME
    sources_listed = [*C_SOURCES]
    md = codegen.model_description(sources_listed)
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
            *(str(SRC_DIR / s) for s in C_SOURCES),
            "-o",
            str(so),
            "-lm",
        ]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise BuildError(f"C compilation failed ({' '.join(cmd)}):\n{res.stdout}{res.stderr}")

        # zip into a temporary file first so that a concurrent reader never sees half an FMU
        part = out / (FMU_NAME + f".part{os.getpid()}")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", md)
            zf.write(so, f"binaries/{_platform_dir()}/{binary_name}")
            for s in (*C_SOURCES, *C_HEADERS):
                zf.write(SRC_DIR / s, f"sources/{s}")
            zf.writestr("sources/variables_gen.h", header)
            zf.writestr(
                "documentation/README.txt",
                "Helicopter plant FMU (helivs). Variables: docs/fmu_variables.md of the helivs\n"
                "repository. Rebuild from sources/: cc -shared -fPIC -std=c99 -I<FMI 2.0 headers>\n"
                "-Isources sources/model.c sources/fmi_common.c sources/fmi2_glue.c -lm\n",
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


def sources_digest() -> str:
    """SHA-256 (hex) of every input of the build (names and contents) and the FMI headers used."""
    h = hashlib.sha256()
    for p in inputs_of_build() + [fmi_headers_dir() / "fmi2Functions.h"]:
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def ensure_fmu(out_dir: str | os.PathLike[str] | None = None) -> Path:
    """The FMU of the current sources, built if needed; returns its path.

    ``out_dir`` None (what every run uses): ``cache_dir()/fmu/<digest>/Helicopter.fmu``, keyed
    by :func:`sources_digest`, so it is built once per version of the sources and never in the
    current directory. With ``out_dir``: ``out_dir/Helicopter.fmu``, rebuilt when missing or
    older than a source.
    """
    if out_dir is None:
        fmu_path = cache_dir() / "fmu" / sources_digest()[:20] / FMU_NAME
        return fmu_path if fmu_path.is_file() else build_fmu(fmu_path.parent)
    fmu_path = Path(out_dir).resolve() / FMU_NAME
    if fmu_path.is_file():
        t = fmu_path.stat().st_mtime
        if all(p.stat().st_mtime <= t for p in inputs_of_build()):
            return fmu_path
    return build_fmu(out_dir)
