"""Closed-loop error dynamics of the backstepping chain (eqs. 8-32) vs finite differences.

A small numpy RK4 plant (eqs. 1-4, written here independently of fmu_plant) flies the paper
controller for a few seconds.  At instants along that trajectory the controller's command
(u'' and tau, held) defines the local closed-loop flow of (xi, v, R, w, u, u'); central finite
differences of the errors along that flow (h = 1e-3 s, RK4) must equal the derived dynamics

  delta1' = delta2_z - delta1             delta2' = -delta2 - e3 delta1 + delta3
  delta3' = -delta2 - delta3 + delta4     delta4' = -delta3 - (1 + kappa) delta4 - R Y1 theta
  eps3'   = -eps3 + eps4                  eps4'   = -eps3 - (1 + kappa) eps4 - c sec Y2 theta

Tolerance: |FD - predicted| <= 1e-6 (1 + |predicted|) per component (the FD truncation error
is ~1e-8 here; a wrong sign or a missing factor u gives errors of order 1).
"""
import math

import numpy as np

from run_core.scenario import camera_from_params
import pytest

from controller import ControllerConfig, EstimatorOptions, make_controller
from controller import camera_model as cm
from controller import scenario_camera as sc
from controller.backstepping import NO_REF, R_to_euler, chain, euler_to_R, rate_law
from controller.config import VehicleModel
from controller.types import Measurement

CAM = camera_from_params()
VEH = VehicleModel()
E3 = np.array([0.0, 0.0, 1.0])


def flow(s, tau, ddu):
    """d/dt of s = (xi 3, v 3, R 9, w 3, u, u') under held (tau, u'')."""
    R = s[6:15].reshape(3, 3)
    w = s[15:18]
    u, du = s[18], s[19]
    dv = (-u * R[:, 2] + VEH.m * VEH.g * E3) / VEH.m                          # eq. 2
    dR = R @ cm.skew(w)                                                      # eq. 3
    dw = np.linalg.solve(VEH.I, -np.cross(w, VEH.I @ w) - (VEH.c1 * u + VEH.c2) * E3
                         + VEH.P @ tau)                                      # eq. 4
    return np.concatenate([s[3:6], dv, dR.ravel(), dw, [du, ddu]])


def rk4(s, tau, ddu, h):
    k1 = flow(s, tau, ddu)
    k2 = flow(s + 0.5 * h * k1, tau, ddu)
    k3 = flow(s + 0.5 * h * k2, tau, ddu)
    k4 = flow(s + h * k3, tau, ddu)
    return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def errors(s, tg, ref=None):
    R = s[6:15].reshape(3, 3)
    ch = chain(s[:3], s[3:6], R, s[15:18], np.array(R_to_euler(R)), s[18], s[19], VEH.m, VEH.g,
               tg.z_bar, tg.psi_bar, NO_REF if ref is None else np.array(ref))
    return np.concatenate([[ch.d1], ch.d2, ch.d3, ch.d4, [ch.e3, ch.e4]]), ch


def meas_of(s, t):
    R = s[6:15].reshape(3, 3)
    y, cz = cm.project(CAM.N(), CAM.feature, R, s[:3])
    return Measurement(t=t, pos_ned=s[:3].copy(), vel_ned=s[3:6].copy(),
                       euler=np.array(R_to_euler(R)), rates_body=s[15:18].copy(), pixel=y)


def trajectory_points(cfg, T=3.0, h=0.002, every=100):
    """Closed loop (ZOH torque, the controller's own u); (s, theta, u'', cmd, diag) snapshots."""
    ctrl = make_controller(cfg)
    s = np.zeros(20)
    s[:3] = (13.0, -55.0, -55.0)
    s[6:15] = np.eye(3).ravel()
    out = []
    for k in range(int(T / h) + 1):
        cmd = ctrl.step(k * h, meas_of(s, k * h))
        s[18], s[19] = ctrl.u, ctrl.du
        if k % every == 0 and k > 0:
            out.append((s.copy(), ctrl.theta.copy(), ctrl.ddu, cmd, ctrl.diagnostics()))
        s = rk4(s, cmd.tau, ctrl.ddu, h)
        # re-orthonormalise R (the plant's attitude stays a rotation)
        U, _, Vt = np.linalg.svd(s[6:15].reshape(3, 3))
        s[6:15] = (U @ Vt).ravel()
    return out


@pytest.mark.parametrize("u2", ["none", "det_barrier"])
def test_error_dynamics_match_finite_differences(u2):
    cfg = ControllerConfig(variant="paper", theta0=sc.initial_theta(CAM, "uniform_low"),
                           estimator=EstimatorOptions(u2=u2))
    pts = trajectory_points(cfg)
    tg = cfg.targets
    h = 1e-3
    worst = 0.0
    for s, th, ddu, cmd, diag in pts:
        e0, ch = errors(s, tg)
        R = s[6:15].reshape(3, 3)
        y = meas_of(s, 0.0).pixel
        dy = y - tg.y_d
        Y1 = cm.Y1_matrix(R, s[:3], y, cfg.gains.K1 @ dy)                  # eq. 33
        Y2 = cm.Y2_row(R, s[:3], y, cfg.gains.K2 @ dy)
        phi, tht, _ = R_to_euler(R)
        kap = diag["kappa"]
        if u2 == "det_barrier":
            assert kap > 0.0
        d1, d2, d3, d4 = e0[0], e0[1:4], e0[4:7], e0[7:10]
        e3, e4 = e0[10], e0[11]
        pred = np.concatenate([
            [d2[2] - d1], -d2 - E3 * d1 + d3, -d2 - d3 + d4,
            -d3 - (1 + kap) * d4 - R @ (Y1 @ th),
            [-e3 + e4, -e3 - (1 + kap) * e4 - math.cos(phi) / math.cos(tht) * (Y2 @ th)]])
        fd = (errors(rk4(s, cmd.tau, ddu, h), tg)[0]
              - errors(rk4(s, cmd.tau, ddu, -h), tg)[0]) / (2 * h)
        err = np.abs(fd - pred) / (1 + np.abs(pred))
        worst = max(worst, err.max())
        assert err.max() < 1e-6, (fd, pred)
    assert len(pts) >= 10 and worst < 1e-6


def test_reference_terms_robust_chain():
    """With a polynomial velocity reference r(t) the chain still obeys the derived dynamics."""
    rng = np.random.default_rng(1)
    tg = ControllerConfig().targets
    s = np.zeros(20)
    s[:3] = (10.0, -52.0, -54.5)
    s[3:6] = rng.normal(size=3) * 0.5
    s[6:15] = euler_to_R(0.05, -0.04, 0.1).ravel()
    s[15:18] = rng.normal(size=3) * 0.1
    s[18], s[19] = 45.0, 0.3
    rd = [rng.normal(size=3) * c for c in (1.0, 0.5, 0.3, 0.2)]
    for r in rd:
        r[2] = 0.0
    ref_at = lambda t: (rd[0] + rd[1] * t + rd[2] * t * t / 2 + rd[3] * t ** 3 / 6,
                        rd[1] + rd[2] * t + rd[3] * t * t / 2, rd[2] + rd[3] * t, rd[3])
    tau, ddu = rng.normal(size=3) * 0.5, 1.0
    h = 1e-4
    e0, _ = errors(s, tg, ref_at(0.0))
    fd = (errors(rk4(s, tau, ddu, h), tg, ref_at(h))[0]
          - errors(rk4(s, tau, ddu, -h), tg, ref_at(-h))[0]) / (2 * h)
    d1, d2, d3, d4 = e0[0], e0[1:4], e0[4:7], e0[7:10]
    pred = np.concatenate([[d2[2] - d1], -d2 - E3 * d1 + d3, -d2 - d3 + d4])
    assert np.allclose(fd[:7], pred, rtol=1e-6, atol=1e-6)


def test_rate_law_zeroes_delta4():
    """Eqs. 21-22: with w = w_d and u' = u'_d, delta4 = 0 and psi' = psi_d' = -eps3."""
    rng = np.random.default_rng(4)
    tg = ControllerConfig().targets
    for _ in range(5):
        R = euler_to_R(*(rng.normal(size=3) * 0.2))
        xi = np.array([10.0, -50.0, -54.0]) + rng.normal(size=3)
        v, w = rng.normal(size=3) * 0.4, rng.normal(size=3) * 0.2
        ch = chain(xi, v, R, w, np.array(R_to_euler(R)), 44.0, 0.5, VEH.m, VEH.g, tg.z_bar,
                   tg.psi_bar, NO_REF)
        wd, dud = rate_law(ch, (0.0, 0.0, 0.0), 0.0)
        ch2 = chain(xi, v, R, np.array(wd), np.array(R_to_euler(R)), 44.0, dud, VEH.m, VEH.g,
                    tg.z_bar, tg.psi_bar, NO_REF)
        assert np.allclose(ch2.d4, 0.0, atol=1e-9)
        assert abs(ch2.psidot + ch2.e3) < 1e-12
