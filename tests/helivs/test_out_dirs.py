"""A run never silently destroys an earlier run's outputs nor mixes two runs in one folder: the
default --out is a fresh runs/<scenario>-<timestamp> per run, an explicit non-empty --out is
refused unless --force, and --force clears only a folder helivs made (run_core.outdir)."""
from __future__ import annotations

import json
import os

import pytest

from helivs.cli import main
from run_core.outdir import MARKER, OutputDirError, fresh_out_dir, prepare_out_dir

RUN = ["run", "--transport", "direct", "--duration", "0.1", "-q"]


def test_the_default_out_is_a_fresh_folder_per_run(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    assert main(RUN) == 0
    assert main(RUN) == 0
    err = capfd.readouterr().err
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all(f.name.startswith("paper-") for f in folders)
    assert all((f / "summary.json").is_file() and (f / MARKER).is_file() for f in folders)
    assert f"results in runs/{folders[0].name}/" in err


def test_a_non_empty_out_is_refused_and_left_alone(tmp_path, capfd):
    out = tmp_path / "out"
    assert main([*RUN, "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert main([*RUN, "--out", str(out)]) == 2
    assert "not empty (an earlier run's results?)" in capfd.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_a_refused_scenario_clears_nothing_even_with_force(tmp_path, capfd):
    out = tmp_path / "out"
    assert main([*RUN, "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    bad = tmp_path / "bad.toml"
    bad.write_text('[controller]\nvariant = "papr"\n')
    assert main(["run", str(bad), "--transport", "direct", "--out", str(out), "--force", "-q"]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_force_clears_the_folder_so_runs_never_mix(tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--duration", "0.1", "-q", "--out", str(out)]) == 0        # over UDP
    assert (out / "link.tlog").is_file() and (out / "controller.log").is_file()
    assert main([*RUN, "--out", str(out), "--force"]) == 0                          # direct
    assert not (out / "link.tlog").exists() and not (out / "controller.log").exists()
    assert json.loads((out / "summary.json").read_text())["transport"] == "direct"


def test_force_never_clears_a_folder_helivs_did_not_make(tmp_path, capfd):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    assert main([*RUN, "--out", str(mine), "--force"]) == 2
    assert "clears only a helivs result folder" in capfd.readouterr().err
    assert (mine / "thesis.tex").read_text() == "precious"


def test_the_library_functions(tmp_path):
    a, b = fresh_out_dir(tmp_path, "x"), fresh_out_dir(tmp_path, "x")
    assert a != b and a.parent == b.parent == tmp_path and b.name.startswith(a.name)
    (a / "summary.json").write_text("{}")
    with pytest.raises(OutputDirError, match="not empty"):
        prepare_out_dir(a)
    assert prepare_out_dir(a, force=True) == a and sorted(os.listdir(a)) == [MARKER]
    keep = tmp_path / "figs"
    keep.mkdir()
    (keep / "old.png").write_bytes(b"png")
    prepare_out_dir(keep, "--plots", marker=False, allow_existing=True)
    assert os.listdir(keep) == ["old.png"]
