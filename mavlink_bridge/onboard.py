"""What the plant node's emulated autopilot computes itself: the rate loop and the failsafe.

Both invert the rotational dynamics of paper eq. 4 with the vehicle's known parameters
(the plant's own parameter values):

    I w' = -w x I w - (c1 u + c2) e3 + P tau,   P = [[l1, 0, -l3], [0, l1, 0], [0, 0, l2]]

so a desired body angular acceleration a [rad/s^2] needs ``tau = P^-1 (I a + w x I w + (c1 u + c2) e3)``.

Rate loop (rate mode, SET_ATTITUDE_TARGET): a = (w_sp - w) / rate_time_constant_s.

Failsafe (setpoint lost): level attitude (roll = pitch = 0) with the yaw held at its value when the
failsafe fired, a = omega^2 e - 2 zeta omega w with e the Euler error (small-angle form); vertical
speed demand 0 for ``hold_s`` (hover-hold), then ``descent_rate_mps`` down (controlled descent);
thrust u = m (g - k_v (vz_d - vz)) / (cos(phi) cos(theta)). Horizontal position is not held: with a
level attitude the vehicle keeps its horizontal velocity apart from drag-free drift.

:class:`HoverController` flies the same level law as a controller (height and yaw hold, no
camera): a light, deterministic peer for link tests and rehearsals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.types import Command


@dataclass(frozen=True)
class FailsafeConfig:
    """Failsafe behaviour (see module docstring).

    Attributes
    ----------
    hold_s : float
        Hover-hold phase, s.
    descent_rate_mps : float
        Descent speed after the hold, m/s (positive down).
    duration_s : float
        Failsafe flight after which the run ends, s of simulation time.
    attitude_omega : float
        Natural frequency of the levelling loop, rad/s.
    attitude_zeta : float
        Damping ratio of the levelling loop.
    vertical_gain : float
        Vertical-speed loop gain k_v, 1/s.
    """

    hold_s: float = 2.0
    descent_rate_mps: float = 1.0
    duration_s: float = 5.0
    attitude_omega: float = 6.0
    attitude_zeta: float = 0.9
    vertical_gain: float = 2.0


@dataclass
class FailsafeEpisode:
    """One failsafe of a run: when and why it fired, what it holds, how it ended (times in s of
    simulation time; ``descent_t_s`` / ``recovered_t_s`` None until that happens)."""

    t_fire_s: float
    cause: str
    reason: str
    psi_hold: float
    last_setpoint_t_s: float | None
    descent_t_s: float | None = None
    recovered_t_s: float | None = None
    timeout_s: float | None = None      # the setpoint timeout in effect when it fired

    def record(self) -> dict:
        """The episode as summary.json lists it."""
        return {"t_fire_s": self.t_fire_s, "cause": self.cause, "last_setpoint_t_s": self.last_setpoint_t_s,
                "descent_t_s": self.descent_t_s, "recovered_t_s": self.recovered_t_s,
                "timeout_s": self.timeout_s}


class InverseDynamics:
    """Inverse rotational dynamics of eq. 4 for a vehicle of mass m [kg], gravity g [m/s^2],
    inertia (3, 3) [kg m^2], P (3, 3) [m], reaction-torque coefficients c1 [m], c2 [N m]."""

    def __init__(self, m: float, g: float, inertia, P, c1: float, c2: float, thrust_max_n: float):
        self.m, self.g, self.c1, self.c2 = m, g, c1, c2
        self.inertia, self.P = np.asarray(inertia, float), np.asarray(P, float)
        self.thrust_max_n = thrust_max_n

    @classmethod
    def from_params(cls, p: dict[str, float], thrust_max_n: float) -> "InverseDynamics":
        """From FMU parameters (names m, g, Ixx, Iyy, Izz, l1, l2, l3, c1, c2)."""
        P = ((p["l1"], 0.0, -p["l3"]), (0.0, p["l1"], 0.0), (0.0, 0.0, p["l2"]))
        return cls(p["m"], p["g"], np.diag((p["Ixx"], p["Iyy"], p["Izz"])), P, p["c1"], p["c2"],
                   thrust_max_n)

    def tau_for(self, accel: np.ndarray, w: np.ndarray, u: float) -> np.ndarray:
        """tau [N] that gives body angular acceleration ``accel`` [rad/s^2] at rates w, thrust u."""
        rhs = self.inertia @ accel + np.cross(w, self.inertia @ w)
        rhs[2] += self.c1 * u + self.c2
        return np.linalg.solve(self.P, rhs)

    def rate_loop(self, rates_sp: np.ndarray, u: float, outputs: dict, time_constant_s: float) -> np.ndarray:
        """Rate-mode inner loop: tau [N] tracking body rates ``rates_sp`` [rad/s]."""
        w = np.array((outputs["p"], outputs["q"], outputs["r"]))
        return self.tau_for((np.asarray(rates_sp) - w) / time_constant_s, w, u)

    def level(self, cfg: FailsafeConfig, vz_d: float, psi_d: float, o: dict) -> tuple[float, np.ndarray]:
        """(u [N], tau [N]) for level attitude, yaw psi_d [rad], NED vertical speed vz_d [m/s].

        ``o`` holds phi, theta, psi [rad], p, q, r [rad/s], vz [m/s] (FMU output names).
        """
        tilt = max(math.cos(o["phi"]) * math.cos(o["theta"]), 0.5)
        u = self.m * (self.g - cfg.vertical_gain * (vz_d - o["vz"])) / tilt
        u = min(max(u, 0.0), self.thrust_max_n)
        err = np.array((-o["phi"], -o["theta"], math.remainder(psi_d - o["psi"], 2.0 * math.pi)))
        w = np.array((o["p"], o["q"], o["r"]))
        om, ze = cfg.attitude_omega, cfg.attitude_zeta
        return u, self.tau_for(om * om * err - 2.0 * ze * om * w, w, u)

    def failsafe(self, cfg: FailsafeConfig, since_s: float, psi_hold: float,
                 outputs: dict) -> tuple[float, np.ndarray]:
        """Failsafe command (u [N], tau [N]) ``since_s`` s after it fired."""
        vz_d = 0.0 if since_s < cfg.hold_s else cfg.descent_rate_mps
        return self.level(cfg, vz_d, psi_hold, outputs)


class HoverController:
    """A controller with the library's interface that holds a level hover at the target height
    and yaw with the failsafe law (no camera): the peer of link tests and rehearsals.

    Parameters
    ----------
    cfg : controller.ControllerConfig
        Uses ``vehicle`` (the controller's model) and ``targets`` (z_bar [m], psi_bar [rad]).
    """

    def __init__(self, cfg):
        v = cfg.vehicle
        self.model = InverseDynamics(v.m, v.g, v.I, v.P, v.c1, v.c2, thrust_max_n=1e3)
        self.z_bar, self.psi_bar = cfg.targets.z_bar, cfg.targets.psi_bar
        self.law = FailsafeConfig()

    def step(self, t: float, meas):
        """Command for Measurement ``meas`` (vertical speed demand 0.5 (z_bar - z) m/s)."""
        o = dict(zip(("phi", "theta", "psi"), meas.euler))
        o.update(zip(("p", "q", "r"), meas.rates_body))
        o["vz"] = meas.vel_ned[2]
        u, tau = self.model.level(self.law, 0.5 * (self.z_bar - meas.pos_ned[2]), self.psi_bar, o)
        return Command(u, tau, np.zeros(3))

    def diagnostics(self) -> dict:
        return {}


def hover_controller(cfg) -> HoverController:
    """Factory for ``helivs controller --factory mavlink_bridge.onboard:hover_controller``."""
    return HoverController(cfg)
