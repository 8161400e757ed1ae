"""Build Helicopter.fmu: generate modelDescription.xml + variables_gen.h, compile, zip.

``build_fmu(out_dir)`` always rebuilds; ``ensure_fmu(out_dir)`` rebuilds only when the FMU is
missing or older than any input (C sources, variables table, this build code).
"""

from __future__ import annotations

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
C_SOURCES = ("model.c", "fmi2_glue.c")
C_HEADERS = ("model.h",)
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

__all__ = ["build_fmu", "ensure_fmu", "fmi_headers_dir", "inputs_of_build", "BuildError"]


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
                "-Isources sources/model.c sources/fmi2_glue.c -lm\n",
            )
        os.replace(part, fmu_path)
    return fmu_path


def ensure_fmu(out_dir: str | os.PathLike[str] = "build") -> Path:
    """Return ``out_dir/Helicopter.fmu``, building it if missing or older than its sources."""
    fmu_path = Path(out_dir).resolve() / FMU_NAME
    if fmu_path.is_file():
        t = fmu_path.stat().st_mtime
        if all(p.stat().st_mtime <= t for p in inputs_of_build()):
            return fmu_path
    return build_fmu(out_dir)
