"""MAVLink plumbing of a SITL run: the autopilot link, the controller link, the camera node.

Topology (one process, one select loop, see runner.py)::

    autopilot (ArduPilot tcp:5760 / PX4 udp 14540)  <->  Router  <->  controller (udp, its own process)
                                                          ^
                                      camera node --------+  IMAGE_FEATURES (sys 1, comp 100)

The router

- is the ground station on the autopilot link (system 255, component 190): HEARTBEAT at 1 Hz,
  commands, parameter sets; it keeps the last HEARTBEAT, SYS_STATUS, COMMAND_ACKs and every
  STATUSTEXT (for error messages);
- forwards to the controller only what it consumes: ATTITUDE, LOCAL_POSITION_NED (its x, y
  shifted by ``position_offset``: the autopilot's local origin is the start point on the
  ground, the controller works in the scenario's frame), HEARTBEAT and the camera's
  IMAGE_FEATURES;
- forwards the controller's frames to the autopilot, except IBVS_DIAGNOSTICS (kept for the
  results) and SET_MESSAGE_INTERVAL requests (the router sets the stream rates itself and
  acknowledges them), and rewrites SET_ATTITUDE_TARGET.thrust from the controller's scale
  (u / thrust_max_n, codec.SetpointLimits) into the autopilot's (``thrust_map(u) -> [0, 1]``);
- writes every frame of each link, both directions, to a tlog (pymavlink/MAVProxy format:
  8-byte big-endian microseconds + the raw frame).
"""
from __future__ import annotations

import collections
import logging
import select
import socket
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as apm

from mavlink_bridge import codec
from mavlink_bridge.transport import bind_or_explain

log = logging.getLogger("helivs.sitl.router")
hmav = codec.mav

GCS_IDS = (255, 190)
#: wall seconds without a frame from the controller after which its heartbeat is no longer relayed
CONTROLLER_SILENT_S = 2.0
INT_PARAM_TYPES = {apm.MAV_PARAM_TYPE_UINT8, apm.MAV_PARAM_TYPE_INT8, apm.MAV_PARAM_TYPE_UINT16,
                   apm.MAV_PARAM_TYPE_INT16, apm.MAV_PARAM_TYPE_UINT32, apm.MAV_PARAM_TYPE_INT32}


def param_wire_value(value: float, ptype: int) -> float:
    """The PARAM_SET/PARAM_VALUE float field of ``value``: integer types as their int32 bytes."""
    if ptype in INT_PARAM_TYPES:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


#: MAVLink EVENT (common.xml, id 410): id uint32, event_time_boot_ms uint32, sequence uint16,
#: destination_component, destination_system, log_levels uint8, arguments uint8[40]
MSG_ID_EVENT = 410
_EVENT = struct.Struct("<IIHBBB40s")


def decode_event(payload: bytes) -> tuple[int, int]:
    """(event id, log_levels) of an EVENT payload (MAVLink 2 trims trailing zeros: padded)."""
    ev_id, _t, _seq, _dc, _ds, levels, _args = _EVENT.unpack(payload[:_EVENT.size].ljust(_EVENT.size, b"\0"))
    return ev_id, levels


def load_px4_events(path: Path) -> dict[int, str]:
    """PX4's event metadata (build/<target>/events/all_events.json[.xz]) as id -> message.

    The 32-bit event id is (component id << 24) | sub id; messages keep their ``{n}``
    argument placeholders (the arguments are not decoded)."""
    import json
    import lzma
    raw = lzma.decompress(path.read_bytes()) if path.suffix == ".xz" else path.read_bytes()
    doc = json.loads(raw)
    out = {}
    for comp_id, comp in (doc.get("components") or {}).items():
        for ns in (comp.get("event_groups") or {}).values():
            for sub_id, ev in (ns.get("events") or {}).items():
                out[(int(comp_id) << 24) | int(sub_id)] = ev.get("message", "")
    return out
CAMERA_IDS = (1, 100)   # MAV_COMP_ID_CAMERA
TO_CONTROLLER = {hmav.MAVLINK_MSG_ID_ATTITUDE, hmav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 hmav.MAVLINK_MSG_ID_HEARTBEAT}


class Tlog:
    """Append frames to a .tlog (8-byte big-endian wall-clock us + frame)."""

    def __init__(self, path: Path):
        path.unlink(missing_ok=True)
        self.f = open(path, "ab", buffering=0)

    def write(self, frame: bytes) -> None:
        self.f.write(struct.pack(">Q", int(time.time() * 1e6)) + frame)

    def close(self) -> None:
        self.f.close()


class _Encoder:
    """Encode messages as if from (sysid, compid) with a sequence of their own."""

    def __init__(self, module, sysid: int, compid: int):
        self.mav = module.MAVLink(None, sysid, compid)

    def pack(self, msg) -> bytes:
        return msg.pack(self.mav)


class TcpStream:
    """Autopilot link over TCP (ArduPilot SITL serial0)."""

    datagram = False

    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=1.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        self.sock.setblocking(True)
        try:
            self.sock.sendall(data)
        finally:
            self.sock.setblocking(False)

    def recv(self) -> bytes | None:
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return None
        if not data:
            raise ConnectionError("the autopilot closed its MAVLink connection")
        return data

    def close(self) -> None:
        self.sock.close()


class UdpPeer:
    """A UDP endpoint that answers whoever sent last (``udpin``); ``peer`` may be preset."""

    datagram = True

    def __init__(self, host: str, port: int, peer: tuple[str, int] | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_or_explain(self.sock, host, port, "UDP")
        self.sock.setblocking(False)
        self.peer = peer

    @property
    def address(self):
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(data, self.peer)
            except OSError:
                pass

    def recv(self) -> bytes | None:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, ConnectionResetError):
            return None
        self.peer = addr
        return data

    def close(self) -> None:
        self.sock.close()


class Router:
    """See module docstring.

    Parameters
    ----------
    autopilot : TcpStream or UdpPeer
    controller : UdpPeer
        Where the controller process sends (it connects with ``udpout:`` to its address).
    out_dir : Path
        Receives ``autopilot.tlog`` and ``link.tlog`` (the controller link).
    thrust_map : callable(u [N]) -> float in [0, 1]
    position_offset : (dx, dy)
        Added to LOCAL_POSITION_NED.x, .y on the way to the controller, m.
    thrust_max_n : float
        The controller's thrust scale (codec.SetpointLimits.thrust_max_n).
    """

    def __init__(self, autopilot, controller: UdpPeer, out_dir: Path, thrust_map, position_offset=(0.0, 0.0),
                 thrust_max_n: float = codec.SetpointLimits().thrust_max_n, autopilot_ids=(1, 1)):
        self.ap, self.ctl = autopilot, controller
        self.ap_parser = apm.MAVLink(None, *GCS_IDS)
        self.ap_parser.robust_parsing = True
        self.ctl_parser = hmav.MAVLink(None, 1, 191)
        self.ctl_parser.robust_parsing = True
        self.gcs = _Encoder(apm, *GCS_IDS)
        self.as_autopilot = _Encoder(hmav, *autopilot_ids)
        self.as_camera = _Encoder(hmav, *CAMERA_IDS)
        self.as_controller = _Encoder(hmav, 1, 191)
        self.autopilot_ids = autopilot_ids
        self.thrust_map = thrust_map
        self.offset = position_offset
        self.thrust_max_n = thrust_max_n
        self.ap_tlog = Tlog(out_dir / "autopilot.tlog")
        self.ctl_tlog = Tlog(out_dir / "link.tlog")
        self.forwarding = False          # ArduPilot -> controller forwarding (set at engagement)
        self.heartbeat = None
        self.sys_status = None
        self.local_position = None
        self.attitude = None
        self.rc_channels = None           # the last RC_CHANNELS (ArduPilot's RC input, once live)
        self.acks: dict[int, object] = {}
        self.statustexts: list[tuple[float, int, str]] = []
        self.params: dict[str, float] = {}
        self.last_setpoint = None         # (wall time, u [N], rates) of the controller
        self.diag = None
        self.counts: collections.Counter[str] = collections.Counter()
        self._next_hb = 0.0
        self._ctl_heartbeat = None                   # the controller's last HEARTBEAT message
        self._ctl_heard = 0.0                        # wall clock of its last frame, s
        #: () -> s, the clock of the GCS heartbeat (default wall clock; the runner sets vehicle time)
        self.clock = time.monotonic
        #: PX4 events (EVENT messages) decoded with the build's event metadata, if given
        self.events_catalog: dict[int, str] = {}

    # --- autopilot side --------------------------------------------------------------------
    def send_autopilot(self, *msgs, encoder=None) -> None:
        enc = encoder or self.gcs
        data = b"".join(enc.pack(m) for m in msgs)
        self._log_chunk(self.ap_tlog, data)
        self.ap.send(data)

    def command(self, command: int, *params: float, confirmation: int = 0) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(command, None)
        self.send_autopilot(apm.MAVLink_command_long_message(*self.autopilot_ids, command, confirmation, *p))

    def set_param(self, name: str, value: float, ptype: int = apm.MAV_PARAM_TYPE_REAL32) -> None:
        """PARAM_SET. Integer types travel as their bytes in the float field (PX4 reads the field
        byte for byte; a float(value) would arrive as a huge integer)."""
        self.params.pop(name, None)
        self.send_autopilot(apm.MAVLink_param_set_message(*self.autopilot_ids, name.encode(),
                                                          param_wire_value(value, ptype), ptype))

    def param_confirmed(self, name: str, value: float, ptype: int) -> bool:
        """Whether the autopilot echoed ``name`` with ``value`` (decoded the way it was sent)."""
        got = self.params.get(name)
        if got is None:
            return False
        return param_wire_value(value, ptype) == got if ptype in INT_PARAM_TYPES else abs(got - value) <= 1e-6 * max(
            1.0, abs(value))

    def set_message_interval(self, msg_id: int, interval_us: int) -> None:
        self.command(apm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    def tick(self) -> None:
        """GCS HEARTBEAT once per second of ``clock`` (the vehicle's, so an unpaced run does not
        look like a lost ground station to the autopilot)."""
        now = self.clock()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.send_autopilot(apm.MAVLink_heartbeat_message(apm.MAV_TYPE_GCS, apm.MAV_AUTOPILOT_INVALID, 0, 0,
                                                              apm.MAV_STATE_ACTIVE, 3))
            # the controller's own HEARTBEAT follows its wall clock; the autopilot's link-loss check
            # follows vehicle time: relay it once per vehicle second while the controller is heard
            if self._ctl_heartbeat is not None and time.monotonic() - self._ctl_heard < CONTROLLER_SILENT_S:
                frame = self.as_controller.pack(self._ctl_heartbeat)      # its ids, our sequence
                self._log_chunk(self.ap_tlog, frame)
                self.ap.send(frame)

    def on_autopilot_data(self, data: bytes) -> None:
        for m in self.ap_parser.parse_buffer(data) or ():
            if m.get_type() == "BAD_DATA":
                self.counts["autopilot_bad_data"] += 1
                continue
            buf = bytes(m.get_msgbuf())
            self.ap_tlog.write(buf)
            if (m.get_srcSystem(), m.get_srcComponent()) != self.autopilot_ids:
                continue
            mid = m.get_msgId()
            if mid == apm.MAVLINK_MSG_ID_HEARTBEAT:
                self.heartbeat = m
            elif mid == apm.MAVLINK_MSG_ID_SYS_STATUS:
                self.sys_status = m
            elif mid == apm.MAVLINK_MSG_ID_COMMAND_ACK:
                self.acks[m.command] = m
            elif mid == apm.MAVLINK_MSG_ID_STATUSTEXT:
                text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
                self.statustexts.append((time.monotonic(), m.severity, text.rstrip("\x00")))
                log.info("autopilot: %s", text)
            elif mid == MSG_ID_EVENT:     # not in pymavlink's generated dialects: decoded here
                ev_id, levels = decode_event(bytes(getattr(m, "data", b"")))
                text = self.events_catalog.get(ev_id, f"event id {ev_id:#x}")
                self.statustexts.append((time.monotonic(), levels & 0x0F, text))
                self.counts["events"] += 1
                log.info("autopilot event: %s", text)
            elif mid == apm.MAVLINK_MSG_ID_PARAM_VALUE:
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                self.params[pid.rstrip("\x00")] = m.param_value
            elif mid == apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                self.local_position = m
            elif mid == apm.MAVLINK_MSG_ID_ATTITUDE:
                self.attitude = m
            elif mid == apm.MAVLINK_MSG_ID_RC_CHANNELS:
                self.rc_channels = m
            if self.forwarding and mid in TO_CONTROLLER:
                if mid == apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    fixed = hmav.MAVLink_local_position_ned_message(
                        m.time_boot_ms, m.x + self.offset[0], m.y + self.offset[1], m.z, m.vx, m.vy, m.vz)
                    buf = self.as_autopilot.pack(fixed)
                self._to_controller(buf)

    # --- controller side -------------------------------------------------------------------
    def _to_controller(self, data: bytes) -> None:
        self.ctl_tlog.write(data)
        self.ctl.send(data)

    def publish_features(self, outputs: dict, t: float) -> None:
        """Camera node: IMAGE_FEATURES of the FMU outputs at physics time t, to the controller."""
        feat = codec.state_messages(outputs, t)[2]
        self._to_controller(self.as_camera.pack(feat))
        self.counts["image_features"] += 1

    def end_controller(self) -> None:
        """Tell the controller the run is over (HEARTBEAT MAV_STATE_POWEROFF as the vehicle)."""
        for _ in range(3):
            self._to_controller(self.as_autopilot.pack(codec.heartbeat("vehicle", active=False)))

    def on_controller_data(self, data: bytes) -> None:
        out = []
        for m in self.ctl_parser.parse_buffer(data) or ():
            if m.get_type() == "BAD_DATA":
                self.counts["controller_bad_data"] += 1
                continue
            buf = bytes(m.get_msgbuf())
            self.ctl_tlog.write(buf)
            mid = m.get_msgId()
            self._ctl_heard = time.monotonic()
            if mid == hmav.MAVLINK_MSG_ID_HEARTBEAT:      # relayed on vehicle time by tick()
                self._ctl_heartbeat = m
                continue
            if mid == hmav.MAVLINK_MSG_ID_IBVS_DIAGNOSTICS:
                self.diag = codec.diagnostics_from_message(m)
                continue
            if mid == hmav.MAVLINK_MSG_ID_COMMAND_LONG and m.command == hmav.MAV_CMD_SET_MESSAGE_INTERVAL:
                ack = hmav.MAVLink_command_ack_message(m.command, hmav.MAV_RESULT_ACCEPTED, 0, 0,
                                                       m.get_srcSystem(), m.get_srcComponent())
                self._to_controller(self.as_autopilot.pack(ack))
                continue
            if mid == hmav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                u = float(m.thrust) * self.thrust_max_n
                self.last_setpoint = (time.monotonic(), u, (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate))
                fixed = hmav.MAVLink_set_attitude_target_message(
                    m.time_boot_ms, *self.autopilot_ids, m.type_mask, list(m.q), m.body_roll_rate,
                    m.body_pitch_rate, m.body_yaw_rate, float(self.thrust_map(u)))
                buf = self.as_controller.pack(fixed)
                self.counts["setpoints"] += 1
            out.append(buf)
        if out:
            data = b"".join(out)
            self._log_chunk(self.ap_tlog, data)
            self.ap.send(data)

    # --- the loop --------------------------------------------------------------------------
    def poll(self, extra=(), timeout: float = 0.0) -> list:
        """Wait up to ``timeout`` for any of the links or ``extra`` objects with fileno();
        handles the links, returns the ready ``extra`` objects."""
        fds = [self.ap, self.ctl, *extra]
        ready = select.select(fds, [], [], max(timeout, 0.0))[0]
        if self.ap in ready:              # drain: stale ATTITUDE/LOCAL_POSITION_NED must not queue up
            for _ in range(500):
                data = self.ap.recv()
                if data is None:
                    break
                self.on_autopilot_data(data)
        if self.ctl in ready:
            for _ in range(100):
                data = self.ctl.recv()
                if data is None:
                    break
                self.on_controller_data(data)
        self.tick()
        return [f for f in ready if f in extra]

    def statustext_since(self, t0: float) -> list[str]:
        return [text for t, _sev, text in self.statustexts if t >= t0]

    def prearm_texts(self) -> list[str]:
        """Every distinct pre-arm / arming refusal the autopilot has reported, in order."""
        return list(dict.fromkeys(text for _t, _sev, text in self.statustexts
                                  if text.startswith(("PreArm", "Arm", "Arming", "Preflight"))))

    @staticmethod
    def _log_chunk(tlog: Tlog, data: bytes) -> None:
        # our own chunks are whole frames back to back: log them frame by frame
        i = 0
        while i < len(data):
            if data[i] == 0xFD and i + 10 <= len(data):
                n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            elif data[i] == 0xFE and i + 6 <= len(data):
                n = 8 + data[i + 1]
            else:
                break
            tlog.write(data[i:i + n])
            i += n

    def close(self) -> None:
        self.ap_tlog.close()
        self.ctl_tlog.close()
        for link in (self.ap, self.ctl):
            try:
                link.close()
            except OSError:
                pass
