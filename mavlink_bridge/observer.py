"""The observer output (``--mavlink-out URL``): the vehicle as ground-control tools expect it,
on links of its own, outside the lockstep loop.

Each observer URL (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:``; :func:`mavlink_bridge.transport.
open_transport`) is a separate :class:`mavlink_bridge.link.Link` with the vehicle's ids (1, 1) that
accepts frames from anyone. The plant node serves it from its wall-clock tick
(:meth:`mavlink_bridge.plant_node.PlantNode.tick`, every step and between the slices of every
wait), so telemetry flows at wall-clock rates whatever the simulation speed, in every state
(start-up, lockstep, failsafe).

Streamed (per link; rates changeable by SET_MESSAGE_INTERVAL): HEARTBEAT at 1 Hz; at
``rate_hz`` (default 10 Hz): SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
GLOBAL_POSITION_INT, GPS_RAW_INT, EXTENDED_SYS_STATE and the IBVS diagnostics as NAMED_VALUE_FLOAT
("theta_hat", "e_norm", "e1_u", "e1_v"; finite values only). Positions are the NED state mapped
onto :data:`HOME` (flat earth: the NED origin at HOME, altitude HOME alt - z).

Answered: PARAM_REQUEST_LIST / PARAM_REQUEST_READ (the FMU's parameters of the run, REAL32,
read-only), PARAM_SET (PARAM_VALUE with the unchanged value + STATUSTEXT), COMMAND_LONG /
COMMAND_INT addressed to us (target system 1 or 0, component 1 or 0): REQUEST_MESSAGE
(AUTOPILOT_VERSION, HOME_POSITION, GPS_GLOBAL_ORIGIN, MESSAGE_INTERVAL's subjects and every streamed
message: ACCEPTED and sent; other ids UNSUPPORTED), REQUEST_AUTOPILOT_CAPABILITIES (ACCEPTED +
AUTOPILOT_VERSION), SET_MESSAGE_INTERVAL (ACCEPTED for a streamed message, interval -1 = off,
0 = default or >= 10 ms; DENIED otherwise), GET_MESSAGE_INTERVAL (ACCEPTED + MESSAGE_INTERVAL),
anything else (ARM, modes, takeoff, ...) UNSUPPORTED; PING (a request: target 0/0) echoed to its
sender; TIMESYNC (tc1 = 0) answered with our clock in ns; MISSION_REQUEST_LIST answered
MISSION_COUNT 0; FILE_TRANSFER_PROTOCOL (MAVFTP, which AUTOPILOT_VERSION does not offer) answered
at once with a NAK (FileNotFound; an ACK for TerminateSession / ResetSessions), so a GCS that
tries it anyway (MAVProxy's parameter download) falls back to the PARAM protocol without waiting.

Nothing received here reaches the FMU or the controller: the observer only reads the plant node's
newest outputs, time, failsafe state and diagnostics. Every received message is counted by name
(``gcs_messages`` in summary.json), apart from the control link's rejections.
"""
from __future__ import annotations

import collections
import math
import struct
import time
from dataclasses import dataclass

from mavlink_bridge import codec
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import open_transport

mav = codec.mav

#: (latitude deg, longitude deg, altitude m AMSL) of the NED origin: PX4 SITL's default home
HOME = (47.397742, 8.545594, 488.0)
EARTH_RADIUS_M = 6378137.0
#: default telemetry rate, Hz (wall clock)
DEFAULT_RATE_HZ = 10.0
#: SET_MESSAGE_INTERVAL: the shortest interval granted, us
MIN_INTERVAL_US = 10_000
#: project version in AUTOPILOT_VERSION.flight_sw_version (major, minor, patch), type OFFICIAL
SW_VERSION = (0, 1, 0)
#: MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE (16): the name of pymavlink >= 2.4.41; the
#: declared lower bound 2.4.40 still calls the same bit PARAM_UNION
PARAM_ENCODE_BYTEWISE = 16
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | PARAM_ENCODE_BYTEWISE)
_FTP_TERMINATE, _FTP_RESET, _FTP_ACK, _FTP_NAK, _FTP_ERR_NOT_FOUND = 1, 2, 128, 129, 10
_POLL_S = 0.005                     # the links are read at most every 5 ms
_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION)
STREAMED = {name: getattr(mav, "MAVLINK_MSG_ID_" + name) for name in (
    "HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "NAMED_VALUE_FLOAT")}
_ONCE = {mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mav.MAVLINK_MSG_ID_HOME_POSITION,
         mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN}


def geodetic(x: float, y: float, z: float, home=HOME) -> tuple[float, float, float]:
    """NED position [m] -> (lat deg, lon deg, alt m AMSL), flat earth around ``home``."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(x / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - z


def quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles [rad] -> (w, x, y, z) of the body -> NED rotation."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _clamp_int(v: float, lo: int, hi: int) -> int:
    return int(min(max(round(v), lo), hi)) if math.isfinite(v) else 0


@dataclass
class _Out:
    """One observer link and its message schedule."""

    url: str
    link: Link
    interval: dict          # message id -> period s (None = off)
    due: dict               # message id -> wall clock of the next send


class Observer:
    """Telemetry and GCS requests on links of their own (module docstring).

    Parameters
    ----------
    urls : sequence of str
        Transport URLs (udpout:, udpin:, tcp:, tcpin:).
    rate_hz : float
        Telemetry rate, Hz of wall clock (HEARTBEAT is 1 Hz whatever it is).
    ids : (int, int)
        Our (system, component): the vehicle's.
    home : (lat deg, lon deg, alt m)
    """

    def __init__(self, urls, rate_hz: float = DEFAULT_RATE_HZ, ids: tuple[int, int] = (1, 1), home=HOME):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"observer rate {rate_hz!r} Hz: must be > 0")
        self.rate_hz, self.ids, self.home = float(rate_hz), ids, home
        self.outs: list[_Out] = []
        try:
            for url in urls:
                link = Link(open_transport(url, write_timeout_s=0.0), LinkConfig(*ids, allow_mavlink1=True))
                self.outs.append(_Out(url, link, self._default_intervals(), {}))
        except BaseException:
            self.close()
            raise
        self.node = None
        self.params: list[tuple[str, float]] = []
        self.gcs_messages: collections.Counter[str] = collections.Counter()
        self.requests_answered = 0
        self._next_poll = 0.0
        self._t0 = time.monotonic()

    def _default_intervals(self) -> dict:
        period = 1.0 / self.rate_hz
        return {mid: (1.0 if name == "HEARTBEAT" else period) for name, mid in STREAMED.items()}

    @property
    def gcs_total(self) -> int:
        return sum(self.gcs_messages.values())

    def __enter__(self) -> "Observer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for o in self.outs:
            o.link.close()

    def attach(self, node, params: dict[str, float]) -> None:
        """Observe ``node`` (a PlantNode: ``y_now``, ``t_now``, ``failsafe``, ``diags``,
        ``system_status()``); serve ``params`` (name -> value) read-only."""
        self.node = node
        self.params = [(name[:16], float(v)) for name, v in params.items()]

    # --- the tick ----------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> None:
        """Read requests and send what is due (cheap when nothing is)."""
        now = time.perf_counter() if now is None else now
        if now < self._next_poll:
            return
        self._next_poll = now + _POLL_S
        for o in self.outs:
            for m in o.link.drain(0.0):
                self._handle(o, m)
            due = [mid for mid, period in o.interval.items()
                   if period is not None and now >= o.due.get(mid, 0.0)]
            if not due:
                continue
            msgs = []
            for mid in due:
                o.due[mid] = now + o.interval[mid]
                msgs += self.build(mid)
            if msgs:
                o.link.send(*msgs)

    def goodbye(self) -> None:
        """Three HEARTBEATs with MAV_STATE_POWEROFF on every observer link (the run is over)."""
        for o in self.outs:
            for _ in range(3):
                o.link.send(codec.heartbeat("vehicle", active=False))

    # --- telemetry ---------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        t = None if self.node is None else self.node.t_now
        if t is None:
            return int((time.monotonic() - self._t0) * 1e3) & 0xFFFFFFFF
        return int(round(t * 1e3)) & 0xFFFFFFFF

    def build(self, mid: int) -> list:
        """The message(s) of id ``mid`` for the state now ([] when there is nothing to show)."""
        node = self.node
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            status = mav.MAV_STATE_BOOT if node is None else node.system_status()
            return [codec.heartbeat("vehicle", status=status)]
        if mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            major, minor, patch = SW_VERSION
            return [mav.MAVLink_autopilot_version_message(
                CAPABILITIES, (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL,
                0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x68656C697673)]        # uid "helivs"
        if mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self.home
            return [mav.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
                                                      0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)]
        if mid == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            lat, lon, alt = self.home
            return [mav.MAVLink_gps_global_origin_message(int(lat * 1e7), int(lon * 1e7), int(alt * 1e3))]
        y = None if node is None else node.y_now
        if y is None:
            return []
        ms = self._boot_ms()
        if mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            healthy = _SENSORS if node.failsafe is None else _SENSORS & ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            return [mav.MAVLink_sys_status_message(_SENSORS, _SENSORS, healthy, 0, 0xFFFF, -1, -1,
                                                   0, 0, 0, 0, 0, 0)]
        if mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            return [mav.MAVLink_attitude_message(ms, y["phi"], y["theta"], y["psi"], y["p"], y["q"], y["r"])]
        if mid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return [mav.MAVLink_attitude_quaternion_message(ms, *quaternion(y["phi"], y["theta"], y["psi"]),
                                                            y["p"], y["q"], y["r"])]
        if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return [mav.MAVLink_local_position_ned_message(ms, y["x"], y["y"], y["z"], y["vx"], y["vy"], y["vz"])]
        lat, lon, alt = geodetic(y["x"], y["y"], y["z"], self.home)
        heading = math.degrees(y["psi"]) % 360.0
        if mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            cm = lambda v: _clamp_int(100 * v, -32768, 32767)  # noqa: E731
            return [mav.MAVLink_global_position_int_message(
                ms, _clamp_int(lat * 1e7, -900000000, 900000000), _clamp_int(lon * 1e7, -1800000000, 1800000000),
                _clamp_int(alt * 1e3, -2**31, 2**31 - 1), _clamp_int(-y["z"] * 1e3, -2**31, 2**31 - 1),
                cm(y["vx"]), cm(y["vy"]), cm(y["vz"]), _clamp_int(heading * 100, 0, 35999))]
        if mid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            ground = math.hypot(y["vx"], y["vy"])
            cog = math.degrees(math.atan2(y["vy"], y["vx"])) % 360.0
            return [mav.MAVLink_gps_raw_int_message(
                int(ms * 1000), mav.GPS_FIX_TYPE_3D_FIX, _clamp_int(lat * 1e7, -900000000, 900000000),
                _clamp_int(lon * 1e7, -1800000000, 1800000000), _clamp_int(alt * 1e3, -2**31, 2**31 - 1),
                100, 100, _clamp_int(ground * 100, 0, 65534), _clamp_int(cog * 100, 0, 35999), 12)]
        if mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            on_ground = -y["z"] < 0.05 and abs(y["vz"]) < 0.1
            landed = mav.MAV_LANDED_STATE_ON_GROUND if on_ground else mav.MAV_LANDED_STATE_IN_AIR
            return [mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed)]
        if mid == mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            diag = next(reversed(node.diags.values()), None) if node.diags else None
            if diag is None:
                return []
            e1 = diag.get("e1") or (math.nan, math.nan)
            values = (("theta_hat", diag.get("theta_hat_norm")), ("e_norm", diag.get("e_norm")),
                      ("e1_u", e1[0]), ("e1_v", e1[1]))
            return [mav.MAVLink_named_value_float_message(ms, name.encode(), float(v))
                    for name, v in values if v is not None and math.isfinite(v)]
        return []

    # --- requests ----------------------------------------------------------------------------
    def _for_us(self, m) -> bool:
        return m.target_system in (0, self.ids[0]) and m.target_component in (0, self.ids[1])

    def _param(self, i: int):
        name, value = self.params[i]
        return mav.MAVLink_param_value_message(name.encode(), value, mav.MAV_PARAM_TYPE_REAL32,
                                               len(self.params), i)

    def _index_of(self, param_id) -> int | None:
        name = param_id.decode(errors="replace") if isinstance(param_id, bytes) else str(param_id)
        name = name.rstrip("\0")
        for i, (n, _) in enumerate(self.params):
            if n == name:
                return i
        return None

    def _handle(self, o: _Out, m) -> None:
        name = m.get_type()
        self.gcs_messages[name] += 1
        send, reply = o.link.send, []
        src = (m.get_srcSystem(), m.get_srcComponent())
        if name == "PARAM_REQUEST_LIST":
            if self._for_us(m):
                for i in range(0, len(self.params), 10):        # chunks of 10 PARAM_VALUEs
                    send(*(self._param(j) for j in range(i, min(i + 10, len(self.params)))))
                self.requests_answered += 1
            return
        if name == "PARAM_REQUEST_READ" and self._for_us(m):
            i = m.param_index if m.param_index >= 0 else self._index_of(m.param_id)
            if i is not None and 0 <= i < len(self.params):
                reply.append(self._param(i))
            else:
                reply.append(self._text(mav.MAV_SEVERITY_WARNING, f"no parameter {m.param_id!r}"))
        elif name == "PARAM_SET" and self._for_us(m):
            i = self._index_of(m.param_id)
            if i is not None:
                reply += [self._param(i), self._text(mav.MAV_SEVERITY_WARNING,
                          f"{self.params[i][0]} is read-only (an FMU parameter of the run)")]
            else:
                reply.append(self._text(mav.MAV_SEVERITY_WARNING, f"no parameter {m.param_id!r}"))
        elif name in ("COMMAND_LONG", "COMMAND_INT") and self._for_us(m):
            reply += self._command(o, m, src)
        elif name == "PING" and m.target_system == 0 and m.target_component == 0:
            reply.append(mav.MAVLink_ping_message(m.time_usec, m.seq, *src))
        elif name == "TIMESYNC" and m.tc1 == 0:
            reply.append(mav.MAVLink_timesync_message(time.monotonic_ns(), m.ts1))
        elif name == "MISSION_REQUEST_LIST" and self._for_us(m):
            reply.append(mav.MAVLink_mission_count_message(*src, 0, m.mission_type))
        elif name == "FILE_TRANSFER_PROTOCOL" and m.target_system in (0, self.ids[0]) and len(m.payload) >= 12:
            seq, session, opcode = struct.unpack_from("<HBB", bytes(m.payload))
            ack = opcode in (_FTP_TERMINATE, _FTP_RESET)
            op = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, _FTP_ACK if ack else _FTP_NAK,
                             0 if ack else 1, opcode, 0, 0, 0) + (b"" if ack else bytes((_FTP_ERR_NOT_FOUND,)))
            reply.append(mav.MAVLink_file_transfer_protocol_message(0, *src, list(op.ljust(251, b"\0"))))
        if reply:
            self.requests_answered += 1
            send(*reply)

    def _text(self, severity: int, text: str):
        return mav.MAVLink_statustext_message(severity, text[:50].encode())

    def _command(self, o: _Out, m, src) -> list:
        cmd, p1, p2 = m.command, m.param1, m.param2
        ack = lambda r: mav.MAVLink_command_ack_message(cmd, r, 0, 0, *src)  # noqa: E731
        whole = codec.is_whole(p1) and 0 <= p1 < (1 << 24)
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            if not whole:
                return [ack(mav.MAV_RESULT_DENIED)]
            mid = int(p1)
            if mid == mav.MAVLINK_MSG_ID_MESSAGE_INTERVAL and codec.is_whole(p2):
                return [ack(mav.MAV_RESULT_ACCEPTED), self._interval_message(o, int(p2))]
            if mid in _ONCE or mid in o.interval:
                msgs = self.build(mid)
                return [ack(mav.MAV_RESULT_ACCEPTED if msgs else mav.MAV_RESULT_TEMPORARILY_REJECTED), *msgs]
            return [ack(mav.MAV_RESULT_UNSUPPORTED)]
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [ack(mav.MAV_RESULT_ACCEPTED), *self.build(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (whole and codec.is_whole(p2)) or int(p1) not in o.interval:
                return [ack(mav.MAV_RESULT_DENIED)]
            mid, us = int(p1), int(p2)
            if us == -1:
                o.interval[mid] = None
            elif us == 0:
                o.interval[mid] = self._default_intervals()[mid]
            elif MIN_INTERVAL_US <= us <= 1e9:
                o.interval[mid] = us / 1e6
            else:
                return [ack(mav.MAV_RESULT_DENIED)]
            o.due.pop(mid, None)
            return [ack(mav.MAV_RESULT_ACCEPTED)]
        if cmd == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not whole:
                return [ack(mav.MAV_RESULT_DENIED)]
            return [ack(mav.MAV_RESULT_ACCEPTED), self._interval_message(o, int(p1))]
        return [ack(mav.MAV_RESULT_UNSUPPORTED)]

    def _interval_message(self, o: _Out, mid: int):
        period = o.interval.get(mid, 0.0)
        us = -1 if period is None else 0 if mid not in o.interval else int(round(period * 1e6))
        return mav.MAVLink_message_interval_message(mid, us)

    def summary(self) -> dict:
        """The ``observer`` entry of summary.json."""
        return {"links": [o.url for o in self.outs], "rate_hz": self.rate_hz, "home": list(self.home),
                "gcs_messages": self.gcs_total, "by_type": dict(self.gcs_messages),
                "requests_answered": self.requests_answered,
                "frames_sent": sum(o.link.frames_sent for o in self.outs),
                "frames_received": sum(o.link.frames_received for o in self.outs),
                "rejections": dict(sum((o.link.rejections for o in self.outs), collections.Counter()))}
