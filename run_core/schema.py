"""The scenario file's schema (JSON Schema 2020-12, checked with ``jsonschema``) and the one
problem-list formatter shared by the scenario, campaign and HIL checks.

:data:`SCENARIO_SCHEMA` states every section, key, type, enum value and every range that can be
known before a run starts; :func:`scenario_problems` checks a parsed TOML document against it,
then the few rules that tie two keys together (the desired pixel inside the image the plant
renders, at least one and at most :data:`MAX_STEPS` control periods, the input delay inside the
run). Every problem is one ``"key.path: what is wrong"`` string; :func:`problems_text` joins them
into the one line of a ``ScenarioError``. ``docs/scenario.md`` is the human-readable table of the
same schema (``tests/run_core/test_schema.py`` checks that the two agree with the dataclasses of
``controller.config`` and the FMU's parameter table).

Types are strict: a number is an int or a float but never a bool (TOML ``true`` is not 1) and
never a string (``"4.5"`` is not 4.5); an integer is an int (not ``3.0``); every number must be
finite (TOML allows ``nan`` and ``inf``).
"""
from __future__ import annotations

import difflib
import math
from typing import Any, Iterable

import jsonschema
from jsonschema import Draft202012Validator

from controller.config import POINT_VARIANTS, VARIANTS
from fmu_plant import PARAMETER_DEFAULTS

#: Most control periods a run may have: the recorder keeps every row in memory (about 0.8 kB a
#: row), so 1e6 rows is about 0.8 GB (2000 s of flight at the paper's 2 ms).
MAX_STEPS = 1_000_000
#: Control period range, s: 10 us (a 100 kHz loop) to 1 s.
PERIOD_RANGE_S = (1e-5, 1.0)
#: Longest simulated run, s (about 11.6 days; MAX_STEPS is the tighter limit at small periods).
MAX_DURATION_S = 1e6
#: Estimate error kinds (controller.scenario_camera.initial_theta).
ESTIMATE_KINDS = ("true", "uniform_low", "uniform_high", "random", "random_uniform")


def _is_number(checker, x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _is_integer(checker, x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


_TYPES = Draft202012Validator.TYPE_CHECKER.redefine_many({"number": _is_number, "integer": _is_integer})
#: Draft 2020-12 with strict, finite numbers and strict integers (see the module docstring).
StrictValidator = jsonschema.validators.extend(Draft202012Validator, type_checker=_TYPES)

NUMBER = {"type": "number"}
POSITIVE = {"type": "number", "exclusiveMinimum": 0}
NON_NEGATIVE = {"type": "number", "minimum": 0}
GAIN_MATRIX = {"oneOf": [NON_NEGATIVE, {"type": "array", "items": NON_NEGATIVE, "minItems": 2, "maxItems": 2}],
               "description": "a finite number g >= 0 (the matrix g I) or the diagonal [g1, g2] of two"}


def _table(properties: dict, description: str = "") -> dict:
    return {"type": "object", "properties": properties, "additionalProperties": False,
            "description": description}


SCENARIO_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "helivs scenario",
    **_table({
        "name": {"type": "string", "minLength": 1},
        "description": {"type": "string"},
        "run": _table({
            "duration_s": {"type": "number", "exclusiveMinimum": 0, "maximum": MAX_DURATION_S},
            "period_s": {"type": "number", "minimum": PERIOD_RANGE_S[0], "maximum": PERIOD_RANGE_S[1]},
            "input_delay_s": NON_NEGATIVE,
            "pixel_noise_px": {"type": "number", "minimum": 0, "maximum": 100},
            "pixel_noise_seed": {"type": "integer", "minimum": 0},
            "max_out_of_view_s": {"type": "number", "exclusiveMinimum": 0, "maximum": MAX_DURATION_S},
        }, "simulated time and control period"),
        "plant": {**_table({k: NUMBER for k in PARAMETER_DEFAULTS},
                           "FMU parameters by modelDescription name (docs/fmu_variables.md)"),
                  "unknownHint": "not an FMU parameter (docs/fmu_variables.md)"},
        "targets": _table({
            "z_bar": NUMBER,
            "psi_bar": {"type": "number", "minimum": -math.pi, "maximum": math.pi},
            "y_d": {"type": "array", "items": NUMBER, "minItems": 2, "maxItems": 2},
            "goal": {"type": "array", "items": NUMBER, "minItems": 4, "maxItems": 4},
        }, "set points: height (NED z, m), yaw (rad), desired pixel [u, v]; goal [x, y, z, psi] "
           "(NED m, rad; the several-point variants): the pose whose image of the points is the target"),
        "controller": _table({
            "variant": {"enum": list(VARIANTS)},
            "mode": {"enum": ["torque", "rate"]},
            "K1": GAIN_MATRIX, "K2": GAIN_MATRIX, "K5": GAIN_MATRIX,
            "K1_rate": GAIN_MATRIX, "K2_rate": GAIN_MATRIX,
            "k3": NON_NEGATIVE, "k4": NON_NEGATIVE, "alpha1": NON_NEGATIVE, "beta1": NON_NEGATIVE,
        }, "variant, mode and gains (controller.config.Gains)"),
        "estimator": _table({
            "n_params": {"type": "integer", "enum": [38, 39]},
            "lambda_mode": {"enum": ["scalar", "per_parameter"]},
            "lam": POSITIVE, "gamma": POSITIVE, "floor_rel": NON_NEGATIVE,
            "u2": {"enum": ["none", "det_barrier"]},
            "u2_rho": NON_NEGATIVE,
            "image_policy": {"enum": ["first", "sliding"]},
            "n_images": {"type": "integer", "minimum": 1},
            "image_period": POSITIVE,
            "integrator": {"enum": ["implicit", "euler"]},
            "learning": {"enum": ["none", "structured", "ls"]},
            "learn_period": POSITIVE, "learn_sigma": POSITIVE, "learn_prior_rel": POSITIVE,
            "learn_iters": {"type": "integer", "minimum": 1, "maximum": 50},
            "learn_tau_s": NON_NEGATIVE, "learn_max_step": POSITIVE, "learn_average": {"type": "boolean"}, "learn_restart_s": NON_NEGATIVE,
            "learn_restart_iters": {"type": "integer", "minimum": 1, "maximum": 500},
        }, "controller.config.EstimatorOptions"),
        "robust": _table({
            "k_img": NON_NEGATIVE, "v_max": POSITIVE, "filter_w": POSITIVE,
            "derotate": {"type": "boolean"}, "adapt": {"type": "boolean"},
            "image_integral_s": NON_NEGATIVE, "derotate_track_s": NON_NEGATIVE, "bias_gate_px": POSITIVE,
            "learn_jacobian": {"type": "boolean"}, "jacobian_window_s": POSITIVE,
            "jacobian_forget_s": POSITIVE, "jacobian_p0": POSITIVE, "jacobian_min_move_m": NON_NEGATIVE,
        }, "controller.config.RobustOptions"),
        "partitioned": _table({
            "k_psi": NON_NEGATIVE, "k_z": NON_NEGATIVE, "yaw_rate_max": POSITIVE,
            "climb_rate_max": POSITIVE, "height_hat_m": POSITIVE,
        }, "controller.config.PartitionedOptions (the several-point variants)"),
        "estimate": _table({
            "error": {"enum": list(ESTIMATE_KINDS)},
            "magnitude": {"type": "number", "minimum": 0, "exclusiveMaximum": 1},
            "seed": {"type": "integer", "minimum": 0},
            "mount_roll_deg": {"type": "number", "minimum": -45, "maximum": 45},
            "mount_pitch_deg": {"type": "number", "minimum": -45, "maximum": 45},
            "mount_yaw_deg": {"type": "number", "minimum": -45, "maximum": 45},
        }, "how theta_hat(0) is built from the true camera"),
    }),
}

_VALIDATOR = StrictValidator(SCENARIO_SCHEMA)


# --- problems -> text -------------------------------------------------------------------------

def key_path(parts: Iterable[Any]) -> str:
    """``["targets", "y_d", 0]`` -> ``"targets.y_d[0]"``."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _type_name(x: Any) -> str:
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, float) and not math.isfinite(x):
        return "not finite"
    return {str: "a string", int: "an integer", float: "a float", list: "an array",
            dict: "a table"}.get(type(x), type(x).__name__)


_WANTED = {"number": "a finite number", "integer": "an integer", "string": "a string",
           "boolean": "true or false", "array": "an array", "object": "a table"}


def _describe(schema: dict) -> str:
    if "enum" in schema:
        return "one of " + ", ".join(repr(v) for v in schema["enum"])
    if "oneOf" in schema:
        return schema.get("description") or " or ".join(_describe(s) for s in schema["oneOf"])
    t = schema.get("type")
    text = _WANTED.get(t, str(t))
    if t == "array" and "items" in schema:
        n = schema.get("minItems")
        if n is not None and n == schema.get("maxItems"):
            text = f"an array of {n} {_describe(schema['items']).removeprefix('a ')}s"
    bounds = []
    for key, op in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<")):
        if key in schema:
            bounds.append(f"{op} {schema[key]:g}")
    return text + (" " + " and ".join(bounds) if bounds else "")


def _unknown_key(path: str, key: str, known: Iterable[str], hint: str = "") -> str:
    known = sorted(known)
    where = f"{path}.{key}" if path else str(key)
    what = "unknown key" + (f": {hint}" if hint else "")
    close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
    if close:
        return f"{where}: {what} (did you mean {close[0]}?)"
    if len(known) <= 12:
        return f"{where}: {what}; known: {', '.join(known)}"
    return f"{where}: {what}"


def error_messages(error: jsonschema.ValidationError) -> list[str]:
    """One ``"key.path: ..."`` line per problem a jsonschema error stands for."""
    path = key_path(error.absolute_path)
    v, inst, sch = error.validator, error.instance, error.schema
    if v == "additionalProperties":
        known = sch.get("properties", {})
        return [_unknown_key(path, k, known, sch.get("unknownHint", "")) for k in inst if k not in known]
    if v == "oneOf":           # a gain: neither a number nor a pair; say what is wanted once
        return [f"{path}: must be {_describe(sch)}, got {inst!r}"]
    if v == "type":
        got = f"{inst!r} ({_type_name(inst)})"
        return [f"{path}: must be {_describe(sch)}, got {got}"]
    if v == "enum":
        return [f"{path}: must be {_describe(sch)}, got {inst!r}"]
    if v in ("minItems", "maxItems"):
        return [f"{path}: must be {_describe(sch)}, got {len(inst)} item(s)"]
    if v in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
        return [f"{path}: must be {_describe(sch)}, got {inst!r}"]
    return [f"{path or '(document)'}: {error.message}"]


def schema_problems(doc: Any, validator=_VALIDATOR) -> list[str]:
    """Every problem of ``doc`` against ``validator``'s schema, in document order."""
    errors = sorted(validator.iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path])
    out: list[str] = []
    for e in errors:
        out.extend(error_messages(e))
    return out


def problems_text(problems: list[str], source: str = "") -> str:
    """The one line of an error: ``"SOURCE: 2 problems: a.b: ...; c: ..."``."""
    head = f"{source}: " if source else ""
    if len(problems) == 1:
        return head + problems[0]
    return head + f"{len(problems)} problems: " + "; ".join(problems)


# --- the scenario -----------------------------------------------------------------------------

def scenario_problems(doc: Any) -> list[str]:
    """Every problem of a parsed scenario document: the schema, then the cross-key rules."""
    problems = schema_problems(doc)
    if not isinstance(doc, dict):
        return problems
    bad = {p.split(":", 1)[0] for p in problems}

    def ok(*paths: str) -> bool:
        return not any(p in bad for p in paths)

    def sec(name: str) -> dict:
        s = doc.get(name, {})
        return s if isinstance(s, dict) else {}

    run, plant, targets = sec("run"), sec("plant"), sec("targets")
    if ok("run", "run.period_s", "run.duration_s"):
        period = run.get("period_s", 0.002)
        duration = run.get("duration_s", 60.0)
        steps = int(round(duration / period))
        if steps < 1:
            problems.append(f"run.duration_s: {duration:g} s is less than one control period "
                            f"(period_s = {period:g} s)")
        elif steps > MAX_STEPS:
            problems.append(f"run: {duration:g} s at {period:g} s is {steps} control periods; "
                            f"at most {MAX_STEPS} (raise period_s or shorten duration_s)")
        if ok("run.input_delay_s") and run.get("input_delay_s", 0.0) > duration:
            problems.append(f"run.input_delay_s: {run['input_delay_s']:g} s is longer than the run "
                            f"({duration:g} s)")
    if ok("targets", "targets.y_d", "targets.y_d[0]", "targets.y_d[1]", "plant", "plant.img_width",
          "plant.img_height") and "y_d" in targets:
        w = plant.get("img_width", PARAMETER_DEFAULTS["img_width"])
        h = plant.get("img_height", PARAMETER_DEFAULTS["img_height"])
        u, v = targets["y_d"]
        if not (0 <= u < w and 0 <= v < h):
            problems.append(f"targets.y_d: [{u:g}, {v:g}] is outside the {w:g} x {h:g} px image "
                            f"(need 0 <= u < img_width and 0 <= v < img_height)")
    variant = sec("controller").get("variant", "paper")
    n_features = plant.get("n_features", 1)
    if ok("controller.variant", "plant.n_features", "targets.goal"):
        if variant in POINT_VARIANTS:
            if not (isinstance(n_features, (int, float)) and n_features >= 2):
                problems.append(f"plant.n_features: the variant {variant} needs at least 2 feature "
                                f"points (n_features = {n_features!r})")
            if "goal" not in targets:
                problems.append(f"targets.goal: the variant {variant} needs the goal pose [x, y, z, psi] "
                                "(NED m, rad) whose image of the points it servoes to")
        elif "goal" in targets:
            problems.append(f"targets.goal: only the several-point variants servo to a goal pose "
                            f"(variant = {variant!r} uses y_d, z_bar, psi_bar)")
    return problems


# --- the schema as a markdown table (docs/scenario.md) ---------------------------------------

def schema_markdown(schema: dict = SCENARIO_SCHEMA) -> str:
    """The schema as one markdown table (section | key | what it must be), as in docs/scenario.md."""
    rows = ["| section | key | must be |", "|---|---|---|"]
    for section, sub in schema["properties"].items():
        if sub.get("type") != "object":
            rows.append(f"| (top) | `{section}` | {_describe(sub)} |")
            continue
        if section == "plant":
            rows.append("| `[plant]` | any FMU parameter (docs/fmu_variables.md) | a finite number |")
            continue
        for key, s in sub["properties"].items():
            rows.append(f"| `[{section}]` | `{key}` | {_describe(s)} |")
    return "\n".join(rows) + "\n"
