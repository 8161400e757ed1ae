"""Scale-out: `helivs campaign --scheduler tcp://HOST:PORT` against a real `dask scheduler` and
two `dask worker` processes on 127.0.0.1 (separate processes, as on separate machines: they get
the FMU through the client's worker plugin). One worker is killed (SIGKILL) mid-way; the campaign
still gets every run back exactly once."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from campaign.spec import load_campaign  # noqa: E402
from campaign.store import read_runs  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args) -> list[str]:
    """The `dask` command of this environment (its console script), else the module behind it."""
    exe = Path(sys.executable).parent / "dask"
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "dask", *args]


def _rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except OSError:
        return 0


@pytest.fixture
def cluster(tmp_path):
    """A `dask scheduler` and two single-threaded `dask worker`s (no nanny: a killed worker stays
    dead), each in its own session; everything is ended afterwards."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
    procs = []

    def start(name, argv):
        log = open(tmp_path / f"{name}.log", "wb")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                             cwd=tmp_path)
        procs.append(p)
        return p

    try:
        start("scheduler", _dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"))
        workers = [start(f"worker{i}", _dask("worker", address, "--nthreads", "1", "--no-nanny",
                                             "--no-dashboard", "--name", f"w{i}", "--memory-limit", "0"))
                   for i in (1, 2)]
        from distributed import Client
        deadline = time.monotonic() + 60
        with Client(address, timeout="30s") as c:
            while len(c.scheduler_info()["workers"]) < 2:
                assert time.monotonic() < deadline, (tmp_path / "worker1.log").read_text(errors="replace")
                time.sleep(0.2)
        yield address, workers
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=30)


def test_a_campaign_on_a_real_scheduler_survives_a_killed_worker(tmp_path, cluster):
    address, (w1, w2) = cluster
    spec_file = tmp_path / "scale.toml"
    shutil.copy(REPO / "campaigns" / "smoke.toml", spec_file)
    out = tmp_path / "out"
    runs, duration = 5, 12.0                       # 10 runs of ~1 s each on 2 workers
    campaign = subprocess.Popen(
        [sys.executable, "-m", "helivs", "campaign", str(spec_file), "--out", str(out), "--scheduler", address,
         "--runs", str(runs), "--duration", str(duration), "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        deadline = time.monotonic() + 300
        while _rows(out / "runs.csv") < 2:              # mid-way: some runs back, the rest to come
            assert campaign.poll() is None, campaign.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.killpg(w1.pid, signal.SIGKILL)
        w1.wait(timeout=30)
        back_at_kill = _rows(out / "runs.csv")
        stdout, stderr = campaign.communicate(timeout=600)
    finally:
        if campaign.poll() is None:
            os.killpg(campaign.pid, signal.SIGKILL)
            campaign.wait()
    assert campaign.returncode == 0, stderr
    assert w1.returncode == -signal.SIGKILL and w2.poll() is None      # one worker died, one lived on
    spec = load_campaign(spec_file, runs=runs, duration_s=duration)
    _, recs, dups = read_runs(out / "runs.csv")
    assert dups == 0
    assert sorted(r["run_id"] for r in recs) == sorted(t.run_id for t in spec.tasks())   # every run, once
    assert back_at_kill < spec.total_runs                  # killed with runs still to come
    # every run came back as a result (a run may diverge: that is an outcome, not a failure)
    assert all(r["status"] == "ok" and (r["steps"] == int(duration / 0.002) or r["diverged"]) for r in recs), recs
    assert f"scheduler {address}, 2 worker(s)" in stderr
    assert f"{spec.total_runs}/{spec.total_runs} runs recorded" in stderr
    # the survivor finished the work (only it was left after the kill)
    workers = {r["worker"].rsplit(":", 1)[1] for r in recs}
    assert workers <= {str(w1.pid), str(w2.pid)} and recs[-1]["worker"].endswith(f":{w2.pid}"), workers
