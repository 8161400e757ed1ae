"""The controller linearised at the equilibrium, theta-hat frozen (:func:`linearize_controller`).

The adapter :class:`_Adapter` reads and writes the integrated states of the controller objects.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np

from controller import make_controller
from controller.scenario_camera import theta_true
from controller.types import Measurement

from .common import MEAS_NAMES, PLANT_INPUTS, StabilityError, _ss
from .equilibrium import Equilibrium

# ------------------------------------------------------------------------------------------
# controller linearisation

def estimate_theta(scenario, estimate="scenario") -> np.ndarray:
    """theta-hat at which the controller is frozen.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
    estimate : "scenario" | "true" | float | array_like
        "scenario": the scenario's initial estimate theta0; "true": the true parameters of the
        scenario's camera; a float s: s * theta_true component-wise (n33 stays 1 with 38
        parameters, as ``initial_theta(kind="uniform_*")``); an array: used as given.

    Returns
    -------
    ndarray, shape (38,) or (39,)
    """
    cfg = scenario.controller_cfg
    n = cfg.estimator.n_params
    if isinstance(estimate, str):
        if estimate == "scenario":
            if cfg.theta0 is None:
                raise StabilityError("the scenario's controller has no theta0")
            return np.asarray(cfg.theta0, float).copy()
        if estimate == "true":
            return theta_true(scenario.camera, n)
        try:
            estimate = float(estimate)
        except ValueError:
            raise StabilityError(f"unknown estimate {estimate!r}: 'scenario', 'true' or a "
                                 "scale factor") from None
    if np.ndim(estimate) == 0:
        return theta_true(scenario.camera, n) * float(estimate)
    return np.asarray(estimate, float).copy()


def frozen_config(scenario, estimate="scenario", k1_scale: float = 1.0):
    """The controller configuration of the linear analysis (theta-hat frozen, K1 scaled).

    "paper" becomes "paper-noadapt" with theta0 = :func:`estimate_theta`; "paper-noadapt" gets
    that theta0 too; "robust" gets ``adapt=False``, ``learn_jacobian=False`` (its image loop's
    Jacobian frozen at theta-hat's A_t / cz_hat: at the equilibrium the vehicle is at rest, where
    the RLS makes no update, so this is the loop it linearises to) and that theta0; "ibvs-calibrated" keeps the
    true camera (``estimate`` is ignored).  K1 (and K1_rate) are multiplied by ``k1_scale``;
    for "robust", whose law has no K1 term, its image gain ``k_img`` is scaled instead.
    Raises :class:`StabilityError` for the rate mode.
    """
    cfg = scenario.controller_cfg
    if cfg.mode != "torque":
        raise StabilityError("only the torque mode is analysed (the rate mode needs a model of "
                             "the autopilot's rate loop)")
    gains = dataclasses.replace(cfg.gains, K1=np.asarray(cfg.gains.K1, float) * k1_scale,
                                K1_rate=np.asarray(cfg.gains.K1_rate, float) * k1_scale)
    kw = dict(gains=gains)
    if cfg.variant in ("paper", "paper-noadapt"):
        kw.update(variant="paper-noadapt", theta0=estimate_theta(scenario, estimate))
    elif cfg.variant == "robust":
        # the robust law has no K1 term: its image gain is k_img (image -> velocity reference)
        kw.update(theta0=estimate_theta(scenario, estimate),
                  robust=dataclasses.replace(cfg.robust, adapt=False, learn_jacobian=False,
                                             k_img=cfg.robust.k_img * k1_scale))
    elif cfg.variant != "ibvs-calibrated":
        raise StabilityError(f"unknown controller variant {cfg.variant!r}")
    return dataclasses.replace(cfg, **kw)


class _Adapter:
    """Reads and writes the integrated states of a controller object (torque mode).

    PaperController: (u, u') = attributes ``u, du``; ``ddu`` (u'') is set by ``step``.
    RobustController: also the reference filter ``f = [r_f, r_f', r_f'']`` and ``f3`` (r_f''').
    These attributes are the controller's documented integration scheme (controller/paper.py,
    robust.py module docstrings); a public get/set-state API there would replace this class.
    """

    def __init__(self, ctrl):
        self.robust = hasattr(ctrl, "f") and hasattr(ctrl, "f3")
        for a in ("u", "du", "ddu", "t_prev"):
            if not hasattr(ctrl, a):
                raise StabilityError(f"controller {type(ctrl).__name__} has no attribute {a!r}")
        names = ["u", "du"]
        if self.robust:
            names += [f"{s}_{c}" for s in ("rf", "rf1", "rf2") for c in "xyz"]
        self.names = tuple(names)

    def get(self, ctrl) -> np.ndarray:
        x = [ctrl.u, ctrl.du]
        if self.robust:
            x = np.concatenate([x, *ctrl.f])
        return np.asarray(x, float)

    def set(self, ctrl, x) -> None:
        ctrl.u, ctrl.du = float(x[0]), float(x[1])
        if self.robust:
            ctrl.f = [np.array(x[2:5], float), np.array(x[5:8], float), np.array(x[8:11], float)]

    def rate(self, ctrl) -> np.ndarray:
        r = [ctrl.du, ctrl.ddu]
        if self.robust:
            r = np.concatenate([r, ctrl.f[1], ctrl.f[2], ctrl.f3])
        return np.asarray(r, float)


def _measurement(t: float, m):
    m = np.asarray(m, float)
    return Measurement(t=t, pos_ned=m[0:3].copy(), vel_ned=m[3:6].copy(), euler=m[6:9].copy(),
                       rates_body=m[9:12].copy(), pixel=m[12:14].copy())


def _cmd(c) -> np.ndarray:
    return np.array([c.u, c.tau[0], c.tau[1], c.tau[2]], float)


#: Central-difference steps: measurement (14,) and controller states (scale of each unit).
_FD_MEAS = np.array([1e-4] * 6 + [1e-6] * 6 + [1e-3] * 2)


def _fd_steps_state(names) -> np.ndarray:
    return np.array([1e-4 if n in ("u", "du") else 1e-6 for n in names])


@dataclass
class ControllerLinearisation:
    """The controller linearised at the equilibrium (theta-hat frozen).

    Attributes
    ----------
    continuous : control.StateSpace
        d x_c/dt = A x_c + B dmeas, dcmd = C x_c + D dmeas; states :attr:`state_names`
        (u N, du N/s, [robust: r_f m/s, r_f' m/s^2, r_f'' m/s^3 per axis]), inputs
        :data:`MEAS_NAMES`, outputs :data:`PLANT_INPUTS`.
    discrete : control.StateSpace or None
        The same controller as the map of one control period of ``step`` (dt = period): x_k is
        the integrated state at t_k (before the measurement m_k is used),
        x_{k+1} = A x_k + B m_k, cmd_k = C x_k + D m_k.
    x_eq : ndarray
        Controller state at the equilibrium.
    residuals : dict
        |u''| (N/s^2) and |tau - tau*| (N) of the controller at the plant equilibrium.
    cfg : ControllerConfig
        The frozen configuration that was linearised.
    """

    continuous: object
    discrete: object
    x_eq: np.ndarray
    residuals: dict
    cfg: object
    state_names: tuple


def linearize_controller(scenario, eq: Equilibrium, estimate="scenario", k1_scale: float = 1.0,
                         dt: float | None = None) -> ControllerLinearisation:
    """Linearise ``controller.make_controller`` at ``eq`` with theta-hat frozen.

    Parameters
    ----------
    scenario : run_core.scenario.Scenario
    eq : Equilibrium
    estimate : see :func:`estimate_theta`
    k1_scale : float
        Factor on K1 (image gain of eq. 31).
    dt : float, optional
        Period of the discrete map, s; default the scenario's period; 0 skips it.

    Returns
    -------
    ControllerLinearisation

    Notes
    -----
    Continuous time: the controller is the dynamic extension u'' = F(meas, u, u') (eq. 19) plus
    tau = G(meas, u, u') (eqs. 27-32), an analytic function of its arguments.  F and G are
    evaluated exactly by calling ``step(t0, meas)`` on a deep copy whose ``t_prev`` is t0 (a zero
    integration interval) after setting (u, u'); central differences give A, B, C, D.
    Discrete time: a deep copy set to x_k at t0 is stepped at t0 with m_k (the command) and at
    t0 + dt (its integration to t0 + dt gives x_{k+1}, before the second measurement is used).
    For the paper's controller this is the exact ZOH discretisation of the double integrator
    (x_{k+1} = Phi x_k + Gamma F), so (A_d - I)/dt -> A_c and B_d/dt -> B_c as dt -> 0: the
    continuous model is the limit of small periods (tested).
    """
    cfg = frozen_config(scenario, estimate, k1_scale)
    base = make_controller(cfg)
    t0 = 0.0
    c0 = base.step(t0, _measurement(t0, eq.meas))           # first call: u = m g, u' = 0
    ad = _Adapter(base)
    x_eq = ad.get(base)
    m_eq = np.asarray(eq.meas, float)
    res = {"controller_ddu": float(abs(base.ddu)),
           "controller_tau_minus_trim_N": float(np.max(np.abs(_cmd(c0)[1:] - eq.u[1:]))),
           "controller_u_minus_trim_N": float(abs(c0.u - eq.u[0]))}
    if ad.robust:
        res["controller_rf3"] = float(np.max(np.abs(base.f3)))

    def cont(x, m):
        c = copy.deepcopy(base)
        ad.set(c, x)
        cmd = c.step(t0, _measurement(t0, m))
        return ad.rate(c), _cmd(cmd)

    def disc(x, m, h):
        c = copy.deepcopy(base)
        ad.set(c, x)
        cmd = c.step(t0, _measurement(t0, m))
        c.step(t0 + h, _measurement(t0 + h, m_eq))
        return ad.get(c), _cmd(cmd)

    def jac(fun, nx, steps_x, *args):
        nm = len(MEAS_NAMES)
        f0, y0 = fun(x_eq, m_eq, *args)
        A = np.zeros((f0.size, nx))
        C = np.zeros((4, nx))
        B = np.zeros((f0.size, nm))
        D = np.zeros((4, nm))
        for j in range(nx):
            d = np.zeros(nx)
            d[j] = steps_x[j]
            fp, yp = fun(x_eq + d, m_eq, *args)
            fm, ym = fun(x_eq - d, m_eq, *args)
            A[:, j] = (fp - fm) / (2 * steps_x[j])
            C[:, j] = (yp - ym) / (2 * steps_x[j])
        for j in range(nm):
            d = np.zeros(nm)
            d[j] = _FD_MEAS[j]
            fp, yp = fun(x_eq, m_eq + d, *args)
            fm, ym = fun(x_eq, m_eq - d, *args)
            B[:, j] = (fp - fm) / (2 * _FD_MEAS[j])
            D[:, j] = (yp - ym) / (2 * _FD_MEAS[j])
        return f0, A, B, C, D

    nx = len(ad.names)
    hs = _fd_steps_state(ad.names)
    f0, A, B, C, D = jac(cont, nx, hs)
    res["controller_rate_at_eq"] = float(np.max(np.abs(f0)))
    csys = _ss(A, B, C, D, 0, ad.names, MEAS_NAMES, PLANT_INPUTS, "controller")
    h = scenario.period_s if dt is None else dt
    dsys = None
    if h:
        _, Ad, Bd, Cd, Dd = jac(disc, nx, hs, h)
        dsys = _ss(Ad, Bd, Cd, Dd, h, ad.names, MEAS_NAMES, PLANT_INPUTS, "controller_d")
    return ControllerLinearisation(csys, dsys, x_eq, res, cfg, ad.names)
