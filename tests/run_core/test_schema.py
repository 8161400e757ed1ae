"""The scenario schema (run_core.schema): every section, key, type, enum value and range is
checked, all problems come back in one ScenarioError with their key paths; the schema agrees with
the dataclasses it feeds and with docs/scenario.md; campaigns and HIL options are checked the same
way."""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest

from campaign.spec import CampaignError, build_campaign
from controller.config import EstimatorOptions, Gains, PartitionedOptions, RobustOptions
from fmu_plant import PARAMETER_DEFAULTS
from hil.config import Fault, HilConfig
from run_core.scenario import ScenarioError, build_scenario, load_scenario, read_document
from run_core.schema import SCENARIO_SCHEMA, schema_markdown

REPO = Path(__file__).resolve().parents[2]


def problems(doc) -> str:
    with pytest.raises(ScenarioError) as e:
        build_scenario(doc)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("doc, says", [
    # typos in every section are caught, with a suggestion
    ({"targets": {"zbar": -60}}, "targets.zbar: unknown key (did you mean z_bar?)"),
    ({"estimate": {"magnitud": 0.0}}, "estimate.magnitud: unknown key (did you mean magnitude?)"),
    ({"run": {"period": 0.002}}, "run.period: unknown key (did you mean period_s?)"),
    ({"robust": {"kimg": 0.1}}, "robust.kimg: unknown key (did you mean k_img?)"),
    ({"estimator": {"n_param": 38}}, "estimator.n_param: unknown key (did you mean n_params?)"),
    ({"controller": {"K9": 1.0}}, "controller.K9: unknown key"),
    ({"plant": {"mass": 1.0}}, "plant.mass: unknown key: not an FMU parameter"),
    ({"rnu": {}}, "rnu: unknown key (did you mean run?)"),
    # no coercion: strings, booleans, wrong shapes
    ({"plant": {"m": "4.5"}}, "plant.m: must be a finite number, got '4.5' (a string)"),
    ({"plant": {"m": True}}, "plant.m: must be a finite number, got True (a boolean)"),
    ({"run": {"period_s": "abc"}}, "run.period_s: must be a finite number"),
    ({"plant": {"x0": [1, 2]}}, "plant.x0: must be a finite number, got [1, 2] (an array)"),
    ({"run": 5}, "run: must be a table, got 5 (an integer)"),
    ({"targets": {"y_d": "centre"}}, "targets.y_d: must be an array of 2 finite numbers, got 'centre'"),
    ({"targets": {"y_d": [1.0, 2.0, 3.0]}}, "targets.y_d: must be an array of 2 finite numbers, got 3 item(s)"),
    ({"estimate": {"error": 5}}, "estimate.error: must be one of 'true', 'uniform_low'"),
    ({"estimate": {"seed": 3.0}}, "estimate.seed: must be an integer >= 0, got 3.0 (a float)"),
    ({"estimator": {"n_params": 38.0}}, "estimator.n_params: must be one of 38, 39, got 38.0"),
    ({"robust": {"derotate": 1}}, "robust.derotate: must be true or false, got 1"),
    ({"name": 5}, "name: must be a string, got 5"),
    # enum values
    ({"controller": {"variant": "papr"}}, "controller.variant: must be one of 'paper', 'paper-noadapt'"),
    ({"controller": {"mode": "torq"}}, "controller.mode: must be one of 'torque', 'rate'"),
    ({"estimator": {"u2": "barrier"}}, "estimator.u2: must be one of 'none', 'det_barrier'"),
    ({"estimate": {"error": "low"}}, "estimate.error: must be one of"),
    # finite numbers and ranges
    ({"targets": {"y_d": [math.nan, 280.0]}}, "targets.y_d[0]: must be a finite number, got nan"),
    ({"plant": {"feat_x": math.inf}}, "plant.feat_x: must be a finite number, got inf"),
    ({"run": {"period_s": 1e-9}}, "run.period_s: must be a finite number >= 1e-05 and <= 1, got 1e-09"),
    ({"run": {"period_s": 1e9}}, "run.period_s: must be a finite number >= 1e-05 and <= 1"),
    ({"run": {"period_s": 0.0}}, "run.period_s: must be a finite number >= 1e-05"),
    ({"run": {"duration_s": 1e9}}, "run.duration_s: must be a finite number > 0 and <= 1e+06"),
    ({"run": {"duration_s": -1.0}}, "run.duration_s: must be a finite number > 0"),
    ({"run": {"duration_s": 1e-4}}, "run.duration_s: 0.0001 s is less than one control period"),
    ({"run": {"duration_s": 1e5, "period_s": 1e-3}}, "is 100000000 control periods; at most 1000000"),
    ({"run": {"input_delay_s": 100.0, "duration_s": 1.0}}, "run.input_delay_s: 100 s is longer than the run"),
    ({"targets": {"psi_bar": 30.0}}, "targets.psi_bar: must be a finite number >= -3.14159"),
    ({"estimate": {"magnitude": 1.0}}, "estimate.magnitude: must be a finite number >= 0 and < 1"),
    ({"controller": {"K1": [1e-6, 1e-6, 1e-6]}}, "controller.K1: must be a finite number g >= 0"),
    ({"controller": {"k3": -1.0}}, "controller.k3: must be a finite number >= 0, got -1.0"),
    # the desired pixel inside the image the plant renders
    ({"targets": {"y_d": [800.0, 300.0]}}, "targets.y_d: [800, 300] is outside the 768 x 576 px image"),
    ({"targets": {"y_d": [382.0, -1.0]}}, "is outside the 768 x 576 px image"),
    ({"targets": {"y_d": [900.0, 280.0]}, "plant": {"img_width": 1024.0}}, None),
])
def test_every_problem_is_named_with_its_key_path(doc, says):
    if says is None:
        build_scenario(doc)            # fine: the image is wider
        return
    assert says in problems(doc)


def test_all_problems_come_in_one_message():
    msg = problems({"targets": {"zbar": -60, "y_d": [800, 300]}, "estimate": {"magnitud": 0.0},
                    "plant": {"m": "4.5"}, "run": {"period_s": 1e-9}})
    assert msg.startswith("5 problems: ")
    for part in ("targets.zbar", "targets.y_d", "estimate.magnitud", "plant.m", "run.period_s"):
        assert part in msg


def test_the_shipped_scenarios_pass_and_integers_are_numbers():
    for name in ("paper", "paper-true", "robust", "robust-autopilot", "hil", "paper-learning", "robust-learning"):
        load_scenario(name)
    s = build_scenario({"plant": {"m": 5}, "run": {"duration_s": 1}})      # ints are numbers
    assert s.plant_params["m"] == 5.0 and isinstance(s.plant_params["m"], float) and s.duration_s == 1.0


def test_overrides_and_duration_go_through_the_schema():
    with pytest.raises(ScenarioError, match="run.duration_s: must be"):
        load_scenario("paper", duration_s=1e9)
    with pytest.raises(ScenarioError, match="estimate.sed: unknown key"):
        load_scenario("paper", overrides={"estimate": {"sed": 1}})


@pytest.mark.parametrize("content, says", [
    (b"\xff\xfe[run]\n", "not UTF-8 text"),
    (b"[run\n", "not valid TOML"),
])
def test_bad_files_are_named(tmp_path, content, says):
    f = tmp_path / "bad.toml"
    f.write_bytes(content)
    with pytest.raises(ScenarioError, match=says):
        load_scenario(f)


def test_a_directory_or_unreadable_file_is_named(tmp_path):
    d = tmp_path / "dir.toml"
    d.mkdir()
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(d)
    f = tmp_path / "locked.toml"
    f.write_text("[run]\n")
    f.chmod(0)
    try:
        if not _readable(f):
            with pytest.raises(ScenarioError, match="not readable"):
                read_document(f)
    finally:
        f.chmod(0o644)
    with pytest.raises(ScenarioError, match="no scenario file 'nope'.*paper"):
        load_scenario("nope")


def _readable(f: Path) -> bool:
    try:
        f.read_bytes()
        return True
    except PermissionError:
        return False


def test_the_schema_names_exactly_the_dataclass_fields():
    props = SCENARIO_SCHEMA["properties"]
    assert set(props["estimator"]["properties"]) == {f.name for f in dataclasses.fields(EstimatorOptions)}
    assert set(props["robust"]["properties"]) == {f.name for f in dataclasses.fields(RobustOptions)}
    assert set(props["partitioned"]["properties"]) == {f.name for f in dataclasses.fields(PartitionedOptions)}
    assert set(props["controller"]["properties"]) == {f.name for f in dataclasses.fields(Gains)} | {"variant", "mode"}
    assert set(props["plant"]["properties"]) == set(PARAMETER_DEFAULTS)


def test_docs_table_is_current():
    text = (REPO / "docs" / "scenario.md").read_text()
    block = text.split("<!-- schema:begin -->\n")[1].split("<!-- schema:end -->")[0]
    assert block == schema_markdown()


# --- campaigns ---------------------------------------------------------------------------------

def _campaign(**extra):
    doc = {"scenario": "paper", "seed": 1, "runs": 2, "variant": [{"name": "a"}],
           "params": {"plant.x0": {"dist": "uniform", "low": 10.0, "high": 16.0}}}
    doc.update(extra)
    return doc


def test_campaign_problems_come_in_one_message():
    with pytest.raises(CampaignError) as e:
        build_campaign(_campaign(runs=0, seed=True, transport="tcp", retris=1))
    msg = str(e.value)
    assert msg.startswith("4 problems: ") and "\n" not in msg
    for part in ("runs: must be an integer >= 1", "seed: must be an integer >= 0, got True",
                 "transport: must be one of", "retris: unknown key (did you mean retries?)"):
        assert part in msg


def test_campaign_distributions_are_checked_at_their_ends():
    spec = build_campaign(_campaign(params={"estimate.magnitude": {"dist": "grid", "values": [0.3, 1.5]},
                                            "run.period_s": {"dist": "uniform", "low": 0.001, "high": 2.0}}))
    with pytest.raises(CampaignError) as e:
        spec.validate()
    msg = str(e.value)
    assert "'estimate.magnitude' = 1.5: estimate.magnitude: must be a finite number >= 0 and < 1" in msg
    assert "'run.period_s' = 2.0: run.period_s: must be" in msg
    build_campaign(_campaign()).validate()


# --- HIL options ---------------------------------------------------------------------------------

def test_hil_options_are_checked_together():
    cfg = HilConfig(link="serial", baud=5, speed=0.0, setpoint_timeout_s=math.nan,
                    faults=(Fault("kill", 20.0),))
    got = cfg.problems(duration_s=10.0)
    assert [re.match(r"--[a-z-]+", p).group(0) for p in got] == ["--speed", "--baud", "--setpoint-timeout",
                                                                 "--fault"]
    assert HilConfig().problems(10.0) == []
