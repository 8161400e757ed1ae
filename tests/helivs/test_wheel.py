"""Packaging a user can trust: a wheel built from this tree, installed into a fresh venv, runs
`helivs run` (the shipped scenarios and campaigns are package data, the FMU is built from the
packaged C sources) from outside the source tree, and the tests that do not need the source tree
pass against it.

The wheel is built with `pip wheel --no-deps .` (build isolation: pip fetches setuptools and
wheel from the package index). The fresh venv gets the wheel alone (`--no-deps --no-index`); the
dependencies come from this interpreter's site-packages through a .pth file (their .pth files are
not processed, so an editable install of helivs there stays invisible), so the test needs no
download beyond the build backend."""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"                # a clean copy: no build/ or egg-info of a developer's tree
    shutil.copytree(REPO, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", "runs", ".pytest_cache"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src], timeout=600)
    [wheel] = (tmp / "dist").glob("helivs-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", venv])
    py = venv / "bin" / "python"
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (purelib / "_helivs_test_deps.pth").write_text("\n".join(deps) + "\n")
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel], timeout=300)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["HELIVS_CACHE_DIR"] = str(tmp / "cache")
    work = tmp / "elsewhere"
    work.mkdir()
    return {"venv": venv, "py": py, "env": env, "cwd": work, "wheel": wheel, "purelib": purelib}


def test_the_wheel_holds_the_package_data(installed):
    import zipfile
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    for f in ("run_core/scenarios/paper.toml", "run_core/scenarios/hil.toml", "campaign/specs/smoke.toml",
              "fmu_plant/src/model.c", "mavlink_bridge/dialects/helivs.xml"):
        assert f in names, f
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(installed["wheel"]).read(meta).decode()
    requires = [ln for ln in text.splitlines() if ln.startswith("Requires-Dist:")]
    assert "Provides-Extra: campaign" in text and "Requires-Dist: numpy>=2.1.3" in requires
    assert not [r for r in requires if "lxml" in r]
    assert [r for r in requires if "dask" in r] == ['Requires-Dist: dask[distributed]>=2024.8; extra == "campaign"']


def test_helivs_run_from_a_wheel_outside_the_source_tree(installed):
    i = installed
    where = _run([i["py"], "-c", "import helivs, run_core; print(run_core.__file__)"], env=i["env"], cwd=i["cwd"])
    assert Path(where.stdout.strip()).is_relative_to(i["purelib"]), where.stdout
    v = _run([i["venv"] / "bin" / "helivs", "--version"], env=i["env"], cwd=i["cwd"])
    assert v.stdout.strip() == "helivs 0.1.0"
    out = i["cwd"] / "out"
    _run([i["venv"] / "bin" / "helivs", "run", "--transport", "direct", "--duration", "0.2", "--out", out, "-q"],
         env=i["env"], cwd=i["cwd"], timeout=600)
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "completed" and s["steps"] == 100 and s["scenario"] == "paper"
    _run([i["venv"] / "bin" / "helivs", "campaign", "smoke", "--workers", "0", "--runs", "1", "--duration", "0.2",
          "--out", i["cwd"] / "camp", "-q", "--no-report"], env=i["env"], cwd=i["cwd"], timeout=600)
    assert len((i["cwd"] / "camp" / "runs.csv").read_text().splitlines()) == 3     # header + 2 variants


def test_the_tests_that_need_no_source_tree_pass_on_the_wheel(installed):
    i = installed
    tests = i["cwd"] / "tests"
    shutil.copytree(REPO / "tests", tests, ignore=shutil.ignore_patterns("__pycache__"))
    # every controller module imported and computing from the wheel (the closed-loop controller
    # tests run on the very same files in the main suite: here the question is whether the
    # installed package is complete), runs with the FMU built from the packaged C sources
    r = subprocess.run([i["py"], "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "tests/controller/test_api.py", "tests/controller/test_backstepping.py",
                        "tests/controller/test_camera.py", "tests/controller/test_multipoint.py",
                        "tests/run_core/test_direct.py", "tests/run_core/test_results.py",
                        "tests/fmu_plant/test_physics.py", "tests/campaign/test_spec.py",
                        ],
                       capture_output=True, text=True, env=i["env"], cwd=i["cwd"], timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert " passed" in r.stdout.splitlines()[-1]
