"""Reference math for the FMU tests, written independently of the package's C code:
rotation matrices, the pinhole camera, closed forms, input sequences."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fmu_plant import (
    OUTPUT_NAMES,
    PARAMETER_DEFAULTS,
    Plant,
)


P = PARAMETER_DEFAULTS
M, G = P["m"], P["g"]
I_DIAG = np.array([P["Ixx"], P["Iyy"], P["Izz"]])
REPO = Path(__file__).resolve().parents[2]


# --- independent reference math -----------------------------------------------------------------


def rot_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R (body -> NED) = Rz(psi) Ry(theta) Rx(phi)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    rx = np.array([[1, 0, 0], [0, cf, -sf], [0, sf, cf]])
    ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rot_quat(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion via the Rodrigues form R = I + 2w[v]x + 2[v]x^2."""
    v = np.array([qx, qy, qz])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + 2 * qw * vx + 2 * vx @ vx


def pinhole(pos, R, feat, Rc, tc, a_u, a_v, u0, v0, W, H):  # noqa: ANN001, ANN201
    """Independent pinhole: homogeneous camera matrix N = K [Rc^T, -Rc^T tc] applied to the
    feature in body coordinates (T_h^-1 applied to the NED point), as in eq. 5."""
    Th = np.eye(4)
    Th[:3, :3] = R
    Th[:3, 3] = pos
    K = np.array([[a_u, 0, u0], [0, a_v, v0], [0, 0, 1.0]])
    N = K @ np.hstack([Rc.T, (-Rc.T @ tc)[:, None]])
    h = N @ np.linalg.solve(Th, np.append(feat, 1.0))
    depth = h[2]
    u, v = h[0] / depth, h[1] / depth
    visible = depth > 0 and 0 <= u < W and 0 <= v < H
    return u, v, depth, visible


def reaction_cancel_tau(u: float, p: dict[str, float] = P) -> tuple[float, float, float]:
    """tau with P tau = (c1 u + c2) e3: cancels the main-rotor reaction torque of eq. 4."""
    tz = (p["c1"] * u + p["c2"]) / p["l2"]
    return p["l3"] * tz / p["l1"], 0.0, tz


def run(plant: Plant, n: int, h: float, inputs=None) -> np.ndarray:  # noqa: ANN001
    """n steps; inputs(k) -> 4-tuple or a constant 4-tuple; returns the Real outputs per step."""
    rows = []
    for k in range(n):
        if inputs is not None:
            plant.set_inputs(*(inputs(k) if callable(inputs) else inputs))
        plant.do_step(h)
        rows.append(plant.outputs_array())
    return np.array(rows)


REAL_OUT = [n for n in OUTPUT_NAMES if n != "visible"]
IX = {n: i for i, n in enumerate(REAL_OUT)}


def wiggle(k: int) -> tuple[float, float, float, float]:
    """Inputs that change every step, like a controller's."""
    t = 0.002 * k
    return (M * G * (1 + 0.05 * math.sin(3 * t)), 0.02 * math.sin(5 * t), 0.03 * math.cos(4 * t), 2.7 + 0.1 * math.sin(t))


# --- build, packaging, FMI compliance -----------------------------------------------------------




def rejected(log: list[str], call) -> str:  # noqa: ANN001
    """Run the raw FMI ``call``; assert it returned fmi2Error / fmi3Error (3) and logged; return
    the last log message."""
    from fmpy.fmi1 import FMICallException

    del log[:]
    try:
        status = call()
    except FMICallException as e:
        status = e.status
    assert status == 3  # fmi2Error / fmi3Error
    assert log, "an error must be logged"
    return log[-1]


def call_symbol(f, name: str, *args):  # noqa: ANN001, ANN002, ANN202
    """Call an FMI function of the binary directly (also one FMPy does not offer for this kind)."""
    import ctypes

    fn = f.dll[name]
    fn.restype = ctypes.c_int
    return fn(ctypes.c_void_p(f.component), *args)
