"""``--fmi 2|3`` on the commands: the FMI 3.0 FMU gives the FMI 2.0 FMU's numbers.

Both FMUs are the session's (tests/conftest.py ``fmu``, ``fmu3``): the commands resolve
``--fmi`` with ``fmu_plant.ensure_fmu(fmi_version=...)``, which finds them in the session cache.
The plant is the same C step (model.c, fmi_common.c) behind two FMI APIs, so trajectories are
compared byte for byte and summaries number for number (wall-clock entries aside).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from helivs import cli
from helivs.cli import build_parser

#: summary entries that measure the machine, not the run
WALL = {"wall_time_s", "loop_wall_time_s", "round_trip_us", "controller_timing"}


def _run(tmp_path: Path, fmi: int, *extra: str) -> tuple[dict, bytes]:
    out = tmp_path / f"fmi{fmi}"
    rc = cli.main(["run", "paper", "--fmi", str(fmi), "--out", str(out), "-q", *extra])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    return summary, (out / "trajectory.csv").read_bytes()


def _numbers(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL | {"fmi_version"}}


def test_every_fmu_command_takes_fmi_2_or_3_default_2() -> None:
    p = build_parser()
    for cmd in (["run"], ["stability"], ["hil"], ["bridge"], ["build-fmu"],
                ["campaign", "c.toml", "--out", "x"]):  # fmt: skip
        assert p.parse_args(cmd).fmi in (2, None), cmd                # default: FMI 2.0
        assert p.parse_args([*cmd, "--fmi", "3"]).fmi == 3, cmd
        with pytest.raises(SystemExit):
            p.parse_args([*cmd, "--fmi", "4"])


def test_run_direct_fmi3_gives_the_fmi2_trajectory_byte_for_byte(tmp_path: Path, fmu: str, fmu3: str) -> None:
    s2, t2 = _run(tmp_path, 2, "--transport", "direct", "--duration", "2")
    s3, t3 = _run(tmp_path, 3, "--transport", "direct", "--duration", "2")
    assert (s2["fmi_version"], s3["fmi_version"]) == (2, 3)
    assert s2["steps"] == 1000 and s2["reason"] == "completed"
    assert t2 == t3 and len(t2.splitlines()) == 1002           # header + steps 0..1000
    assert _numbers(s2) == _numbers(s3)
    assert s2["final_image_error_px"] > 0.0                    # a real run (not an empty summary)


def test_run_over_mavlink_fmi3_gives_the_fmi2_trajectory(tmp_path: Path, fmu: str, fmu3: str) -> None:
    """The plant node (lockstep, in-memory MAVLink) drives the 3.0 FMU the same way."""
    s2, t2 = _run(tmp_path, 2, "--transport", "memory", "--duration", "1")
    s3, t3 = _run(tmp_path, 3, "--transport", "memory", "--duration", "1")
    assert (s2["fmi_version"], s3["fmi_version"]) == (2, 3)
    assert t2 == t3
    assert _numbers(s2) == _numbers(s3)


# --- campaign ------------------------------------------------------------------------------------

TIMING = {"run_wall_s", "task_wall_s", "task_cpu_s", "worker"}


def _campaign(tmp_path: Path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    rc = cli.main(["campaign", "campaigns/smoke.toml", "--out", str(out), "--runs", "1", "--duration", "1",
                   "--workers", "0", "--no-report", "-q", *extra])  # fmt: skip
    assert rc == 0
    return out


def _rows(out: Path) -> list[dict]:
    with open(out / "runs.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def test_campaign_fmi3_records_the_fmi2_rows(tmp_path: Path, fmu: str, fmu3: str, monkeypatch) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[2])   # campaigns/smoke.toml
    a = _campaign(tmp_path, "fmi2")
    b = _campaign(tmp_path, "fmi3", "--fmi", "3")
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == 2 and all(r["status"] == "ok" for r in ra)
    assert ra == rb
    sessions = [json.loads((d / "campaign.json").read_text())["sessions"] for d in (a, b)]
    assert [s[-1]["fmi_version"] for s in sessions] == [2, 3]
    # --only reruns one run here, on the --fmi FMU too
    assert cli.main(["campaign", "campaigns/smoke.toml", "--out", str(b), "--runs", "1", "--duration", "1",
                     "--fmi", "3", "--only", "paper/0"]) == 0  # fmt: skip
    rerun = json.loads(next((b / "rerun").glob("paper-*/summary.json")).read_text())
    assert rerun["fmi_version"] == 3


def test_campaign_fmu_and_fmi_are_exclusive() -> None:
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["campaign", "c.toml", "--out", "x", "--fmu", "a.fmu", "--fmi", "3"])
    assert e.value.code == 2


def test_campaign_refuses_a_file_that_is_not_an_fmu(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    bogus = tmp_path / "x.fmu"
    bogus.write_bytes(b"not a zip")
    rc = cli.main(["campaign", "campaigns/smoke.toml", "--out", str(tmp_path / "c"), "--runs", "1",
                   "--workers", "0", "-q", "--fmu", str(bogus)])  # fmt: skip
    assert rc == 2 and "not an FMU" in capsys.readouterr().err
