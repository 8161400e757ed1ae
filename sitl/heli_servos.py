"""Servo outputs of a single-rotor helicopter -> the FMU's inputs (u, tau), modelled on ArduPilot.

The actuator model is ArduPilot's own helicopter model, ``libraries/SITL/SIM_Helicopter.cpp``
(``HELI_FRAME_CONVENTIONAL``), with its constants as :class:`RotorParams` fields, so that
ArduPilot's default heli tune (``Tools/autotest/default_params/copter-heli.parm``, tuned against
that model) sees the same actuator dynamics. docs/sitl.md has the table of every constant and the
derivation; in short, per physics frame of length dt:

1. Decode the servos (:func:`decode_ardupilot`; :func:`decode_px4` for PX4's helicopter outputs)
   into ``HeliCommand``: collective blade pitch ``coll_deg`` [deg], cyclic "control positions"
   ``ctrl_x`` (lateral) and ``ctrl_y`` (longitudinal) [SIM_Helicopter units, rad of swashplate
   tilt / cyclic_scalar], tail command ``yaw_cmd`` in [-1, 1] and rotor-speed-controller output
   ``rsc`` in [0, 1].  ArduPilot (H3_120 swash on SERVO1-3, tail on SERVO4, RSC on SERVO8),
   with s_i = (pwm_i - 1000) / 1000:

       coll_deg = 50 (s1 + s2 + s3) / 3 - 25
       ctrl_x   = 1.283 (s1 - s2) / 7.2,   ctrl_y = 1.48 ((s1 + s2) / 2 - s3) / 7.2
       yaw_cmd  = 2 s4 - 1,                rsc = clamp(s8, 0, 1)

2. Delay the decoded command by ``servo_delay_s`` (SIM_Helicopter's 50 ms servo buffer).
3. Rotor speed ratio n = rpm / nominal_rpm: ramps up at 1 / runup_time_s while rsc > rsc_on,
   down ten times faster while rsc <= rsc_off, holds in between (the electric branch of
   SIM_Helicopter's update_rpm, without its torque balance).
4. Tip-path-plane flapping (b1s lateral, a1s longitudinal, rad), SIM_Helicopter's
   update_rotor_dynamics with the body rates p, q of the FMU:

       b1s' = -p - b1s / tf + (Lfa1s a1s + Lflt ctrl_x + Lflg ctrl_y) / tf
       a1s' = -q - a1s / tf + (Mfb1s b1s + Mflt ctrl_x + Mflg ctrl_y) / tf

5. Main-rotor thrust (SIM: thrust proportional to rotor speed and collective, sized so that
   ``hover_coll_deg`` hovers the vehicle at nominal speed), here sized with the FMU's own m, g:

       u = n m g coll_deg / hover_coll_deg  -  m Zw w_body        [N]  (Zw = 0 by default)

6. Body angular accelerations the actuators produce (SIM: rot_accel), scaled by n^2:

       alpha_x = n^2 (Lb1s b1s + Lv v_body_y),   alpha_y = n^2 (Ma1s a1s + Mu v_body_x)
       alpha_z = n^2 (tail_accel_per_cmd yaw_cmd - tail_rate_damping r)

7. FMU inputs (eq. 4: I w' = -w x I w - (c1 u + c2) e3 + P tau, P = [[l1, 0, -l3], [0, l1, 0],
   [0, 0, l2]]): the cyclic moments and the tail thrust that give those accelerations,

       tau_x = Ixx alpha_x / l1,   tau_y = Iyy alpha_y / l1,   tau_z = T_T = Izz alpha_z / l2

   The FMU adds its own physics on top: the main-rotor reaction torque -(c1 u + c2) that the
   tail must cancel, the roll coupling -l3 T_T of a tail rotor above the centre of mass, and
   the gyroscopic term.  tau_x / u is therefore an *equivalent* flapping angle that includes
   the hub-spring moment SIM_Helicopter's Lb1s, Ma1s stand for (the paper's l1 u b1s alone is
   ~60x weaker in roll than SIM_Helicopter's rotor, so ArduPilot's tune would not fly it).

Not representable with the FMU's four inputs and therefore dropped: the tip-path-plane tilt of
the thrust vector (SIM's lateral accelerations g b1s, -g a1s), the tail rotor's side force,
translational drag (Xu, Yv).  So the FMU hovers level (no ATC_HOVR_ROL_TRM needed).

N -> collective (ArduPilot GUID_OPTIONS bit 3, thrust-as-thrust): SET_ATTITUDE_TARGET.thrust
is the collective fraction c in [0, 1] of H_COL_MIN..H_COL_MAX, the swash mean servo is
pwm = H_COL_MIN + c (H_COL_MAX - H_COL_MIN) (AP_MotorsHeli_Single::move_actuators), so at
nominal rotor speed and w_body = 0 the inverse of steps 1 and 5 is
:func:`collective_for_thrust` (hover: u = m g -> c = 0.5 with copter-heli.parm's 1460/1740).
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass

#: SITL servo channel indices (0-based) of ArduPilot's single heli: H3_120 swash, tail, RSC.
SWASH_CHANNELS = (0, 1, 2)
TAIL_CHANNEL = 3
RSC_CHANNEL = 7


@dataclass(frozen=True)
class RotorParams:
    """Actuator constants, defaults from SIM_Helicopter.cpp/.h (HELI_FRAME_CONVENTIONAL).

    Attributes (units)
    ------------------
    hover_coll_deg : collective that hovers at nominal rotor speed, deg (SIM hover_coll = 5)
    coll_deg_per_unit, coll_offset_deg : coll_deg = coll_deg_per_unit * mean(s) - coll_offset_deg
        (SIM: 50 and 25)
    roll_cyclic_gain, pitch_cyclic_gain, cyclic_scalar : ctrl_x = 1.283 (s1 - s2) / 7.2,
        ctrl_y = 1.48 ((s1 + s2) / 2 - s3) / 7.2
    flap_time_constant_s : rotor flapping time constant tf, s (SIM 0.068232)
    Lfa1s, Mfb1s, Lflt, Lflg, Mflt, Mflg : flapping cross-couplings and control gains, 1
    Lb1s, Ma1s : roll / pitch angular acceleration per rad of tip-path-plane tilt, 1/s^2
    Lv, Mu : speed-stability derivatives, rad/s^2 per m/s (SIM -0.006, 0.003)
    tail_accel_per_cmd : yaw acceleration per unit tail command at nominal speed, rad/s^2
        (SIM 21.6 * 2.96)
    tail_rate_damping : tail-rotor yaw damping, 1/s (SIM 2.96)
    heave_damping_Zw : vertical damping, 1/s (SIM -2.25; 0 keeps the paper's plant, where thrust
        does not depend on the vertical speed)
    servo_delay_s : servo/rotor transport delay, s (SIM _time_delay = 50 ms)
    runup_time_s : rotor run-up time, s (SIM electric runup_time = 8 s)
    rsc_on, rsc_off : RSC output above which the rotor runs up / at or below which it stops
        (SIM: 0.25 "throttle unlimited", 0.15 "idle")
    interlock_pwm : SERVO8 above this is "motor interlock on" (SIM: 1400 us), informational
    """

    hover_coll_deg: float = 5.0
    coll_deg_per_unit: float = 50.0
    coll_offset_deg: float = 25.0
    roll_cyclic_gain: float = 1.283
    pitch_cyclic_gain: float = 1.48
    cyclic_scalar: float = 7.2
    flap_time_constant_s: float = 0.068232
    Lfa1s: float = 1.2963
    Mfb1s: float = -1.3402
    Lflt: float = 1.7635
    Lflg: float = -0.61171
    Mflt: float = 0.52454
    Mflg: float = 1.9432
    Lb1s: float = 3588.6
    Ma1s: float = 617.5
    Lv: float = -0.006
    Mu: float = 0.003
    tail_accel_per_cmd: float = 21.6 * 2.96
    tail_rate_damping: float = 2.96
    heave_damping_Zw: float = 0.0
    servo_delay_s: float = 0.05
    runup_time_s: float = 8.0
    rsc_on: float = 0.25
    rsc_off: float = 0.15
    interlock_pwm: int = 1400


@dataclass(frozen=True)
class ArduPilotCollective:
    """ArduPilot's collective range (copter-heli.parm): H_COL_MIN, H_COL_MAX in us."""

    col_min_pwm: float = 1460.0
    col_max_pwm: float = 1740.0


@dataclass(frozen=True)
class HeliCommand:
    """Decoded actuator command: collective deg, cyclic control positions, tail [-1, 1], RSC [0, 1]."""

    coll_deg: float
    ctrl_x: float
    ctrl_y: float
    yaw_cmd: float
    rsc: float


@dataclass(frozen=True)
class VehicleParams:
    """What the map needs of the FMU (parameter names of docs/fmu_variables.md)."""

    m: float
    g: float
    Ixx: float
    Iyy: float
    Izz: float
    l1: float
    l2: float

    @classmethod
    def from_params(cls, p: dict) -> "VehicleParams":
        return cls(*(float(p[k]) for k in ("m", "g", "Ixx", "Iyy", "Izz", "l1", "l2")))


def _s(pwm: float) -> float:
    return (pwm - 1000.0) * 1e-3


def decode_ardupilot(pwm, rp: RotorParams = RotorParams()) -> HeliCommand:
    """ArduPilot SITL servo outputs (pwm[0..15] us) -> HeliCommand (module docstring, step 1)."""
    s1, s2, s3 = _s(pwm[0]), _s(pwm[1]), _s(pwm[2])
    coll = rp.coll_deg_per_unit * (s1 + s2 + s3) / 3.0 - rp.coll_offset_deg
    ctrl_x = rp.roll_cyclic_gain * (s1 - s2) / rp.cyclic_scalar
    ctrl_y = rp.pitch_cyclic_gain * ((s1 + s2) * 0.5 - s3) / rp.cyclic_scalar
    yaw = 2.0 * _s(pwm[TAIL_CHANNEL]) - 1.0
    rsc = min(max(_s(pwm[RSC_CHANNEL]), 0.0), 1.0)
    return HeliCommand(coll, ctrl_x, ctrl_y, yaw, rsc)


def collective_for_thrust(u: float, veh: VehicleParams, rp: RotorParams = RotorParams(),
                          col: ArduPilotCollective = ArduPilotCollective()) -> float:
    """Thrust u [N] -> ArduPilot collective fraction c in [0, 1] (GUID_OPTIONS = 8).

    Inverse of the map at nominal rotor speed, level swash, no vertical speed:
    coll_deg = hover_coll_deg u / (m g); mean swash s = (coll_deg + coll_offset_deg) /
    coll_deg_per_unit; pwm = 1000 + 1000 s; c = (pwm - H_COL_MIN) / (H_COL_MAX - H_COL_MIN),
    clamped to [0, 1].
    """
    coll = rp.hover_coll_deg * u / (veh.m * veh.g)
    pwm = 1000.0 + 1000.0 * (coll + rp.coll_offset_deg) / rp.coll_deg_per_unit
    c = (pwm - col.col_min_pwm) / (col.col_max_pwm - col.col_min_pwm)
    return min(max(c, 0.0), 1.0)


def thrust_for_collective(c: float, veh: VehicleParams, rp: RotorParams = RotorParams(),
                          col: ArduPilotCollective = ArduPilotCollective()) -> float:
    """ArduPilot collective fraction c -> thrust [N] at nominal rotor speed (inverse of the above)."""
    pwm = col.col_min_pwm + c * (col.col_max_pwm - col.col_min_pwm)
    coll = rp.coll_deg_per_unit * _s(pwm) - rp.coll_offset_deg
    return veh.m * veh.g * coll / rp.hover_coll_deg


# --- PX4 -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Px4HeliLayout:
    """How PX4's helicopter outputs (CA_AIRFRAME 11, tail servo) reach HIL_ACTUATOR_CONTROLS.

    PX4's ActuatorEffectivenessHelicopter: actuator 0 = main motor (throttle 0..1), tail servo,
    then the swashplate servos, each ``collective + pitch cos(a_i) L_i - roll sin(a_i) L_i``
    (a_i clockwise from forward). The runner configures the outputs so that
    controls[motor_index] = main motor (PWM_MAIN_FUNC1 = 101, scaled 0..1 by pwm_out_sim),
    controls[tail_index] = tail servo and controls[swash_index + i] = swash servo i (-1..1).

    collective (-0.5..0.5, CA_HELI_PITCH_C* curve) -> coll_deg = coll_deg_per_unit * collective;
    the runner sets the linear pitch curve 0, 0.125, .., 0.5, so thrust command T in [0, 1]
    gives coll_deg = 10 T and T = 0.5 hovers (hover_coll_deg = 5). Roll / pitch commands
    (-1..1) -> ctrl = cmd / cyclic_scalar, the same scaling as ArduPilot's normalised cyclic.
    """

    motor_index: int = 0
    tail_index: int = 1
    swash_index: int = 2
    swash_angles_deg: tuple[float, float, float] = (0.0, 120.0, 240.0)
    swash_arms: tuple[float, float, float] = (1.0, 1.0, 1.0)
    coll_deg_per_unit: float = 20.0
    yaw_sign: float = 1.0


def _solve3(A, b):
    """Solve a 3x3 linear system (Cramer's rule; A as nested lists)."""
    def det(M):
        return (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1])
                - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
                + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))
    d = det(A)
    if abs(d) < 1e-12:
        raise ValueError("swashplate geometry is singular")
    out = []
    for j in range(3):
        M = [row[:] for row in A]
        for i in range(3):
            M[i][j] = b[i]
        out.append(det(M) / d)
    return out


def decode_px4(controls, layout: Px4HeliLayout = Px4HeliLayout(),
               rp: RotorParams = RotorParams()) -> HeliCommand:
    """HIL_ACTUATOR_CONTROLS.controls -> HeliCommand (see :class:`Px4HeliLayout`)."""
    A = []
    for a, L in zip(layout.swash_angles_deg, layout.swash_arms):
        r = math.radians(a)
        A.append([1.0, math.cos(r) * L, -math.sin(r) * L])
    servos = [float(controls[layout.swash_index + i]) for i in range(3)]
    collective, pitch, roll = _solve3(A, servos)
    rsc = min(max(float(controls[layout.motor_index]), 0.0), 1.0)
    yaw = min(max(layout.yaw_sign * float(controls[layout.tail_index]), -1.0), 1.0)
    return HeliCommand(layout.coll_deg_per_unit * collective, roll / rp.cyclic_scalar,
                       pitch / rp.cyclic_scalar, yaw, rsc)


def px4_thrust_command(u: float, veh: VehicleParams, rp: RotorParams = RotorParams(),
                       layout: Px4HeliLayout = Px4HeliLayout()) -> float:
    """Thrust u [N] -> PX4 normalised thrust T in [0, 1] with the runner's linear pitch curve
    (collective = T / 2): coll_deg = hover_coll_deg u / (m g) = coll_deg_per_unit T / 2."""
    coll = rp.hover_coll_deg * u / (veh.m * veh.g)
    return min(max(2.0 * coll / layout.coll_deg_per_unit, 0.0), 1.0)


# --- the stateful actuator model -------------------------------------------------------------

class HeliActuators:
    """Steps 2-7 of the module docstring: delay, rotor speed, flapping, forces -> (u, tau).

    Parameters
    ----------
    vehicle : VehicleParams
    rotor : RotorParams
    rotor_speed : float
        Initial rotor speed ratio n (0: stopped on the ground; 1: already at speed, air start).
    """

    def __init__(self, vehicle: VehicleParams, rotor: RotorParams = RotorParams(), rotor_speed: float = 0.0):
        self.veh, self.rp = vehicle, rotor
        self.n = float(rotor_speed)
        self.b1s = 0.0
        self.a1s = 0.0
        self.t = 0.0
        self._queue: collections.deque = collections.deque()
        self.current: HeliCommand | None = None
        self.u = 0.0
        self.tau = (0.0, 0.0, 0.0)

    def step(self, cmd: HeliCommand, dt: float, rates, vel_body) -> tuple[float, tuple[float, float, float]]:
        """Advance by dt [s] with the newly received ``cmd``; rates (p, q, r) [rad/s] and body
        velocity [m/s] of the vehicle at the start of the frame. Returns (u [N], tau [N])."""
        rp, veh = self.rp, self.veh
        self._queue.append((self.t + rp.servo_delay_s, cmd))
        self.t += dt
        while self._queue and self._queue[0][0] <= self.t + 1e-12:
            self.current = self._queue.popleft()[1]
        if self.current is None:       # within the first delay: the oldest command (SIM fills
            self.current = self._queue[0][1]   # its buffer with the first sample the same way)
        c = self.current
        # rotor speed
        if c.rsc > rp.rsc_on:
            self.n = min(1.0, self.n + dt / rp.runup_time_s)
        elif c.rsc <= rp.rsc_off:
            self.n = max(0.0, self.n - 10.0 * dt / rp.runup_time_s)
        p, q, r = rates
        # flapping, explicit Euler in sub-steps of at most tf / 20
        tf = rp.flap_time_constant_s
        nsub = max(1, math.ceil(dt / (tf / 20.0)))
        h = dt / nsub
        b1s, a1s = self.b1s, self.a1s
        for _ in range(nsub):
            db = -p - b1s / tf + (rp.Lfa1s * a1s + rp.Lflt * c.ctrl_x + rp.Lflg * c.ctrl_y) / tf
            da = -q - a1s / tf + (rp.Mfb1s * b1s + rp.Mflt * c.ctrl_x + rp.Mflg * c.ctrl_y) / tf
            b1s += db * h
            a1s += da * h
        self.b1s, self.a1s = b1s, a1s
        n2 = self.n * self.n
        u = self.n * veh.m * veh.g * c.coll_deg / rp.hover_coll_deg - veh.m * rp.heave_damping_Zw * vel_body[2]
        ax = n2 * (rp.Lb1s * b1s + rp.Lv * vel_body[1])
        ay = n2 * (rp.Ma1s * a1s + rp.Mu * vel_body[0])
        az = n2 * (rp.tail_accel_per_cmd * c.yaw_cmd - rp.tail_rate_damping * r)
        self.u = u
        self.tau = (veh.Ixx * ax / veh.l1, veh.Iyy * ay / veh.l1, veh.Izz * az / veh.l2)
        return self.u, self.tau

    @property
    def interlock(self) -> bool:
        """Rotor-speed controller output above SIM's interlock threshold (1400 us)."""
        return self.current is not None and 1000.0 + 1000.0 * self.current.rsc > self.rp.interlock_pwm
