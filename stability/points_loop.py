"""The several-point loop for its linearisation: one control period of the direct loop over
the FMU's Model Exchange interface, its state coordinates and their central differences
(used by stability.points and stability.points_margins).

State (:data:`STATE_LABELS`, 29): the plant's 12 (NED position m and velocity m/s, the body-axis
attitude error of the quaternion chart rad, body rates rad/s) and the controller's 17: thrust u
N and its rate u' N/s and u'' N/s^2 (held over a period), the robust reference filter's rows
r_f, r_f', r_f'', r_f''' (NED, m/s and derivatives), and the moving targets z_bar m and psi_bar
rad. The paper-points variants (controller/paper_points.py) have no reference filter: their
state is the plant's 12 and u, u', u'', z_bar, psi_bar (:data:`STACKED_STATE_LABELS`, 17), and
they are analysed **frozen** ("paper-points-noadapt", Theta-hat held at theta0): with eq. 37 on,
the 119 entries of Theta-hat would be states too, most of them unobservable from the hover at the
goal (an eigenvalue 1 per direction the stored images do not excite), so the linearisation would
say "marginal" about the estimator rather than anything about the loop. The robust law's learned Jacobian is frozen at its theta-hat value (``learn_jacobian`` off,
as stability.controller_lin.frozen_config does for the single point: at rest the RLS makes no
update); its PI integral and tilt tracking are off in the several-point scenario.
"""
from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from controller import make_controller
from controller.config import POINT_VARIANTS, STACKED_VARIANTS
from controller.paper import P_PSI_BAR, P_Z_BAR, S_DDU, S_DU, S_U
from controller.types import MEASUREMENT_LAYOUT
from fmu_plant import Plant, ensure_fmu

from .common import PLANT_STATES, StabilityError

#: the closed loop's state, in A's order (module docstring)
STATE_LABELS = PLANT_STATES + ("u", "du", "ddu") + tuple(
    f"{row}_{axis}" for row in ("rf", "rf1", "rf2", "rf3") for axis in "ned") + ("z_bar", "psi_bar")
#: central-difference step of each state, in its unit
FD_STEPS = np.array([1e-4] * 3 + [1e-5] * 3 + [1e-6] * 3 + [1e-6] * 3 + [1e-4, 1e-4, 1e-3]
                  + [1e-6] * 12 + [1e-4, 1e-6])
#: the closed loop's state with the paper-points law (no reference filter), and its steps
STACKED_STATE_LABELS = PLANT_STATES + ("u", "du", "ddu", "z_bar", "psi_bar")
STACKED_FD_STEPS = np.r_[FD_STEPS[:15], FD_STEPS[-2:]]


@dataclasses.dataclass
class Snapshot:
    """The closed loop at a period boundary: FMU continuous states (13, ME order), controller
    (a deep copy), time, s."""

    x: np.ndarray
    ctrl: object
    t: float


class PointsLoop:
    """One control period of the direct loop over the FMU's Model Exchange interface."""

    def __init__(self, scenario, fmu_path=None):
        cfg = scenario.controller_cfg
        if cfg.variant not in POINT_VARIANTS:
            raise StabilityError(f"stability.points analyses {POINT_VARIANTS}, not {cfg.variant!r}")
        self.cfg = dataclasses.replace(cfg, robust=dataclasses.replace(cfg.robust, learn_jacobian=False))
        stacked = cfg.variant in STACKED_VARIANTS
        if stacked:                       # analysed frozen (module docstring)
            self.cfg = dataclasses.replace(self.cfg, variant="paper-points-noadapt")
        self.labels = STACKED_STATE_LABELS if stacked else STATE_LABELS
        self.steps = STACKED_FD_STEPS if stacked else FD_STEPS
        self.h = scenario.period_s
        self.plant = Plant(fmu_path or ensure_fmu(), scenario.plant_params, interface="me",
                           instance_name="stability-points")
        names = self.plant.output_vector_names
        self._idx = np.array([names.index(n) for n in MEASUREMENT_LAYOUT])
        self._z = np.empty(len(MEASUREMENT_LAYOUT))

    def close(self) -> None:
        self.plant.close()

    def start(self) -> Snapshot:
        """The scenario's initial state with a fresh controller."""
        return Snapshot(self.plant.continuous_states(), make_controller(self.cfg), 0.0)

    def command(self, ctrl, t: float) -> np.ndarray:
        """The command (u, tau_x, tau_y, tau_z) (4,), N, of ``ctrl`` (stepped in place at t) on
        the plant's current outputs and points."""
        p = self.plant
        p.output_vector().take(self._idx, out=self._z)
        px, depth, vis = p.features()
        cmd = ctrl.step_points(t, self._z, px, depth, vis)
        return np.array([cmd.u, *cmd.tau])

    def apply(self, u: np.ndarray) -> None:
        """One period of the plant from its current state with the inputs ``u`` (4,) held."""
        self.plant.set_inputs(*u)
        self.plant.do_step(self.h)

    def _advance(self, ctrl, t: float) -> None:
        """One period from the plant's current state: ``ctrl`` steps in place at t."""
        self.apply(self.command(ctrl, t))

    def period(self, s: Snapshot) -> Snapshot:
        """The snapshot one period later (``s`` is not changed)."""
        return self.run(s, self.h)

    def run(self, s: Snapshot, duration_s: float) -> Snapshot:
        """The snapshot after ``duration_s`` (``s`` is not changed: its controller is copied)."""
        ctrl, t = copy.deepcopy(s.ctrl), s.t
        self.plant.set_continuous_states(s.x)
        for _ in range(int(round(duration_s / self.h))):
            self._advance(ctrl, t)
            t += self.h
        return Snapshot(self.plant.continuous_states(), ctrl, t)


def ctrl_vec(ctrl) -> np.ndarray:
    """The controller's dynamic states (module docstring): 17 with the robust chain's reference
    filter ``_f``, 5 without (paper-points)."""
    inner = ctrl.inner
    st, prm = inner._st, inner._prm
    f = inner._f.ravel() if hasattr(inner, "_f") else np.zeros(0)
    return np.concatenate([[st[S_U], st[S_DU], st[S_DDU]], f, [prm[P_Z_BAR], prm[P_PSI_BAR]]])


def set_ctrl_vec(ctrl, c: np.ndarray) -> None:
    inner = ctrl.inner
    inner._st[S_U], inner._st[S_DU], inner._st[S_DDU] = c[0], c[1], c[2]
    if hasattr(inner, "_f"):
        inner._f[:] = c[3:15].reshape(4, 3)
    inner._prm[P_Z_BAR], inner._prm[P_PSI_BAR] = c[-2], c[-1]


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def perturbed(s: Snapshot, d: np.ndarray) -> Snapshot:
    """``s`` moved by d (the loop's labels) in STATE_LABELS coordinates (attitude through the chart)."""
    x = s.x.copy()
    x[0:6] += d[0:6]
    a = d[6:9]
    ang = float(np.linalg.norm(a))
    dq = np.r_[math.cos(ang / 2), (math.sin(ang / 2) / ang) * a if ang > 0 else np.zeros(3)]
    x[6:10] = _quat_mul(x[6:10], dq)
    x[10:13] += d[9:12]
    ctrl = copy.deepcopy(s.ctrl)
    set_ctrl_vec(ctrl, ctrl_vec(ctrl) + d[12:])
    return Snapshot(x, ctrl, s.t)


def coords(s: Snapshot, ref: Snapshot) -> np.ndarray:
    """``s`` in STATE_LABELS coordinates relative to ``ref`` (attitude: the chart at ref)."""
    q0 = ref.x[6:10]
    dq = _quat_mul(q0 * np.array([1.0, -1.0, -1.0, -1.0]), s.x[6:10])     # q0^* (x) q
    att = 2.0 * dq[1:] * (1.0 if dq[0] >= 0 else -1.0)
    return np.concatenate([s.x[0:6] - ref.x[0:6], att, s.x[10:13] - ref.x[10:13],
                           ctrl_vec(s.ctrl) - ctrl_vec(ref.ctrl)])


def linearize_points(loop: PointsLoop, eq: Snapshot) -> np.ndarray:
    """The sampled closed loop's A (29, 29; 17 for paper-points: ``loop.labels``) at ``eq`` by
    central differences of one period."""
    nxt = loop.period(eq)
    n = len(loop.labels)
    A = np.empty((n, n))
    for j in range(n):
        d = np.zeros(n)
        d[j] = loop.steps[j]
        plus = coords(loop.period(perturbed(eq, d)), nxt)
        minus = coords(loop.period(perturbed(eq, -d)), nxt)
        A[:, j] = (plus - minus) / (2 * loop.steps[j])
    return A
