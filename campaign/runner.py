"""Run a campaign: one task per co-simulation, on Dask (LocalCluster or a scheduler) or serially.

* :func:`run_one` is the task: build the scenario from the task's document, co-simulate it in a
  scratch folder, return a flat record. Whatever the run raises is caught and returned as a
  record with ``status = "failed"`` and the reason; it never escapes, so Dask's ``retries`` and
  ``distributed.scheduler.allowed-failures`` only ever re-run a task whose *worker* died or
  could not run it. A task that still fails that way is recorded as failed too, never dropped.
* The FMU is read once on the client and shipped to every worker (now or joining later) by a
  :class:`ShipFMU` worker plugin, which writes it to a worker-local temp file.
* :func:`run_campaign` streams each finished record to ``DIR/runs.csv`` (fsync'ed line), skips
  the runs already there with ``resume``, shows progress on stderr and writes the report.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from fmu_plant import ensure_fmu, fmi_version_of
from mavlink_bridge.cosim import run_cosim
from run_core.jsonio import write_json
from run_core.scenario import build_scenario

from .report import write_report
from .spec import CampaignError, CampaignSpec, RunTask
from .store import COLUMNS, StoreError, open_store, rewrite_runs

log = logging.getLogger("campaign")

#: Set in a worker process by :class:`ShipFMU`: the worker-local copy of the shipped FMU.
_WORKER_FMU: str | None = None
_PLUGIN_NAME = "helivs-fmu"


# ------------------------------------------------------------------------------------------------
# the task

def _simulate(scenario, out_dir: Path, transport: str, fmu_path: str | None, keep: bool = False) -> dict:
    """One co-simulation on the given FMU, without figures (and without trajectory.csv unless kept)."""

    return run_cosim(scenario, out_dir, transport=transport, fmu_path=fmu_path, plots=False,
                     trajectory=keep)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def base_record(task: RunTask) -> dict:
    rec = {c: None for c in COLUMNS}
    rec.update(run_id=task.run_id, variant=task.variant, index=task.index, cell=task.cell,
               replicate=task.replicate)
    rec.update(task.values)
    return rec


def failed_record(task: RunTask, reason: str, error: str = "", task_wall_s: float | None = None,
                  worker: str | None = None) -> dict:
    rec = base_record(task)
    rec.update(status="failed", converged=False, reason=reason, error=error, task_wall_s=task_wall_s,
               worker=worker)
    return rec


def _condensed_traceback(exc: BaseException, limit: int = 4) -> str:
    frames = traceback.extract_tb(exc.__traceback__)[-limit:]
    where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(frames))
    return f"{type(exc).__name__}: {exc} at {where}"


def run_one(task: RunTask, fmu_path: str | None = None) -> dict:
    """Run one task; always returns a record (``status`` "ok" or "failed"), never raises Exception.

    ``converged`` = the run completed without divergence and its final image error is below
    ``task.converged_px``.
    """

    t0, c0 = time.perf_counter(), time.process_time()
    fmu = fmu_path or _WORKER_FMU
    out = Path(task.keep_dir) if task.keep_dir else Path(tempfile.mkdtemp(prefix="helivs-campaign-run-"))
    try:
        scenario = build_scenario(copy.deepcopy(task.doc), source=f"campaign {task.run_id}")
        s = _simulate(scenario, out, task.transport, fmu, keep=bool(task.keep_dir))
    except Exception as exc:  # noqa: BLE001 - a run that raises is a result: failed, with its reason
        return failed_record(task, f"raised {type(exc).__name__}: {exc}", _condensed_traceback(exc),
                             time.perf_counter() - t0, _worker_name())
    finally:
        if not task.keep_dir:
            shutil.rmtree(out, ignore_errors=True)
    rec = base_record(task)
    err = s.get("final_image_error_px")
    diverged = bool(s.get("diverged"))
    rec.update(
        status="ok", diverged=diverged, reason=s.get("reason"),
        converged=(not diverged and err is not None and math.isfinite(err) and err < task.converged_px),
        final_image_error_px=err, time_to_1px_s=s.get("time_to_1px_s"),
        max_abs_height_error_m=s.get("max_abs_height_error_m"), final_yaw_rad=s.get("final_yaw_rad"),
        sim_time_s=s.get("sim_time_s"), steps=s.get("steps"), run_wall_s=s.get("wall_time_s"),
        task_wall_s=time.perf_counter() - t0, task_cpu_s=time.process_time() - c0, worker=_worker_name(),
        error=None)
    return rec


# ------------------------------------------------------------------------------------------------
# shipping the FMU

try:
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPluginBase
except ImportError:  # pragma: no cover - serial mode works without dask
    _WorkerPluginBase = object


class ShipFMU(_WorkerPluginBase):
    """Worker plugin: writes the FMU bytes to ``$TMPDIR/helivs-fmu-<sha>/Helicopter.fmu`` once
    (under that name whatever its FMI version: fmu_plant.Plant reads the version from the
    modelDescription).

    Registered with the scheduler, so workers that join later (or are restarted by their nanny
    after a crash) get it too. Concurrent workers on one host write the same file atomically.
    """

    name = _PLUGIN_NAME

    def __init__(self, data: bytes):
        self.data = data
        self.sha = hashlib.sha256(data).hexdigest()

    def setup(self, worker=None) -> None:
        global _WORKER_FMU
        d = Path(tempfile.gettempdir()) / f"helivs-fmu-{self.sha[:16]}"
        d.mkdir(parents=True, exist_ok=True)
        path = d / "Helicopter.fmu"
        if not (path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == self.sha):
            tmp = d / f".Helicopter.fmu.{os.getpid()}.tmp"
            tmp.write_bytes(self.data)
            tmp.replace(path)
        _WORKER_FMU = str(path)


# ------------------------------------------------------------------------------------------------
# executors: yield (task, record) as runs finish

TaskFn = Callable[[RunTask, "str | None"], dict]


def serial_results(tasks: list[RunTask], fmu_path: str, fn: TaskFn = run_one) -> Iterator[tuple[RunTask, dict]]:
    """Run the tasks one after the other in this process (``--workers 0``; tests' reference)."""
    for t in tasks:
        rec = fn(t, fmu_path)
        rec["attempts"] = 1
        yield t, rec


class MissingExtra(RuntimeError):
    """An optional dependency (the ``campaign`` extra: dask[distributed]) is not installed."""


def require_dask() -> None:
    """Raise MissingExtra, saying how to install it, when dask[distributed] is missing."""
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError as exc:
        raise MissingExtra(f"campaigns on Dask need dask[distributed] ({exc}): install the extra, "
                           f"pip install 'helivs[campaign]', or run serially with --workers 0") from None


def dask_results(tasks: list[RunTask], fmu_bytes: bytes, workers: int | None = None,
                 scheduler: str | None = None, retries: int = 2, fn: TaskFn = run_one,
                 info: Callable[[str], None] | None = None) -> Iterator[tuple[RunTask, dict]]:
    """Run the tasks on Dask and yield ``(task, record)`` as they complete (any order).

    ``scheduler`` = address of an existing scheduler; otherwise a LocalCluster of ``workers``
    single-threaded worker processes (default: the number of CPUs) on 127.0.0.1.

    Worker failures: a task whose worker died (KilledWorker), was cancelled or could not run the
    task function at all is resubmitted by this client up to ``retries`` times (each try is one
    ``attempts``), then yielded as a failed record with the reason. The client keeps only as many
    tasks in flight as the cluster has worker threads, so a worker holds one task at a time and
    a dying worker takes down only the run it was running; on a LocalCluster every death is
    reported at once (``allowed-failures`` 0): the retry policy is this one, on any scheduler.
    """
    require_dask()
    import dask
    from distributed import Client, LocalCluster, as_completed

    if not tasks:
        return
    cfg = {"distributed.scheduler.allowed-failures": 0, "distributed.scheduler.worker-saturation": 1.0}
    with contextlib.ExitStack() as stack:
        stack.enter_context(dask.config.set(cfg))
        if scheduler:
            client = stack.enter_context(Client(scheduler, timeout="30s"))
        else:
            n = workers or os.cpu_count() or 1
            # The worker processes are spawned with SIGINT ignored (an ignored signal stays ignored
            # across exec, and Python then installs no KeyboardInterrupt handler): Ctrl-C in a
            # terminal reaches the whole process group, and only this process should act on it
            # (it closes the cluster); otherwise every worker prints its own traceback.
            main = threading.current_thread() is threading.main_thread()
            old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            try:
                cluster = stack.enter_context(LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                    silence_logs=logging.ERROR, memory_limit=0))
            finally:
                if old is not None:
                    signal.signal(signal.SIGINT, old)
            client = stack.enter_context(Client(cluster))
        client.register_plugin(ShipFMU(fmu_bytes), name=_PLUGIN_NAME)
        if info:
            nw = len(client.nthreads()) if scheduler else n
            info(f"dask: {'scheduler ' + scheduler if scheduler else 'LocalCluster'}, {nw} worker(s)")
        nonce = hashlib.sha256(f"{time.time()}{os.getpid()}".encode()).hexdigest()[:8]
        pending: dict = {}
        ac = as_completed()

        def submit(t: RunTask, attempt: int) -> None:
            key = f"helivs-run-{t.run_id.replace('/', '-')}-{nonce}-{attempt}"
            fut = client.submit(fn, t, None, key=key, pure=False)
            pending[fut.key] = (t, attempt, fut)
            ac.add(fut)

        queue = list(reversed(tasks))

        def top_up() -> None:
            """Keep one task in flight per worker thread (re-read: workers come and go)."""
            limit = max(1, sum(client.nthreads().values()))
            while queue and len(pending) < limit:
                submit(queue.pop(), 1)

        top_up()
        try:
            for fut in ac:
                t, attempt, _ = pending.pop(fut.key)
                rec = None
                if fut.status == "finished":
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - result lost in transit: retry
                        why = f"result lost: {type(exc).__name__}: {exc}"
                else:
                    try:
                        exc = fut.exception()
                        why = f"{type(exc).__name__}: {exc}"
                    except Exception as exc2:  # noqa: BLE001 - e.g. CancelledError
                        why = f"{type(exc2).__name__}: {exc2 or fut.status}"
                fut.release()
                if rec is None:
                    if attempt <= retries:
                        log.warning("run %s: worker failure (%s); retry %d/%d", t.run_id, why, attempt, retries)
                        submit(t, attempt + 1)
                        top_up()
                        continue
                    rec = failed_record(t, f"worker failure on all {attempt} attempt(s): {why}")
                rec["attempts"] = attempt
                top_up()
                yield t, rec
        finally:
            for _, _, f in pending.values():
                f.cancel()


# ------------------------------------------------------------------------------------------------
# progress

class Progress:
    """``[####......] 40/100  failed 1  converged 30/39 (77 %)  12.3 runs/min  ETA 4m50s`` on stderr.

    Redrawn in place on a terminal; elsewhere one line every ``every_s`` seconds and at the end.
    """

    def __init__(self, total: int, already: list[dict], stream=None, enabled: bool = True, every_s: float = 10.0):
        self.total = total
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every_s = every_s
        self.done = len(already)
        self.failed = sum(r.get("status") == "failed" for r in already)
        self.converged = sum(bool(r.get("converged")) for r in already)
        self.t0 = time.monotonic()
        self.new = 0
        self._last = 0.0
        self._drawn_done = -1

    def update(self, rec: dict) -> None:
        self.done += 1
        self.new += 1
        self.failed += rec.get("status") == "failed"
        self.converged += bool(rec.get("converged"))
        self.draw()

    def line(self) -> str:
        width = 24
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(round(width * frac)) + "." * (width - int(round(width * frac)))
        ok = self.done - self.failed
        conv = f"{self.converged}/{ok} ({100.0 * self.converged / ok:.0f} %)" if ok else "0/0"
        el = time.monotonic() - self.t0
        rate = self.new / el * 60.0 if el > 0 and self.new else 0.0
        left = self.total - self.done
        eta = _fmt_s(left / (rate / 60.0)) if rate > 0 else ("0s" if left == 0 else "--")
        return (f"[{bar}] {self.done}/{self.total}  failed {self.failed}  converged {conv}  "
                f"{rate:.1f} runs/min  elapsed {_fmt_s(el)}  ETA {eta}")

    def draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
        elif force or now - self._last >= self.every_s or self.done == self.total:
            if self._drawn_done == self.done and not force:
                return
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last, self._drawn_done = now, self.done

    def close(self) -> None:
        if self.enabled:
            if self.tty:
                self.stream.write("\n")
            elif self._drawn_done != self.done:
                self.draw(force=True)
            self.stream.flush()


def _fmt_s(s: float) -> str:
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


# ------------------------------------------------------------------------------------------------
# the campaign

@dataclass
class CampaignOutcome:
    """What :func:`run_campaign` did: runs in the file now, run this time, skipped as done."""

    total: int
    recorded: int
    ran: int
    skipped: int
    failed: int
    converged: int
    wall_s: float
    report: Path | None


def columns_of(spec: CampaignSpec) -> list[str]:
    return list(COLUMNS) + [d.field for d in spec.params]


#: Packages whose code decides a run's result (fingerprinted in campaign.json per session).
CODE_PACKAGES = ("fmu_plant", "controller", "run_core", "mavlink_bridge", "campaign")


def code_fingerprint(fmu_data: bytes | None = None) -> str:
    """sha256 over the .py/.c/.h sources of CODE_PACKAGES (and the FMU bytes): which code ran."""
    import importlib.util
    h = hashlib.sha256()
    for pkg in CODE_PACKAGES:
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        root = Path(list(spec.submodule_search_locations)[0])
        for f in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".c", ".h") and p.is_file()):
            h.update(f"{pkg}/{f.relative_to(root)}".encode())
            h.update(f.read_bytes())
    if fmu_data is not None:
        h.update(hashlib.sha256(fmu_data).digest())
    return h.hexdigest()


def prepare_out(spec: CampaignSpec, out: Path, resume: bool, fmu_data: bytes | None = None,
                info: Callable[[str], None] | None = None, fmi_version: int | None = None) -> None:
    """Create DIR and DIR/campaign.json; on resume check that DIR is this very campaign.

    campaign.json keeps the resolved spec, its digest and one entry per session (start time,
    code fingerprint, FMI version of the FMU shipped): a resume on changed code (or another FMU)
    is allowed but warned about, since rows written before and after may then differ for reasons
    other than the sampled values.
    """
    out.mkdir(parents=True, exist_ok=True)
    meta = out / "campaign.json"
    digest = spec.digest()
    fp = code_fingerprint(fmu_data)
    runs = out / "runs.csv"
    if not resume and runs.exists() and runs.stat().st_size > 0:
        raise CampaignError(f"{runs} already holds results; pass --resume to continue that campaign "
                            f"or choose another --out")
    sessions = []
    if meta.exists():
        old = json.loads(meta.read_text())
        if resume and old.get("digest") != digest:
            raise CampaignError(f"{out} holds a different campaign (spec digest {old.get('digest', '?')[:12]} "
                                f"!= {digest[:12]}): the campaign file, its scenario or an override changed; "
                                f"use another --out")
        if old.get("digest") == digest:
            sessions = list(old.get("sessions", []))
        if resume and sessions and sessions[-1].get("code") != fp:
            msg = ("warning: the code (helivs, controller, fmu_plant, mavlink_bridge, campaign or the FMU) "
                   "changed since this campaign's last session: rows before and after may differ")
            if info is None:
                log.warning(msg)
            else:
                info(msg)
    sessions.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "code": fp, "resume": resume,
                     "fmi_version": fmi_version})
    write_json(meta, {"digest": digest, "source": spec.source, "total_runs": spec.total_runs,
                       "columns": columns_of(spec), "sessions": sessions, "spec": spec.canonical()},
               default=str)


def fmu_bytes_of(fmu_path: str | Path | None) -> tuple[Path, bytes]:
    """The FMU to ship (default ``fmu_plant.ensure_fmu()``, the FMI 2.0 one) and its bytes."""
    if fmu_path is None:
        fmu_path = ensure_fmu()
    p = Path(fmu_path).resolve()
    return p, p.read_bytes()


def run_campaign(spec: CampaignSpec, out_dir: str | Path, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False, fmu_path: str | Path | None = None,
                 progress: bool = True, report: bool = True, fn: TaskFn = run_one,
                 info: Callable[[str], None] | None = None, retry_failed: bool = False) -> CampaignOutcome:
    """Run (or resume) a campaign into ``out_dir``; see the module docstring.

    ``workers = 0`` runs serially in this process (no Dask). ``retry_failed`` (with ``resume``):
    runs recorded as failed are removed from runs.csv (atomic rewrite) and run again.
    """
    out = Path(out_dir)
    t0 = time.monotonic()
    spec.validate()
    if workers != 0 or scheduler:
        require_dask()
    fmu, data = fmu_bytes_of(fmu_path)
    try:
        fmi_version = fmi_version_of(fmu)
    except ValueError as exc:
        raise CampaignError(f"the FMU to ship: {exc}") from None
    prepare_out(spec, out, resume, data, info, fmi_version=fmi_version)
    columns = columns_of(spec)
    store, existing = open_store(out / "runs.csv", columns, resume)
    if retry_failed and any(r["status"] == "failed" for r in existing):
        store.close()
        n_failed = sum(r["status"] == "failed" for r in existing)
        existing = [r for r in existing if r["status"] != "failed"]
        rewrite_runs(out / "runs.csv", columns, existing)
        store, existing = open_store(out / "runs.csv", columns, resume=True)
        if info:
            info(f"--retry-failed: {n_failed} failed run(s) removed from runs.csv, to be run again")
    done = {r["run_id"] for r in existing}
    todo = [t for t in spec.tasks(out) if t.run_id not in done]
    bar = Progress(spec.total_runs, existing, enabled=progress)
    if info:
        info(f"campaign {spec.name!r}: {spec.total_runs} runs ({len(spec.variants)} variant(s) x "
             f"{len(spec.cells)} grid cell(s) x {spec.runs}); {len(done)} already done, {len(todo)} to run")
    ran = 0
    try:
        if todo:
            if workers == 0 and not scheduler:
                it: Iterable = serial_results(todo, str(fmu), fn)
            else:
                it = dask_results(todo, data, workers=workers, scheduler=scheduler, retries=spec.retries,
                                  fn=fn, info=info)
            bar.draw(force=True)
            for _, rec in it:
                store.append(rec)
                ran += 1
                bar.update(rec)
    finally:
        store.close()
        bar.close()
    rpath = None
    if report:
        rpath = write_report(out, spec)
    return CampaignOutcome(total=spec.total_runs, recorded=bar.done, ran=ran, skipped=len(done),
                           failed=bar.failed, converged=bar.converged, wall_s=time.monotonic() - t0,
                           report=rpath)


__all__ = ["run_one", "run_campaign", "dask_results", "serial_results", "ShipFMU", "Progress",
           "CampaignOutcome", "StoreError", "columns_of"]
