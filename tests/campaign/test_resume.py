"""A campaign process killed with SIGKILL midway, then resumed: nothing lost, nothing duplicated."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from campaign.runner import run_one  # noqa: E402
from campaign.spec import load_campaign  # noqa: E402
from campaign.store import read_runs  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CAMPAIGN = """\
name = "killme"
scenario = "paper"
seed = 5
runs = 5

[base]
"run.duration_s" = 2.0
"estimate.error" = "random"
"estimate.magnitude" = 0.3

[[variant]]
name = "paper"
"controller.variant" = "paper"

[[variant]]
name = "robust"
"controller.variant" = "robust"

[params]
"estimate.seed" = { dist = "randint", low = 0, high = 1000000 }
"plant.y0" = { dist = "uniform", low = -57.0, high = -53.0 }
"""
TIMING = {"run_wall_s", "task_wall_s", "task_cpu_s", "worker", "attempts"}


def _cli(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "helivs", "campaign", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _rows(path: Path) -> int:
    if not path.exists():
        return 0
    return max(0, path.read_bytes().count(b"\n") - 1)


def test_sigkill_midway_then_resume(tmp_path):
    spec_file = tmp_path / "killme.toml"
    spec_file.write_text(CAMPAIGN)
    out = tmp_path / "out"
    runs_csv = out / "runs.csv"
    total = load_campaign(spec_file).total_runs
    assert total == 10

    proc = _cli(str(spec_file), "--out", str(out), "--workers", "1", start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while _rows(runs_csv) < 2:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no run finished in time"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)              # the campaign process itself, no cleanup
        proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
    finally:
        try:                                           # its worker processes (same session)
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.communicate()
    done_before = _rows(runs_csv)
    assert 2 <= done_before < total, f"the kill came too late to test anything ({done_before}/{total})"

    # a kill in the middle of a write leaves a torn last line: simulate one, resume must cut it
    with open(runs_csv, "ab") as f:
        f.write(b"robust/00004,robust,4,0,4,ok,tr")

    # without --resume the folder is refused (never overwrite results)
    p = _cli(str(spec_file), "--out", str(out), "--workers", "0", "-q")
    assert p.wait(timeout=60) == 2 and "--resume" in p.communicate()[1]
    # another campaign (here: another seed) in the same folder is refused too
    p = _cli(str(spec_file), "--out", str(out), "--workers", "0", "--seed", "6", "--resume", "-q")
    assert p.wait(timeout=60) == 2 and "different campaign" in p.communicate()[1]

    p = _cli(str(spec_file), "--out", str(out), "--workers", "1", "--resume")
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert f"{done_before} already done, {total - done_before} to run" in err

    header, recs, dups = read_runs(runs_csv)
    assert dups == 0
    assert runs_csv.read_bytes().endswith(b"\n") and b",tr\n" not in runs_csv.read_bytes()
    ids = [r["run_id"] for r in recs]
    assert len(ids) == len(set(ids)) == total
    spec = load_campaign(spec_file)
    assert sorted(ids) == sorted(t.run_id for t in spec.tasks())
    # rows are the runs' true results: recompute a row from before and one from after the kill
    for r in (recs[0], recs[-1]):
        clean = run_one(spec.task(r["variant"], r["index"]))
        assert {k: v for k, v in r.items() if k not in TIMING} == \
               {k: (None if v == "" else v) for k, v in clean.items() if k not in TIMING}
    assert (out / "report.md").exists() and "10 of 10 runs recorded" in (out / "report.md").read_text()
