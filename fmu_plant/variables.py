"""Single source of truth for the plant FMU's variables.

The build (:mod:`fmu_plant.build`) generates both ``modelDescription.xml`` and the C header
``variables_gen.h`` (value references, start values, names) from :data:`VARIABLES`, and
``docs/fmu_variables.md`` is written from it too (``helivs fmu-docs``).

Value references are assigned here once, in table order: all Real variables first (parameters,
inputs, outputs, state derivatives), then the Boolean outputs ``visible``, ``visible_2`` ...
``visible_8``. The C code only ever uses the generated ``VR_<name>`` macros, never literal numbers.

Feature points: the FMU has a fixed maximum of :data:`MAX_FEATURES` (8) points, numbered k = 1..8;
the parameter ``n_features`` (an integer 1..8, default 1) says how many are active (FMI 2.0 has no
structural parameters, so every point's variables always exist). Point 1 keeps the single-point
names (``feat_x/y/z``, ``img_u``, ``img_v``, ``depth``, ``visible``); point k >= 2 is
``feat_k_x/y/z``, ``img_u_k``, ``img_v_k``, ``depth_k``, ``visible_k`` (:func:`feature_names`).
The outputs of an inactive point (k > n_features) are 0 and its ``visible_k`` false.

Paper = the reference paper, eqs. 1-5; docs/model.md documents the choices for P, tau, c1 and c2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "Variable",
    "VARIABLES",
    "STATE_NAMES",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "PARAMETER_DEFAULTS",
    "UNITS",
    "C_Q",
    "D_Q",
    "by_name",
    "FMI3_EXTRA_VARIABLES",
    "MAX_FEATURES",
    "N_EVENT_INDICATORS_PER_FEATURE",
    "feature_names",
    "FEATURE_POSITION_NAMES",
    "FEATURE_OUTPUT_NAMES",
    "FEATURE_VISIBLE_NAMES",
]

#: Fixed maximum number of feature points (the one home of this number: generated into the C
#: header as HV_MAX_FEATURES). ``n_features`` (1..MAX_FEATURES) says how many are active.
MAX_FEATURES = 8
#: event indicators per feature point (depth, u min, u max, v min, v max: see model.c)
N_EVENT_INDICATORS_PER_FEATURE = 5


def feature_names(k: int) -> dict[str, str]:
    """FMU variable names of feature point ``k`` (1-based, 1..MAX_FEATURES), by role: ``feat_x``,
    ``feat_y``, ``feat_z`` (parameters, NED m), ``img_u``, ``img_v`` (px), ``depth`` (m),
    ``visible`` (Boolean). Point 1 has the single-point names (``feature_names(1)["img_u"] ==
    "img_u"``); point k >= 2 has ``feat_k_x``, ..., ``img_u_k``, ``img_v_k``, ``depth_k``,
    ``visible_k``."""
    if not (isinstance(k, int) and 1 <= k <= MAX_FEATURES):
        raise ValueError(f"feature point k must be an integer 1..{MAX_FEATURES}, not {k!r}")
    if k == 1:
        return {r: r for r in ("feat_x", "feat_y", "feat_z", "img_u", "img_v", "depth", "visible")}
    return {
        **{f"feat_{c}": f"feat_{k}_{c}" for c in "xyz"},
        **{r: f"{r}_{k}" for r in ("img_u", "img_v", "depth", "visible")},
    }


#: (feat_x, feat_y, feat_z) names of each point, k = 1..MAX_FEATURES
FEATURE_POSITION_NAMES: tuple[tuple[str, str, str], ...] = tuple(
    (f["feat_x"], f["feat_y"], f["feat_z"]) for f in map(feature_names, range(1, MAX_FEATURES + 1))
)
#: (img_u, img_v, depth) names of each point, k = 1..MAX_FEATURES
FEATURE_OUTPUT_NAMES: tuple[tuple[str, str, str], ...] = tuple(
    (f["img_u"], f["img_v"], f["depth"]) for f in map(feature_names, range(1, MAX_FEATURES + 1))
)
#: visible flag name of each point, k = 1..MAX_FEATURES
FEATURE_VISIBLE_NAMES: tuple[str, ...] = tuple(
    feature_names(k)["visible"] for k in range(1, MAX_FEATURES + 1)
)

# --- derived defaults (paper Section IV + docs/model.md) ------------------------------------------
M = 4.5
G = 9.81
C_Q = 0.00445  # main-rotor reaction torque coefficient, Q(u) = C_Q u^1.5 + D_Q  [N m / N^1.5]
D_Q = 0.63  # main-rotor reaction torque offset [N m]
# Q(u) linearised at hover u* = m g: Q ~ c1 u + c2
C1 = 1.5 * C_Q * math.sqrt(M * G)
C2 = C_Q * (M * G) ** 1.5 + D_Q - C1 * M * G
S = math.sqrt(0.5)  # exact 1/sqrt(2) so that Rc is orthonormal to ~1e-16


@dataclass(frozen=True)
class Variable:
    name: str
    causality: str  # parameter | input | output | local | independent (FMI 3.0 time only)
    variability: str  # fixed | continuous | discrete
    unit: str
    description: str
    symbol: str  # symbol in the paper / docs/model.md
    start: float | None = None
    type: str = "Real"  # Real | Boolean
    derivative_of: str | None = None  # for state derivatives: name of the state
    vr: int = -1  # assigned below

    @property
    def initial(self) -> str:
        if self.causality in ("parameter", "input"):
            return "exact"
        return "calculated"


def _p(name: str, start: float, unit: str, symbol: str, description: str) -> Variable:
    return Variable(name, "parameter", "fixed", unit, description, symbol, float(start))


_PARAMS = [
    _p("m", M, "kg", "m", "helicopter mass"),
    _p("g", G, "m/s2", "g", "gravitational acceleration (along +z NED, i.e. down)"),
    _p("Ixx", 0.17, "kg.m2", "I_11", "inertia about body x (I = diag(Ixx, Iyy, Izz))"),
    _p("Iyy", 0.15, "kg.m2", "I_22", "inertia about body y"),
    _p("Izz", 0.1, "kg.m2", "I_33", "inertia about body z"),
    _p("l1", 0.232, "m", "l_1 (P_11, P_22)", "main-rotor hub height above the centre of mass"),
    _p("l2", 0.735, "m", "l_2 (P_33)", "tail-rotor arm (behind the centre of mass)"),
    _p("l3", 0.0567, "m", "l_3 (-P_13)", "tail-rotor height above the centre of mass"),
    _p("c1", C1, "m", "c_1", "reaction-torque slope, 1.5 cQ sqrt(m g), cQ = 0.00445"),
    _p("c2", C2, "N.m", "c_2", "reaction-torque offset, cQ (m g)^1.5 + DQ - c1 m g, DQ = 0.63"),
    _p("a_u", 871.0, "px", "a_u (N)", "focal length in pixels, image u axis"),
    _p("a_v", 882.0, "px", "a_v (N)", "focal length in pixels, image v axis"),
    _p("u0", 382.0, "px", "u_0 (N)", "principal point u"),
    _p("v0", 280.0, "px", "v_0 (N)", "principal point v"),
    _p("img_width", 768.0, "px", "-", "image width: visible needs 0 <= img_u < img_width"),
    _p("img_height", 576.0, "px", "-", "image height: visible needs 0 <= img_v < img_height"),
]
_RC = [[-S, 0.0, S], [0.0, -1.0, 0.0], [S, 0.0, S]]
for _i in range(3):
    for _j in range(3):
        _PARAMS.append(
            _p(
                f"Rc_{_i + 1}{_j + 1}",
                _RC[_i][_j],
                "1",
                f"T_c rotation ({_i + 1},{_j + 1})",
                f"camera orientation in the body frame, row {_i + 1} column {_j + 1} "
                "(columns = camera axes in body axes; must be a proper rotation)",
            )
        )
for _k, _v in zip("xyz", (0.4, 0.0, 0.2)):
    _PARAMS.append(_p(f"tc_{_k}", _v, "m", f"T_c translation {_k}", f"camera position in the body frame, {_k}"))
_FEAT1 = (50.0, -50.0, -10.0)
for _k, _v in zip("xyz", _FEAT1):
    _PARAMS.append(_p(f"feat_{_k}", _v, "m", f"^i x_{_k}", f"feature point G in NED, {_k} (point 1)"))
_PARAMS.append(
    _p(
        "n_features",
        1.0,
        "1",
        "-",
        f"number of active feature points: an integer 1..{MAX_FEATURES} (fixed maximum "
        f"{MAX_FEATURES}; FMI 2.0 has no structural parameters); points above it output 0, "
        "visible false",
    )
)
# default positions of points 2..8: a 2 m square grid around point 1 at its height (inactive
# unless n_features says so)
_GRID = ((2.0, 0.0), (0.0, 2.0), (-2.0, 0.0), (0.0, -2.0), (2.0, 2.0), (-2.0, 2.0), (-2.0, -2.0))
assert len(_GRID) == MAX_FEATURES - 1
for _n, (_dx, _dy) in enumerate(_GRID, start=2):
    for _k, _v in zip("xyz", (_FEAT1[0] + _dx, _FEAT1[1] + _dy, _FEAT1[2])):
        _PARAMS.append(
            _p(f"feat_{_n}_{_k}", _v, "m", f"^i x_{_k} (point {_n})", f"feature point {_n} in NED, {_k}")
        )
for _k, _v in zip("xyz", (13.0, -55.0, -55.0)):
    _PARAMS.append(_p(f"{_k}0", _v, "m", f"^i xi_{_k}(0)", f"initial NED position {_k}"))
for _k in "xyz":
    _PARAMS.append(_p(f"v{_k}0", 0.0, "m/s", f"^i v_{_k}(0)", f"initial NED velocity {_k}"))
for _k, _s in (("phi", "phi"), ("theta", "theta"), ("psi", "psi")):
    _PARAMS.append(_p(f"{_k}0", 0.0, "rad", f"{_s}(0)", f"initial ZYX Euler angle {_k}"))
for _k in "pqr":
    _PARAMS.append(_p(f"{_k}0", 0.0, "rad/s", f"omega_{_k}(0)", f"initial body rate {_k}"))
_PARAMS.append(
    _p("h_max", 0.0005, "s", "-", "longest internal RK4 sub-step inside fmi2DoStep (co-simulation)")
)

_INPUTS = [
    Variable("u", "input", "continuous", "N", "main-rotor thrust (along -z body)", "u", 0.0),
    Variable("tau_x", "input", "continuous", "N", "tau_1 = u b1s: lateral flapping x thrust", "tau_1", 0.0),
    Variable("tau_y", "input", "continuous", "N", "tau_2 = u a1s: longitudinal flapping x thrust", "tau_2", 0.0),
    Variable("tau_z", "input", "continuous", "N", "tau_3 = T_T: tail-rotor thrust", "tau_3", 0.0),
]


def _o(name: str, unit: str, symbol: str, description: str, type_: str = "Real") -> Variable:
    variability = "continuous" if type_ == "Real" else "discrete"
    return Variable(name, "output", variability, unit, description, symbol, None, type_)


_OUTPUTS_REAL = [
    _o("x", "m", "^i xi_x", "NED position north (continuous state)"),
    _o("y", "m", "^i xi_y", "NED position east (continuous state)"),
    _o("z", "m", "^i xi_z", "NED position down (continuous state)"),
    _o("vx", "m/s", "^i v_x", "NED velocity north (continuous state)"),
    _o("vy", "m/s", "^i v_y", "NED velocity east (continuous state)"),
    _o("vz", "m/s", "^i v_z", "NED velocity down (continuous state)"),
    _o("phi", "rad", "phi (eta_1)", "roll, ZYX Euler from the quaternion"),
    _o("theta", "rad", "theta (eta_2)", "pitch, ZYX Euler from the quaternion"),
    _o("psi", "rad", "psi (eta_3)", "yaw, ZYX Euler from the quaternion"),
    _o("p", "rad/s", "omega_x", "body rate about x (continuous state)"),
    _o("q", "rad/s", "omega_y", "body rate about y (continuous state)"),
    _o("r", "rad/s", "omega_z", "body rate about z (continuous state)"),
    _o("qw", "1", "R (quaternion)", "attitude quaternion body->NED, scalar part (continuous state)"),
    _o("qx", "1", "R (quaternion)", "attitude quaternion body->NED, x (continuous state)"),
    _o("qy", "1", "R (quaternion)", "attitude quaternion body->NED, y (continuous state)"),
    _o("qz", "1", "R (quaternion)", "attitude quaternion body->NED, z (continuous state)"),
    _o("img_u", "px", "y_1", "feature pixel u (eq. 5); the projection even when not visible, 0 if depth == 0"),
    _o("img_v", "px", "y_2", "feature pixel v (eq. 5); the projection even when not visible, 0 if depth == 0"),
    _o("depth", "m", "c_z", "feature depth along the optical axis (eq. 5)"),
    *(
        _o(name, unit, sym + f" (point {_n})", f"point {_n}: " + desc)
        for _n in range(2, MAX_FEATURES + 1)
        for name, unit, sym, desc in (
            (f"img_u_{_n}", "px", "y_1", "pixel u (eq. 5) if active (n_features >= k), else 0"),
            (f"img_v_{_n}", "px", "y_2", "pixel v (eq. 5) if active (n_features >= k), else 0"),
            (f"depth_{_n}", "m", "c_z", "depth along the optical axis (eq. 5) if active, else 0"),
        )
    ),
    _o("acc_x", "m/s2", "-", "specific force, body x (accelerometer)"),
    _o("acc_y", "m/s2", "-", "specific force, body y (accelerometer)"),
    _o("acc_z", "m/s2", "-", "specific force, body z (accelerometer); -g in hover"),
]

STATE_NAMES: tuple[str, ...] = (
    "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "p", "q", "r",
)  # fmt: skip

_DERIVATIVES = [
    Variable(
        f"der({s})",
        "local",
        "continuous",
        next(o.unit for o in _OUTPUTS_REAL if o.name == s) + "/s"
        if s not in ("qw", "qx", "qy", "qz")
        else "1/s",
        f"time derivative of {s}",
        {"x": "eq. 1", "y": "eq. 1", "z": "eq. 1", "vx": "eq. 2", "vy": "eq. 2", "vz": "eq. 2",
         "p": "eq. 4", "q": "eq. 4", "r": "eq. 4"}.get(s, "eq. 3"),
        derivative_of=s,
    )
    for s in STATE_NAMES
]  # fmt: skip

_BOOL_OUTPUTS = [
    _o(
        "visible",
        "",
        "-",
        "feature in front of the camera (depth > 0) and inside the image",
        "Boolean",
    ),
    *(
        _o(
            f"visible_{_n}",
            "",
            "-",
            f"point {_n} active, in front of the camera (depth > 0) and inside the image",
            "Boolean",
        )
        for _n in range(2, MAX_FEATURES + 1)
    ),
]


def _assign() -> list[Variable]:
    out: list[Variable] = []
    for vr, v in enumerate(_PARAMS + _INPUTS + _OUTPUTS_REAL + _DERIVATIVES + _BOOL_OUTPUTS):
        out.append(Variable(**{**v.__dict__, "vr": vr}))
    return out


VARIABLES: tuple[Variable, ...] = tuple(_assign())
_BY_NAME = {v.name: v for v in VARIABLES}


def by_name(name: str) -> Variable:
    return _BY_NAME[name]


INPUT_NAMES: tuple[str, ...] = tuple(v.name for v in VARIABLES if v.causality == "input")
# the order of the issue / INTERFACES.md (value references are ordered differently: Booleans last)
OUTPUT_NAMES: tuple[str, ...] = tuple(
    "x y z vx vy vz phi theta psi p q r qw qx qy qz img_u img_v depth visible acc_x acc_y acc_z".split()
)
#: the outputs of points 2..MAX_FEATURES (not in OUTPUT_NAMES, which stays the single-point set
#: that the loops read every step; see Plant.features())
_EXTRA_FEATURE_OUTPUTS = {n for k in range(1, MAX_FEATURES) for n in (*FEATURE_OUTPUT_NAMES[k], FEATURE_VISIBLE_NAMES[k])}
assert set(OUTPUT_NAMES) | _EXTRA_FEATURE_OUTPUTS == {v.name for v in VARIABLES if v.causality == "output"}
assert not set(OUTPUT_NAMES) & _EXTRA_FEATURE_OUTPUTS
assert [v.name for v in VARIABLES if v.type == "Boolean"] == list(FEATURE_VISIBLE_NAMES)
PARAMETER_DEFAULTS: dict[str, float] = {
    v.name: float(v.start) for v in VARIABLES if v.causality == "parameter"  # type: ignore[arg-type]
}

# unit name -> SI base-unit exponents (FMI 2.0 BaseUnit attributes); None = no BaseUnit element
UNITS: dict[str, dict[str, int] | None] = {
    "kg": {"kg": 1},
    "m": {"m": 1},
    "s": {"s": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg.m2": {"kg": 1, "m": 2},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "m/s/s": {"m": 1, "s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s/s": {"rad": 1, "s": -2},
    "1/s": {"s": -1},
    "1": {},
    "px": None,
    "px.m": None,  # FMI 3.0 event indicators (pixels times metres of depth)
}

# --- FMI 3.0 only --------------------------------------------------------------------------------
# FMI 3.0 declares the independent variable (time) as a variable, and its event indicators are
# variables referenced by ModelStructure/EventIndicator. They take the value references after the
# table above (which the 2.0 and 3.0 FMUs share unchanged: same names, units, starts, VRs) and are
# not part of the FMI 2.0 FMU. The indicators are those of model.c (hv_event_indicators), in order:
# 5 per feature point (point 1: ei_depth ... ei_v_max, point k: ei_depth_k ... ei_v_max_k); those of
# an inactive point are 0.

def _ei(k: int) -> list[tuple[str, str, str]]:
    """The 5 event indicators of feature point k (1-based): names, units, descriptions."""
    f, sfx, i0 = feature_names(k), "" if k == 1 else f"_{k}", N_EVENT_INDICATORS_PER_FEATURE * (k - 1)
    u, v, d = f["img_u"], f["img_v"], f["depth"]
    pre = "" if k == 1 else f"point {k} (0 while inactive): "
    return [
        (f"ei_depth{sfx}", "m", f"{pre}event indicator z{i0} = {d} (visible needs > 0)"),
        (f"ei_u_min{sfx}", "px.m", f"{pre}event indicator z{i0 + 1} = a_u p_c,x + u0 p_c,z (>= 0 <=> {u} >= 0)"),
        (f"ei_u_max{sfx}", "px.m",
         f"{pre}event indicator z{i0 + 2} = (img_width - u0) p_c,z - a_u p_c,x (> 0 <=> {u} < img_width)"),
        (f"ei_v_min{sfx}", "px.m", f"{pre}event indicator z{i0 + 3} = a_v p_c,y + v0 p_c,z (>= 0 <=> {v} >= 0)"),
        (f"ei_v_max{sfx}", "px.m",
         f"{pre}event indicator z{i0 + 4} = (img_height - v0) p_c,z - a_v p_c,y (> 0 <=> {v} < img_height)"),
    ]


_EI = [e for k in range(1, MAX_FEATURES + 1) for e in _ei(k)]
assert len(_EI) == N_EVENT_INDICATORS_PER_FEATURE * MAX_FEATURES
FMI3_EXTRA_VARIABLES: tuple[Variable, ...] = tuple(
    Variable(**{**v.__dict__, "vr": len(VARIABLES) + i})
    for i, v in enumerate(
        [Variable("time", "independent", "continuous", "s", "simulation time", "t")]
        + [Variable(n, "local", "continuous", u, d, "-") for n, u, d in _EI]
    )
)
assert not {v.name for v in FMI3_EXTRA_VARIABLES} & set(_BY_NAME)
