"""Pure conversions between plant/controller data and MAVLink messages (no I/O).

The control loop's messages are given as field values for their prebuilt packers
(:mod:`mavlink_bridge.wire`: ``(MessageWire, values)`` pairs, values in the XML field order of the
generated helivs dialect, :mod:`mavlink_bridge.dialect`); the ``*_message`` functions build the
pymavlink message objects of the same values for everything else. No bytes are assembled here.
The field mapping and scalings are documented once, in docs/mavlink.md.

Time stamps: a state of simulation time t carries ``time_usec = round(t * 1e6)`` (IMAGE_FEATURES)
and ``time_boot_ms = round(t * 1e3)`` (ATTITUDE, LOCAL_POSITION_NED). A setpoint echoes the stamp
of the state it answers: THRUST_TORQUE_SETPOINT.time_usec (us) or SET_ATTITUDE_TARGET.time_boot_ms
(ms, so rate-mode lockstep needs control periods that are whole milliseconds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from operator import itemgetter
from operator import le as _le
from typing import NamedTuple

import numpy as np

from controller.types import Command, Measurement
from mavlink_bridge import wire

mav = wire.mav

#: SET_ATTITUDE_TARGET.type_mask of a rate + thrust setpoint: attitude ignored, rates and thrust used.
RATE_TYPE_MASK = mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
#: Most feature points one IMAGE_FEATURES message holds.
MAX_FEATURES = 8
_PAD = (0.0,) * (MAX_FEATURES - 1)
STATE_MSG_IDS = (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mav.MAVLINK_MSG_ID_IMAGE_FEATURES)


@dataclass(frozen=True)
class SetpointLimits:
    """Declared ranges of accepted setpoints; anything outside is rejected, never clamped.

    Attributes
    ----------
    thrust_max_n : float
        Largest main-rotor thrust, N. Also the scale of SET_ATTITUDE_TARGET.thrust
        (normalised thrust = u / thrust_max_n, range 0..1).
    tau_max : tuple of float
        Largest |tau_i| of eq. 4, N (flapping x thrust for i = 1, 2; tail-rotor thrust for i = 3).
    rate_max_rad_s : float
        Largest |body rate setpoint|, rad/s (rate mode).
    """

    thrust_max_n: float = 100.0
    tau_max: tuple[float, float, float] = (20.0, 20.0, 20.0)
    rate_max_rad_s: float = 10.0


@dataclass(frozen=True)
class StateLimits:
    """Plausible ranges of a received state (controller side); anything outside, or not finite,
    is rejected, never clamped. Coarse on purpose: they catch forged and corrupted values, not
    a vehicle in trouble (the plant node stops a run at 60 deg of tilt).

    Attributes
    ----------
    angle_max_rad : float
        Largest |roll|, |pitch|, rad (ATTITUDE's range is -pi..pi).
    yaw_max_rad : float
        Largest |yaw|, rad (the plant sends its yaw unwrapped).
    rate_max_rad_s : float
        Largest |body rate|, rad/s.
    position_max_m, velocity_max_mps : float
        Largest |NED position|, m, and |velocity|, m/s, per axis.
    pixel_max_px : float
        Largest |pixel coordinate| of a visible feature, px.
    """

    angle_max_rad: float = math.pi
    yaw_max_rad: float = 100.0
    rate_max_rad_s: float = 100.0
    position_max_m: float = 1e6
    velocity_max_mps: float = 1e3
    pixel_max_px: float = 1e6

    @cached_property
    def attitude_maxima(self) -> tuple[float, ...]:
        """Largest magnitudes of ATTITUDE's roll, pitch, yaw, rollspeed, pitchspeed, yawspeed."""
        a, w = self.angle_max_rad, self.rate_max_rad_s
        return (a, a, self.yaw_max_rad, w, w, w)

    @cached_property
    def position_maxima(self) -> tuple[float, ...]:
        """Largest magnitudes of LOCAL_POSITION_NED's x, y, z, vx, vy, vz."""
        pm, vm = self.position_max_m, self.velocity_max_mps
        return (pm, pm, pm, vm, vm, vm)

    @cached_property
    def state_maxima(self) -> tuple[float, ...]:
        """position_maxima, attitude_maxima, then pixel_max_px for the first feature's u and v
        (the order of :data:`_MEASURED`: controller.types.MEASUREMENT_LAYOUT's first 14)."""
        return self.position_maxima + self.attitude_maxima + (self.pixel_max_px,) * 2


def _bounded_problem(values: tuple, maxima: tuple) -> str | None:
    """``non_finite_state`` when a value is NaN or inf, ``state_out_of_range`` when one exceeds
    its maximum in magnitude, else None."""
    if all(map(_le, map(abs, values), maxima)):       # one pass in C; NaN and inf fail it too
        return None
    if not all(map(math.isfinite, values)):
        return "non_finite_state"
    return "state_out_of_range"


def attitude_problem(roll: float, pitch: float, yaw: float, p: float, q: float, r: float,
                     limits: StateLimits) -> str | None:
    """Why ATTITUDE's fields (rad, rad/s) must not be used (:func:`state_problem`), or None."""
    return _bounded_problem((roll, pitch, yaw, p, q, r), limits.attitude_maxima)


def position_problem(x: float, y: float, z: float, vx: float, vy: float, vz: float,
                     limits: StateLimits) -> str | None:
    """Why LOCAL_POSITION_NED's fields (m, m/s) must not be used (:func:`state_problem`), or None."""
    return _bounded_problem((x, y, z, vx, vy, vz), limits.position_maxima)


def features_problem(u, v, count: int, visible: int, limits: StateLimits) -> str | None:
    """Why IMAGE_FEATURES' fields (pixels u, v [px] of ``count`` points, ``visible`` bits) must
    not be used (:func:`state_problem`), or None."""
    if count > MAX_FEATURES:
        return "bad_feature_count"
    isfinite = math.isfinite
    for i in range(count):
        if visible >> i & 1:
            ui, vi = u[i], v[i]
            if not (isfinite(ui) and isfinite(vi)):
                return "non_finite_state"
            if abs(ui) > limits.pixel_max_px or abs(vi) > limits.pixel_max_px:
                return "state_out_of_range"
    return None


def state_problem(msg, limits: StateLimits) -> str | None:
    """Why a state message (ATTITUDE, LOCAL_POSITION_NED, IMAGE_FEATURES) must not be used, or
    None: ``non_finite_state`` (NaN or inf in a field the controller uses), ``state_out_of_range``,
    ``bad_feature_count``."""
    mid = msg.get_msgId()
    if mid == mav.MAVLINK_MSG_ID_ATTITUDE:
        return attitude_problem(msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed,
                                limits)
    if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return position_problem(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, limits)
    if mid == mav.MAVLINK_MSG_ID_IMAGE_FEATURES:
        return features_problem(msg.u, msg.v, msg.count, msg.visible, limits)
    return "not_a_state"


#: the state of one step in one datagram (:func:`state_fields`): its values as
#: :meth:`wire.FrameGroup.unpack` reads them are what the controller node steps on
STATE_GROUP = wire.FrameGroup((wire.ATTITUDE, wire.LOCAL_POSITION_NED, wire.IMAGE_FEATURES))
_ATT, _POS = STATE_GROUP.at(0, "roll"), STATE_GROUP.at(1, "x")
_U, _V = STATE_GROUP.at(2, "u"), STATE_GROUP.at(2, "v")
_T_ATT, _T_POS, _T_FEAT = STATE_GROUP.at(0, "time_boot_ms"), STATE_GROUP.at(1, "time_boot_ms"), STATE_GROUP.at(2, "time_usec")
_COUNT, _VISIBLE = STATE_GROUP.at(2, "count"), STATE_GROUP.at(2, "visible")


#: the values of a STATE_GROUP tuple that fill MEASUREMENT_LAYOUT's first 14 entries (position,
#: velocity, attitude, rates, the first feature's pixel), which :attr:`StateLimits.state_maxima`
#: bound in the same order
_MEASURED = itemgetter(*range(_POS, _POS + 6), *range(_ATT, _ATT + 6), _U, _V)


def state_values_problem(v: tuple, limits: StateLimits) -> str | None:
    """:func:`state_problem` of the three messages of a :data:`STATE_GROUP` tuple ``v``, in their
    order (the first problem). One pass in C for the usual state (one visible feature, every value
    in range); any other is judged message by message."""
    if v[_COUNT] == 1 and v[_VISIBLE] & 1 and all(map(_le, map(abs, _MEASURED(v)), limits.state_maxima)):
        return None
    return (_bounded_problem(v[_ATT:_ATT + 6], limits.attitude_maxima)           # attitude_problem
            or _bounded_problem(v[_POS:_POS + 6], limits.position_maxima)     # position_problem
            or features_problem(v[_U:_U + MAX_FEATURES], v[_V:_V + MAX_FEATURES], v[_COUNT], v[_VISIBLE], limits))


def state_values_times(v: tuple) -> tuple[int, int, int]:
    """:func:`state_time_usec` of the three messages of a :data:`STATE_GROUP` tuple, us."""
    return v[_T_ATT] * 1000, v[_T_POS] * 1000, v[_T_FEAT]


def state_time_usec(msg) -> int:
    """The time a state message carries, us (ATTITUDE / LOCAL_POSITION_NED: ms resolution)."""
    if msg.get_msgId() == mav.MAVLINK_MSG_ID_IMAGE_FEATURES:
        return int(msg.time_usec)
    return int(msg.time_boot_ms) * 1000


def is_whole(v: float) -> bool:
    """True for a finite float with an integer value (a COMMAND_LONG parameter that is an id or
    a count)."""
    return math.isfinite(v) and float(v).is_integer()


def diagnostics_problem(msg) -> str | None:
    """``bad_diagnostics`` when an IBVS_DIAGNOSTICS field is infinite or a norm is negative (NaN
    means "absent" and is accepted), else None."""
    return diagnostics_values_problem(msg.theta_hat_norm, msg.e_norm, *msg.e1)


def diagnostics_values_problem(theta_hat_norm: float, e_norm: float, e1_u: float, e1_v: float) -> str | None:
    """:func:`diagnostics_problem` of IBVS_DIAGNOSTICS' fields."""
    isinf = math.isinf
    if (isinf(theta_hat_norm) or isinf(e_norm) or isinf(e1_u) or isinf(e1_v)
            or theta_hat_norm < 0 or e_norm < 0):
        return "bad_diagnostics"
    return None


class Setpoint(NamedTuple):
    """A validated setpoint, ready for the plant side.

    Attributes
    ----------
    stamp_usec : int
        Stamp of the state it answers, us (ms resolution for SET_ATTITUDE_TARGET).
    u : float
        Main-rotor thrust, N.
    tau : ndarray, shape (3,) or None
        tau of eq. 4, N (torque mode); None in rate mode.
    rates : ndarray, shape (3,) or None
        Body-rate setpoint (p, q, r) FRD, rad/s (rate mode); None in torque mode.
    """

    stamp_usec: int
    u: float
    tau: np.ndarray | None
    rates: np.ndarray | None


def stamp_usec(t: float) -> int:
    """Simulation time t [s] -> message stamp [us]."""
    return int(round(t * 1e6))


def heartbeat(kind: str, active: bool = True, status: int | None = None) -> "mav.MAVLink_heartbeat_message":
    """HEARTBEAT of the plant node (``kind='vehicle'``) or the controller (``'controller'``).

    The vehicle reports MAV_TYPE_HELICOPTER / MAV_AUTOPILOT_GENERIC in guided mode; the controller
    reports MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID (a companion computer).
    ``active=False`` sends MAV_STATE_POWEROFF: the run is over. ``status`` (a MAV_STATE) overrides
    the system status otherwise (the plant node: CRITICAL in the failsafe's hover-hold,
    EMERGENCY in its descent).
    """
    state = mav.MAV_STATE_ACTIVE if active else mav.MAV_STATE_POWEROFF
    if status is not None and active:
        state = status
    if kind == "vehicle":
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_HELICOPTER, mav.MAV_AUTOPILOT_GENERIC,
            mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED, 0, state, 3)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                         0, 0, state, 3)


def state_fields(outputs: dict, t: float, points: tuple | None = None) -> tuple:
    """Plant outputs at time t -> ((wire.ATTITUDE, values), (wire.LOCAL_POSITION_NED, values),
    (wire.IMAGE_FEATURES, values)), the state of one step for :meth:`Link.send_wire`.

    Parameters
    ----------
    outputs : dict
        FMU outputs (docs/fmu_variables.md): x, y, z [m] and vx, vy, vz [m/s] NED; phi, theta, psi
        [rad] ZYX; p, q, r [rad/s] FRD; img_u, img_v [px]; visible (0/1).
    t : float
        Simulation time of the outputs, s.
    points : (pixels (n, 2) px, visible (n,) bool) or None
        Several feature points (fmu_plant.Plant.features, n <= MAX_FEATURES): IMAGE_FEATURES
        carries all n (count = n, visible bit i = point i + 1); None: the one feature of
        ``outputs`` (count = 1).
    """
    o = outputs
    ms = int(round(t * 1e3))
    if points is None:
        feat = (stamp_usec(t), [o["img_u"], *_PAD], [o["img_v"], *_PAD], 0, 1,
                1 if o["visible"] > 0.5 else 0)
    else:
        pixels, visible = points
        n = len(pixels)
        pad = [0.0] * (MAX_FEATURES - n)
        bits = sum(1 << i for i in range(n) if visible[i])
        feat = (stamp_usec(t), [float(p) for p in pixels[:, 0]] + pad, [float(p) for p in pixels[:, 1]] + pad,
                0, n, bits)
    return ((wire.ATTITUDE, (ms, o["phi"], o["theta"], o["psi"], o["p"], o["q"], o["r"])),
            (wire.LOCAL_POSITION_NED, (ms, o["x"], o["y"], o["z"], o["vx"], o["vy"], o["vz"])),
            (wire.IMAGE_FEATURES, feat))


def feature_points(v: tuple) -> tuple[np.ndarray, np.ndarray]:
    """A :data:`STATE_GROUP` tuple -> (pixels (count, 2) px, visible (count,) bool): every point
    its IMAGE_FEATURES carries."""
    n = v[_COUNT]
    pixels = np.array([v[_U:_U + n], v[_V:_V + n]], dtype=float).T.reshape(n, 2)
    return pixels, np.array([bool(v[_VISIBLE] >> i & 1) for i in range(n)])


def state_messages(outputs: dict, t: float) -> list:
    """:func:`state_fields` as pymavlink objects: [ATTITUDE, LOCAL_POSITION_NED, IMAGE_FEATURES]."""
    return [w.cls(*values) for w, values in state_fields(outputs, t)]


def measurement(att, pos, feat) -> Measurement:
    """ATTITUDE + LOCAL_POSITION_NED + IMAGE_FEATURES -> controller Measurement.

    The time is IMAGE_FEATURES.time_usec / 1e6 (us resolution); feature 0 is the tracked point,
    ``pixel`` is None when its visible bit is clear.
    """
    visible = feat.count >= 1 and (feat.visible & 1)
    return Measurement(
        t=feat.time_usec / 1e6,
        pos_ned=np.array((pos.x, pos.y, pos.z)),
        vel_ned=np.array((pos.vx, pos.vy, pos.vz)),
        euler=np.array((att.roll, att.pitch, att.yaw)),
        rates_body=np.array((att.rollspeed, att.pitchspeed, att.yawspeed)),
        pixel=np.array((feat.u[0], feat.v[0])) if visible else None,
    )


def pack_state(v: tuple, z: np.ndarray) -> float:
    """:func:`measurement` of a :data:`STATE_GROUP` tuple ``v``, written into the packed
    measurement ``z`` (15,) in controller.types.MEASUREMENT_LAYOUT order instead (pixel NaN and
    visible 0.0 when the visible bit is clear): the controller node's fast path, no Measurement
    object. Returns its time, s."""
    z[:14] = _MEASURED(v)
    if v[_COUNT] >= 1 and (v[_VISIBLE] & 1):
        z[14] = 1.0
    else:
        z[12], z[13], z[14] = math.nan, math.nan, 0.0
    return v[_T_FEAT] / 1e6


def setpoint_fields(cmd: Command, stamp: int, mode: str, limits: SetpointLimits,
                    target: tuple[int, int]) -> tuple:
    """Controller Command -> (MessageWire, values) of the setpoint answering the state stamped
    ``stamp`` [us].

    Torque mode: THRUST_TORQUE_SETPOINT(thrust = u [N], tau [N]). Rate mode: SET_ATTITUDE_TARGET
    with type_mask = 128 (attitude ignored), body rates = cmd.rates_sp [rad/s], thrust = u /
    limits.thrust_max_n, q = identity (ignored), time_boot_ms = stamp // 1000.
    """
    if mode == "torque":
        tau = cmd.tau
        return wire.THRUST_TORQUE_SETPOINT, (stamp, float(cmd.u), [float(tau[0]), float(tau[1]), float(tau[2])],
                                             *target)
    if mode == "rate":
        p, q, r = (float(v) for v in cmd.rates_sp)
        return wire.SET_ATTITUDE_TARGET, (stamp // 1000, *target, RATE_TYPE_MASK, [1.0, 0.0, 0.0, 0.0], p, q, r,
                                          cmd.u / limits.thrust_max_n)
    raise ValueError(f"unknown controller mode {mode!r} (torque|rate)")


def setpoint_message(cmd: Command, stamp: int, mode: str, limits: SetpointLimits,
                     target: tuple[int, int]):
    """:func:`setpoint_fields` as a pymavlink object."""
    w, values = setpoint_fields(cmd, stamp, mode, limits, target)
    return w.cls(*values)


def diagnostics_fields(diag: dict | tuple, stamp: int) -> tuple:
    """Controller diagnostics -> (wire.IBVS_DIAGNOSTICS, values) (NaN where the controller has
    none).

    ``diag`` is a ``diagnostics()`` dict or the (theta_hat_norm, e_norm, e1_u, e1_v) tuple of a
    controller's ``trace()``.
    """
    if isinstance(diag, tuple):
        return wire.IBVS_DIAGNOSTICS, (stamp, float(diag[0]), float(diag[1]), [float(diag[2]), float(diag[3])])
    e1 = diag.get("e1")
    e1 = [float(e1[0]), float(e1[1])] if e1 is not None else [math.nan, math.nan]
    return wire.IBVS_DIAGNOSTICS, (stamp, float(diag.get("theta_hat_norm", math.nan)),
                                   float(diag.get("e_norm", math.nan)), e1)


def diagnostics_message(diag: dict | tuple, stamp: int):
    """:func:`diagnostics_fields` as a pymavlink object."""
    w, values = diagnostics_fields(diag, stamp)
    return w.cls(*values)


def diagnostics_from_message(msg) -> dict:
    """IBVS_DIAGNOSTICS -> the diagnostics dict run_core.results.RunRecorder takes."""
    return {"theta_hat_norm": msg.theta_hat_norm, "e_norm": msg.e_norm, "e1": tuple(msg.e1)}

def decode_setpoint(msg, limits: SetpointLimits, us: tuple[int, int]) -> Setpoint | str:
    """Validate a received setpoint message.

    Parameters
    ----------
    msg : THRUST_TORQUE_SETPOINT or SET_ATTITUDE_TARGET
    limits : SetpointLimits
    us : (int, int)
        Our (system id, component id); the message must target them.

    Returns
    -------
    Setpoint or str
        The setpoint, or the name of the rejection: ``wrong_target``, ``non_finite``,
        ``thrust_out_of_range``, ``tau_out_of_range``, ``rate_out_of_range``, ``bad_type_mask``,
        ``not_a_setpoint``. A rejected setpoint is never applied.
    """
    mid = msg.get_msgId()
    if mid == mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT:
        t0, t1, t2 = msg.tau
        return torque_setpoint(msg.time_usec, msg.thrust, t0, t1, t2, msg.target_system, msg.target_component,
                               limits, us)
    if mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
        return rate_setpoint(msg.time_boot_ms, msg.target_system, msg.target_component, msg.type_mask,
                             msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust, limits, us)
    return "not_a_setpoint"


def torque_setpoint(time_usec: int, thrust: float, t0: float, t1: float, t2: float, target_system: int,
                    target_component: int, limits: SetpointLimits, us: tuple[int, int]) -> Setpoint | str:
    """:func:`decode_setpoint` of THRUST_TORQUE_SETPOINT's fields (thrust [N], tau [N])."""
    if target_system != us[0] or target_component != us[1]:
        return "wrong_target"
    isfinite = math.isfinite
    if not (isfinite(thrust) and isfinite(t0) and isfinite(t1) and isfinite(t2)):
        return "non_finite"
    if not 0.0 <= thrust <= limits.thrust_max_n:
        return "thrust_out_of_range"
    m0, m1, m2 = limits.tau_max
    if abs(t0) > m0 or abs(t1) > m1 or abs(t2) > m2:
        return "tau_out_of_range"
    return Setpoint(int(time_usec), float(thrust), np.array((t0, t1, t2), dtype=float), None)


def rate_setpoint(time_boot_ms: int, target_system: int, target_component: int, type_mask: int, p: float,
                  q: float, r: float, thrust: float, limits: SetpointLimits,
                  us: tuple[int, int]) -> Setpoint | str:
    """:func:`decode_setpoint` of SET_ATTITUDE_TARGET's fields (body rates [rad/s], normalised
    thrust)."""
    if target_system != us[0] or target_component != us[1]:
        return "wrong_target"
    if type_mask != RATE_TYPE_MASK:
        return "bad_type_mask"
    isfinite = math.isfinite
    if not (isfinite(thrust) and isfinite(p) and isfinite(q) and isfinite(r)):
        return "non_finite"
    if not 0.0 <= thrust <= 1.0:
        return "thrust_out_of_range"
    rmax = limits.rate_max_rad_s
    if abs(p) > rmax or abs(q) > rmax or abs(r) > rmax:
        return "rate_out_of_range"
    return Setpoint(int(time_boot_ms) * 1000, float(thrust) * limits.thrust_max_n, None,
                    np.array((p, q, r), dtype=float))


#: the controller's answer to one state in one datagram, per controller mode: the setpoint, then
#: its IBVS_DIAGNOSTICS (what the controller node sends; :func:`reply_values` reads it)
REPLY_GROUPS = {"torque": wire.FrameGroup((wire.THRUST_TORQUE_SETPOINT, wire.IBVS_DIAGNOSTICS)),
                "rate": wire.FrameGroup((wire.SET_ATTITUDE_TARGET, wire.IBVS_DIAGNOSTICS))}


def reply_values(mode: str, v: tuple, limits: SetpointLimits,
                 us: tuple[int, int]) -> tuple[Setpoint | str, tuple[int, float, float, float, float]]:
    """A :data:`REPLY_GROUPS` ``[mode]`` tuple -> (:func:`decode_setpoint` of its setpoint,
    IBVS_DIAGNOSTICS' (time_usec, theta_hat_norm, e_norm, e1_u, e1_v))."""
    if mode == "torque":
        return torque_setpoint(*v[:7], limits, us), v[7:12]
    # SET_ATTITUDE_TARGET in wire order: time_boot_ms, q[4], p, q, r, thrust, target_system, target_component, type_mask
    return rate_setpoint(v[0], v[9], v[10], v[11], v[5], v[6], v[7], v[8], limits, us), v[12:17]
