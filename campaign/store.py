"""``DIR/runs.csv``: one row per finished run, appended and fsync'ed as each run finishes.

Why CSV rather than Parquet: a Parquet file is only readable once its footer is written, so it
cannot be appended to row by row; an interrupted campaign would lose everything since the last
rewrite. A CSV row is one ``write`` + ``fsync`` of one line: after a crash or SIGKILL the file
holds every row written before it, plus at most one torn last line (no trailing newline), which
:func:`open_store` cuts off before appending again. Text fields are written on one line (newlines
replaced), so a row is exactly one line. Convert with e.g. ``pandas.read_csv(...).to_parquet``.

Cells: empty = None; ``true``/``false`` = booleans; floats in ``repr`` form (round-trip exact).
"""
from __future__ import annotations

import csv
import io
import math
import os
import re
from pathlib import Path

#: Fixed columns of runs.csv; the campaign's sampled fields follow them (named "section.key").
COLUMNS = ("run_id", "variant", "index", "cell", "replicate", "status", "converged", "diverged", "reason",
           "final_image_error_px", "time_to_1px_s", "max_abs_height_error_m", "final_yaw_rad",
           "sim_time_s", "steps", "run_wall_s", "task_wall_s", "task_cpu_s", "worker", "attempts", "error")
INT_COLUMNS = {"index", "cell", "replicate", "steps", "attempts"}
BOOL_COLUMNS = {"converged", "diverged"}
FLOAT_COLUMNS = {"final_image_error_px", "time_to_1px_s", "max_abs_height_error_m", "final_yaw_rad",
                 "sim_time_s", "run_wall_s", "task_wall_s", "task_cpu_s"}
STR_COLUMNS = {"run_id", "variant", "status", "reason", "worker", "error"}
_INT_RE = re.compile(r"^-?\d+$")


class StoreError(RuntimeError):
    """runs.csv does not belong to this campaign or is damaged beyond its last line."""


def encode(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return " | ".join(str(value).replace("\r", "").splitlines())


def decode(column: str, text: str):
    if text == "":
        return None
    if column in STR_COLUMNS:
        return text
    if column in BOOL_COLUMNS or text in ("true", "false"):
        return text == "true"
    if column in INT_COLUMNS:
        return int(text)
    if column in FLOAT_COLUMNS:
        return float(text)
    if _INT_RE.match(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def _line(values) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


def read_runs(path: str | Path, repair: bool = False) -> tuple[list[str], list[dict], int]:
    """Read runs.csv -> (columns, records in file order, number of duplicate run_ids dropped).

    A torn last line (no trailing newline) is ignored; with ``repair`` it is also cut from the
    file. A duplicate run_id (which the writer never produces) keeps the first occurrence.
    """
    p = Path(path)
    data = p.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        data = data[:cut]
        if repair:
            with open(p, "r+b") as f:
                f.truncate(cut)
                f.flush()
                os.fsync(f.fileno())
    rows = list(csv.reader(io.StringIO(data.decode("utf-8"))))
    if not rows:
        return [], [], 0
    header, body = rows[0], rows[1:]
    records, seen, dups = [], set(), 0
    for n, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise StoreError(f"{p}: line {n} has {len(row)} fields, the header {len(header)}")
        rec = {c: decode(c, v) for c, v in zip(header, row)}
        if rec["run_id"] in seen:
            dups += 1
            continue
        seen.add(rec["run_id"])
        records.append(rec)
    return header, records, dups


class ResultStore:
    """Append-only writer of runs.csv (one fsync'ed line per record). Use :func:`open_store`."""

    def __init__(self, path: Path, columns: list[str]):
        self.path = path
        self.columns = list(columns)
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, record: dict) -> None:
        data = _line([encode(record.get(c)) for c in self.columns]).encode("utf-8")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def rewrite_runs(path: str | Path, columns: list[str], records: list[dict]) -> None:
    """Replace runs.csv by ``records`` atomically (write a temp file, fsync, rename)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(_line(columns))
        for r in records:
            f.write(_line([encode(r.get(c)) for c in columns]))
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(p)


def open_store(path: str | Path, columns: list[str], resume: bool) -> tuple[ResultStore, list[dict]]:
    """Open runs.csv for appending -> (store, records already there).

    A new or empty file gets the header. With ``resume`` an existing file must have exactly
    ``columns`` as header; its torn last line, if any, is cut. Without ``resume`` an existing
    file with rows is an error (never overwrite results).
    """
    p = Path(path)
    existing: list[dict] = []
    if p.exists() and p.stat().st_size > 0:
        if not resume:
            raise StoreError(f"{p} already holds results; pass --resume to continue that campaign "
                             f"or choose another --out")
        header, existing, _ = read_runs(p, repair=True)
        if header and header != list(columns):
            raise StoreError(f"{p}: its columns {header} are not this campaign's {list(columns)}")
        if not header:
            p.write_text("")
    store = ResultStore(p, columns)
    if p.stat().st_size == 0:
        store.append(dict(zip(columns, columns)))
    return store, existing


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
