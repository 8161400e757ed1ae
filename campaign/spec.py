"""Campaign files (TOML) -> a :class:`CampaignSpec` -> one :class:`RunTask` per co-simulation.

A campaign names a base scenario, fixed overrides, one or more controller variants and
distributions over scenario fields addressed as ``"section.key"`` (``"targets.y_d[0]"`` for one
element of a list field; ``"camera.roll_deg"`` / ``pitch_deg`` / ``yaw_deg`` rotate the mounted
camera, see :func:`apply_fields`). See ``docs/campaign.md`` and ``campaigns/robustness.toml``::

    name = "example"
    scenario = "paper"            # scenario name (scenarios/) or path (relative to this file)
    seed = 1
    runs = 20                     # per variant and per grid cell

    [base]                        # fixed overrides, "section.key" = value (or nested tables)
    "run.duration_s" = 20.0
    "estimate.error" = "random"

    [[variant]]                   # controller variants run side by side on the same samples
    name = "paper"
    "controller.variant" = "paper"

    [params]
    "estimate.magnitude" = { dist = "grid", values = [0.3, 0.5] }
    "estimate.seed"      = { dist = "randint", low = 0, high = 1000000 }
    "plant.x0"           = { dist = "uniform", low = 8.0, high = 18.0 }
    "plant.psi0"         = { dist = "normal", mean = 0.0, std = 0.05 }
    "run.period_s"       = { dist = "choice", values = [0.002, 0.004] }

Run numbering. Grid parameters form a full factorial of ``n_cells`` cells (in file order, the
last one varying fastest); each cell gets ``runs`` replicates. Run ``index`` in
``[0, n_cells * runs)`` is ``cell = index // runs``, ``replicate = index % runs``. Random
parameters are drawn from ``numpy.random.default_rng(SeedSequence(seed, spawn_key=(replicate,
crc32(field))))``: a run's values follow from ``(seed, index)`` alone, do not depend on the other
parameters or their order, and are the same for every variant and every grid cell (common random
numbers: paper vs robust, 30 % vs 50 %, are compared on identical draws).
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from run_core.scenario import (
    ScenarioError,
    build_scenario,
    camera_from_params,
    read_document,
    resolve_path,
)
from run_core.schema import StrictValidator, problems_text, scenario_problems, schema_problems

DIST_KINDS = ("uniform", "normal", "loguniform", "randint", "choice", "grid")
TRANSPORTS = ("direct", "memory", "udp", "serial")
#: Scenario sections a field may address (run_core.scenario) plus the campaign's virtual "camera".
SCENARIO_SECTIONS = {"run", "plant", "targets", "controller", "estimator", "robust", "estimate"}
CAMERA_FIELDS = {"roll_deg", "pitch_deg", "yaw_deg"}
_FIELD_RE = re.compile(r"^([a-z_]+)\.([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


class CampaignError(ValueError):
    """A campaign file is malformed, names an unknown field or a bad distribution."""


def parse_field(name: str) -> tuple[str, str, int | None]:
    """``"plant.x0"`` -> ("plant", "x0", None); ``"targets.y_d[1]"`` -> ("targets", "y_d", 1)."""
    m = _FIELD_RE.match(name)
    if not m:
        raise CampaignError(f"field {name!r}: expected 'section.key' or 'section.key[i]'")
    section, key, idx = m.group(1), m.group(2), m.group(3)
    if section == "camera":
        if key not in CAMERA_FIELDS or idx is not None:
            raise CampaignError(f"field {name!r}: the virtual camera section has {sorted(CAMERA_FIELDS)}")
    elif section not in SCENARIO_SECTIONS:
        raise CampaignError(f"field {name!r}: unknown section {section!r}; known: "
                            f"{sorted(SCENARIO_SECTIONS | {'camera'})}")
    return section, key, None if idx is None else int(idx)


@dataclass(frozen=True)
class Distribution:
    """One sampled field. ``kind`` in DIST_KINDS; ``args`` its parameters (validated)."""

    field: str
    kind: str
    args: dict

    @staticmethod
    def from_toml(name: str, value) -> "Distribution":
        parse_field(name)
        if not isinstance(value, dict) or "dist" not in value:
            raise CampaignError(f"[params] {name!r}: expected a table with 'dist' (one of {DIST_KINDS}); "
                                f"put constants in [base]")
        args = dict(value)
        kind = args.pop("dist")
        need = {"uniform": {"low", "high"}, "loguniform": {"low", "high"}, "randint": {"low", "high"},
                "normal": {"mean", "std"}, "choice": {"values"}, "grid": {"values"}}
        allowed = {"uniform": set(), "loguniform": set(), "randint": set(), "normal": {"low", "high"},
                   "choice": {"weights"}, "grid": set()}
        if kind not in need:
            raise CampaignError(f"[params] {name!r}: unknown dist {kind!r}; known: {DIST_KINDS}")
        missing = need[kind] - set(args)
        extra = set(args) - need[kind] - allowed[kind] - {"report"}
        if missing or extra:
            raise CampaignError(f"[params] {name!r}: dist {kind!r} needs {sorted(need[kind])}"
                                f"{' (optional ' + str(sorted(allowed[kind])) + ')' if allowed[kind] else ''}; "
                                f"missing {sorted(missing)}, unknown {sorted(extra)}")
        if kind in ("choice", "grid"):
            vals = args["values"]
            if not isinstance(vals, list) or not vals:
                raise CampaignError(f"[params] {name!r}: 'values' must be a non-empty list")
            if "weights" in args:
                w = np.asarray(args["weights"], float)
                if w.shape != (len(vals),) or (w < 0).any() or not w.sum() > 0:
                    raise CampaignError(f"[params] {name!r}: 'weights' must be {len(vals)} non-negative numbers")
        else:
            for k in need[kind] | (allowed[kind] & set(args)):
                if not isinstance(args[k], (int, float)) or isinstance(args[k], bool) or not math.isfinite(args[k]):
                    raise CampaignError(f"[params] {name!r}: {k} must be a finite number")
            if kind in ("uniform", "loguniform") and not args["low"] < args["high"]:
                raise CampaignError(f"[params] {name!r}: need low < high")
            if kind == "loguniform" and not args["low"] > 0:
                raise CampaignError(f"[params] {name!r}: loguniform needs low > 0")
            if kind == "randint" and not (int(args["low"]) == args["low"] and int(args["high"]) == args["high"]
                                          and args["low"] < args["high"]):
                raise CampaignError(f"[params] {name!r}: randint needs integers low < high (high exclusive)")
            if kind == "normal" and not args["std"] >= 0:
                raise CampaignError(f"[params] {name!r}: std must be >= 0")
            if kind == "normal" and "low" in args and "high" in args and not args["low"] < args["high"]:
                raise CampaignError(f"[params] {name!r}: need low < high")
        if "report" in args and not isinstance(args["report"], bool):
            raise CampaignError(f"[params] {name!r}: 'report' must be true or false")
        return Distribution(name, kind, args)

    def extremes(self) -> list:
        """The values at the ends of this distribution (what :meth:`CampaignSpec.validate` checks)."""
        a, k = self.args, self.kind
        if k in ("choice", "grid"):
            return list(a["values"])
        if k == "randint":
            return [int(a["low"]), int(a["high"]) - 1]
        if k == "normal":
            return [a["mean"]] + [a[b] for b in ("low", "high") if b in a]
        return [a["low"], a["high"]]

    @property
    def is_grid(self) -> bool:
        return self.kind == "grid"

    @property
    def reported(self) -> bool:
        """Whether the report plots convergence against this field (randint seeds: not by default)."""
        return bool(self.args.get("report", self.kind != "randint"))

    def sample(self, rng: np.random.Generator):
        """One draw (not for grids). Normal draws are clipped to [low, high] when given."""
        a, k = self.args, self.kind
        if k == "uniform":
            return float(rng.uniform(a["low"], a["high"]))
        if k == "loguniform":
            return float(math.exp(rng.uniform(math.log(a["low"]), math.log(a["high"]))))
        if k == "randint":
            return int(rng.integers(int(a["low"]), int(a["high"])))
        if k == "normal":
            v = float(rng.normal(a["mean"], a["std"]))
            return float(min(max(v, a.get("low", -math.inf)), a.get("high", math.inf)))
        if k == "choice":
            vals = a["values"]
            p = None
            if "weights" in a:
                w = np.asarray(a["weights"], float)
                p = w / w.sum()
            return vals[int(rng.choice(len(vals), p=p))]
        raise CampaignError(f"{self.field}: a grid is not sampled")


@dataclass(frozen=True)
class Variant:
    """A named set of overrides (typically ``controller.variant``) run on every sample."""

    name: str
    overrides: dict


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (picklable, no file access needed)."""

    run_id: str
    variant: str
    index: int
    cell: int
    replicate: int
    values: dict            # sampled field -> value (grid values included)
    doc: dict               # the complete scenario document, ready for build_scenario
    transport: str
    converged_px: float
    keep_dir: str | None = None


@dataclass
class CampaignSpec:
    """A parsed campaign; see the module docstring for the file format."""

    name: str
    description: str
    scenario: str
    scenario_doc: dict
    seed: int
    runs: int
    base: dict
    variants: list[Variant]
    params: list[Distribution]
    converged_px: float = 1.0
    transport: str = "direct"
    keep_runs: bool = False
    retries: int = 2
    source: str = ""
    grid: list[Distribution] = field(init=False)
    random: list[Distribution] = field(init=False)

    def __post_init__(self) -> None:
        self.grid = [d for d in self.params if d.is_grid]
        self.random = [d for d in self.params if not d.is_grid]

    # --- sizes and numbering ---------------------------------------------------------------
    @property
    def cells(self) -> list[dict]:
        """The grid cells in order (one empty cell when there is no grid)."""
        return [dict(zip((d.field for d in self.grid), combo))
                for combo in itertools.product(*(d.args["values"] for d in self.grid))]

    @property
    def runs_per_variant(self) -> int:
        return len(self.cells) * self.runs

    @property
    def total_runs(self) -> int:
        return len(self.variants) * self.runs_per_variant

    def sample(self, index: int) -> dict:
        """The sampled values of run ``index`` (same for every variant): grid + random fields."""
        if not 0 <= index < self.runs_per_variant:
            raise IndexError(f"run index {index} outside [0, {self.runs_per_variant})")
        cell, rep = divmod(index, self.runs)
        values = dict(self.cells[cell])
        for d in self.random:
            ss = np.random.SeedSequence(self.seed, spawn_key=(rep, zlib.crc32(d.field.encode())))
            values[d.field] = d.sample(np.random.default_rng(ss))
        return {d.field: values[d.field] for d in self.params}     # file order

    def scenario_document(self, variant: Variant, values: dict) -> dict:
        """Base scenario <- [base] <- variant overrides <- sampled values."""
        doc = copy.deepcopy(self.scenario_doc)
        doc["name"] = f"{self.name}:{variant.name}"
        apply_fields(doc, self.base)
        apply_fields(doc, variant.overrides)
        apply_fields(doc, values)
        return doc

    def task(self, variant: Variant | str, index: int, keep_root: str | Path | None = None) -> RunTask:
        """The :class:`RunTask` of (variant, index)."""
        if isinstance(variant, str):
            variant = self.variant(variant)
        values = self.sample(index)
        cell, rep = divmod(index, self.runs)
        run_id = f"{variant.name}/{index:05d}"
        keep = None
        if keep_root is not None and self.keep_runs:
            keep = str(Path(keep_root) / "runs" / variant.name / f"{index:05d}")
        return RunTask(run_id=run_id, variant=variant.name, index=index, cell=cell, replicate=rep,
                       values=values, doc=self.scenario_document(variant, values),
                       transport=self.transport, converged_px=self.converged_px, keep_dir=keep)

    def tasks(self, keep_root: str | Path | None = None) -> list[RunTask]:
        """All runs, interleaved (replicate, cell, variant) so that a partial campaign is balanced."""
        out = []
        for rep in range(self.runs):
            for cell in range(len(self.cells)):
                for v in self.variants:
                    out.append(self.task(v, cell * self.runs + rep, keep_root))
        return out

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise KeyError(name)

    # --- identity ------------------------------------------------------------------------------
    def canonical(self) -> dict:
        """Everything that determines the runs' results (for the resume check)."""
        return {"name": self.name, "scenario_doc": self.scenario_doc, "seed": self.seed, "runs": self.runs,
                "base": self.base, "variants": [[v.name, v.overrides] for v in self.variants],
                "params": [[d.field, d.kind, d.args] for d in self.params],
                "converged_px": self.converged_px, "transport": self.transport}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True, default=str).encode()).hexdigest()

    def validate(self) -> None:
        """Check the campaign's scenarios before any run: the first run of every variant is
        built, and the scenario schema (run_core.schema) is checked on the documents at the ends
        of every distribution (low and high of uniform, loguniform, randint; every value of
        choice and grid; the mean and the clip bounds of normal), so a sampled value outside a
        field's range is refused up front. One CampaignError lists every problem."""
        problems: list[str] = []
        for v in self.variants:
            t = self.task(v, 0)
            try:
                build_scenario(copy.deepcopy(t.doc), source=self.source)
            except (ScenarioError, ValueError, KeyError, TypeError) as exc:
                problems.append(f"variant {v.name!r}, run 0: the scenario does not build: {exc}")
            for d in self.params:
                for value in d.extremes():
                    doc = self.scenario_document(v, {**t.values, d.field: value})
                    for p in scenario_problems(doc):
                        problems.append(f"variant {v.name!r}, [params] {d.field!r} = {value!r}: {p}")
        if problems:
            raise CampaignError(problems_text(list(dict.fromkeys(problems)), self.source))


def _flatten(table: dict, where: str) -> dict:
    """``{"run": {"duration_s": 1}, "plant.x0": 2}`` -> ``{"run.duration_s": 1, "plant.x0": 2}``."""
    out = {}
    for k, v in table.items():
        if "." in k:
            out[k] = v
        elif isinstance(v, dict) and "dist" not in v:
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = v2
        else:
            raise CampaignError(f"{where}: {k!r} is not 'section.key' (nor a [section] table)")
    for k in out:
        parse_field(k)
    return out


def _rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def apply_fields(doc: dict, fields: dict) -> dict:
    """Set ``"section.key"`` / ``"section.key[i]"`` values in a scenario document (in place).

    The virtual fields ``camera.roll_deg``, ``camera.pitch_deg``, ``camera.yaw_deg`` rotate the
    camera mount in body axes: ``Rc <- Rz(yaw) Ry(pitch) Rx(roll) @ Rc`` (Rc as the document or
    the FMU defaults have it), written back as plant.Rc_11..Rc_33 so it stays a proper rotation.
    The controller's initial estimate is built from the camera the plant then renders, so this
    moves the geometry of the task; the calibration error is [estimate].
    """
    cam = {}
    for name, value in fields.items():
        section, key, idx = parse_field(name)
        if section == "camera":
            cam[key] = float(value)
            continue
        sec = doc.setdefault(section, {})
        if idx is None:
            sec[key] = value
        else:
            if not isinstance(sec.get(key), list):
                raise CampaignError(f"field {name!r}: {section}.{key} is not a list in the base scenario; "
                                    f"set it in [base] first")
            if idx >= len(sec[key]):
                raise CampaignError(f"field {name!r}: index out of range (length {len(sec[key])})")
            sec[key] = list(sec[key])
            sec[key][idx] = value
    if cam:
        plant = doc.setdefault("plant", {})
        rc = camera_from_params({k: float(v) for k, v in plant.items() if k.startswith("Rc_")}).Rc
        r = _rotation_zyx(*(math.radians(cam.get(k, 0.0)) for k in ("roll_deg", "pitch_deg", "yaw_deg")))
        rc = r @ rc
        for i in range(3):
            for j in range(3):
                plant[f"Rc_{i + 1}{j + 1}"] = float(rc[i, j])
    return doc


_FIELD_TABLE = {"type": "object", "description": "'section.key' = value, or [section] tables"}
CAMPAIGN_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "helivs campaign",
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "name": {"type": "string", "minLength": 1},
        "description": {"type": "string"},
        "scenario": {"type": "string", "minLength": 1},
        "seed": {"type": "integer", "minimum": 0},
        "runs": {"type": "integer", "minimum": 1, "maximum": 1_000_000},
        "converged_px": {"type": "number", "exclusiveMinimum": 0},
        "transport": {"enum": list(TRANSPORTS)},
        "keep_runs": {"type": "boolean"},
        "retries": {"type": "integer", "minimum": 0, "maximum": 100},
        "base": _FIELD_TABLE,
        "variant": {"type": "array", "minItems": 1, "items": {"type": "object"}},
        "params": _FIELD_TABLE,
    },
}
_VALIDATOR = StrictValidator(CAMPAIGN_SCHEMA)


#: The shipped campaigns: package data (``campaign/specs/*.toml``; the repository's top-level
#: ``campaigns/`` is a symbolic link to it).
CAMPAIGN_DIR = Path(__file__).resolve().parent / "specs"


def campaign_names() -> list[str]:
    """The shipped campaigns' names (``robustness``, ``smoke``)."""
    return sorted(p.stem for p in CAMPAIGN_DIR.glob("*.toml"))


def resolve_campaign(spec: str | Path) -> Path:
    """A campaign file path, or the name of a shipped campaign (``smoke`` -> campaign/specs/smoke.toml)."""
    p = Path(spec)
    candidate = CAMPAIGN_DIR / f"{spec}.toml"
    if p.suffix != ".toml" and p.name == str(spec) and not p.exists() and candidate.is_file():
        return candidate
    if not p.exists() and p.suffix != ".toml":
        raise CampaignError(f"no campaign file {str(spec)!r}: give a path to a .toml file or the name of a "
                            f"shipped one: {', '.join(campaign_names())} (in {CAMPAIGN_DIR})")
    return p


def load_campaign(path: str | Path, runs: int | None = None, duration_s: float | None = None,
                  seed: int | None = None) -> CampaignSpec:
    """Parse a campaign file (or a shipped campaign by name); ``runs`` / ``duration_s`` / ``seed``
    override the file's."""
    p = resolve_campaign(path)
    try:
        doc = read_document(p)
    except ScenarioError as exc:
        raise CampaignError(str(exc).replace("not a scenario file", "not a campaign file")) from None
    return build_campaign(doc, base_dir=p.parent, source=str(p), runs=runs, duration_s=duration_s, seed=seed)


def build_campaign(doc: dict, base_dir: str | Path = ".", source: str = "", runs: int | None = None,
                   duration_s: float | None = None, seed: int | None = None) -> CampaignSpec:
    """Build a :class:`CampaignSpec` from a parsed campaign document (checked against
    :data:`CAMPAIGN_SCHEMA` and the distribution rules: one CampaignError lists every problem)."""
    doc = dict(doc)
    if seed is not None:
        doc["seed"] = seed
    if runs is not None:
        doc["runs"] = runs
    problems = schema_problems(doc, _VALIDATOR)
    if problems:
        raise CampaignError(problems_text(problems, source))

    def collect(fn, *a):
        try:
            return fn(*a)
        except CampaignError as exc:
            problems.append(str(exc))
            return None

    scen = doc.get("scenario", "paper")
    cand = Path(base_dir) / scen
    scenario_doc = None
    try:
        spath = cand if cand.suffix == ".toml" and cand.is_file() else resolve_path(scen)
        scenario_doc = read_document(spath)
    except ScenarioError as exc:
        problems.append(f"scenario: {exc}")
        spath = Path(scen)
    base = collect(_flatten, doc.get("base", {}), "[base]") or {}
    if duration_s is not None:
        base["run.duration_s"] = float(duration_s)
    variants = []
    for i, v in enumerate(doc.get("variant", [{"name": "default"}])):
        v = dict(v)
        name = v.pop("name", None)
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
            problems.append(f"variant[{i}].name: needs a name of letters, digits, _ . + -, got {name!r}")
            continue
        fields = collect(_flatten, v, f"[[variant]] {name!r}")
        variants.append(Variant(name, fields or {}))
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        problems.append(f"variant: names must be unique, got {names}")
    flat = collect(_flatten, doc.get("params", {}), "[params]") or {}
    params = [d for d in (collect(Distribution.from_toml, k, v) for k, v in flat.items()) if d is not None]
    if problems:
        raise CampaignError(problems_text(problems, source))
    return CampaignSpec(name=str(doc.get("name", Path(source).stem or "campaign")),
                        description=str(doc.get("description", "")), scenario=str(spath),
                        scenario_doc=scenario_doc, seed=doc.get("seed", 0), runs=doc.get("runs", 10),
                        base=base, variants=variants, params=params,
                        converged_px=float(doc.get("converged_px", 1.0)),
                        transport=doc.get("transport", "direct"), keep_runs=bool(doc.get("keep_runs", False)),
                        retries=doc.get("retries", 2), source=source)
