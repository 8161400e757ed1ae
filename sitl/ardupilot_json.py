"""ArduPilot SITL's JSON physics backend, served from the FMU.

Protocol (ArduPilot libraries/SITL/SIM_JSON.cpp, SIM_JSON.h, libraries/SITL/examples/JSON/):

- SITL (``--model JSON[:IP]``) sends one UDP datagram per physics frame to port 9002:
  little-endian ``<HHI16H>`` = magic 18458, frame_rate [Hz], frame_count, pwm[16] [us]
  (40 bytes), or with SERVO_32_ENABLE ``<HHI32H>`` = magic 29569, ..., pwm[32] (72 bytes).
- The physics answers each one, to the sender's address, with one JSON object framed by
  newlines: ``\\n{...}\\n``. SIM_JSON turns newlines into NULs and parses the text between the
  last two NULs, so the leading newline makes the very first reply parseable too. Its parser
  is ``strstr`` + ``sscanf("[%f, %f, %f]")`` + ``atof`` after ``"key":``, so the JSON must be
  compact (no space after ':'): we write ``json.dumps(..., separators=(",", ":"))``.
- Fields we send: ``timestamp`` (physics time, s, strictly increasing), ``imu.gyro`` (body
  rates p, q, r, rad/s, FRD), ``imu.accel_body`` (specific force, m/s^2, FRD: (0, 0, -g) at
  rest), ``position`` (NED, m, relative to the start point on the ground, which is SITL's
  --home), ``quaternion`` (body->NED, [w, x, y, z]) and ``velocity`` (NED, m/s).

Each accepted servo packet steps the physics by 1 / frame_rate, so ArduPilot's lockstep runs at
whatever speed it asks for. Rejected datagrams (wrong size, wrong magic, frame_rate 0) are
counted by reason and not answered. A frame_count lower than the previous one means SITL
restarted: the vehicle is reset to its start state (timestamps keep increasing).
"""
from __future__ import annotations

import collections
import json
import logging
import math
import socket
import struct

from mavlink_bridge.transport import bind_or_explain
from sitl.heli_servos import HeliActuators, RotorParams, VehicleParams, decode_ardupilot
from sitl.sensors import GroundedPlant

log = logging.getLogger("helivs.sitl.json")

MAGIC_16 = 18458
MAGIC_32 = 29569
PACKET_16 = struct.Struct("<HHI16H")
PACKET_32 = struct.Struct("<HHI32H")
JSON_PORT = 9002


class ServoPacket(tuple):
    """(magic, frame_rate, frame_count, pwm tuple)."""

    __slots__ = ()

    @property
    def magic(self) -> int:
        return self[0]

    @property
    def frame_rate(self) -> int:
        return self[1]

    @property
    def frame_count(self) -> int:
        return self[2]

    @property
    def pwm(self) -> tuple:
        return self[3]


def parse_servo_packet(data: bytes) -> ServoPacket | str:
    """Decode a servo datagram; returns the packet or a rejection reason
    (``short``, ``bad_size``, ``bad_magic``, ``bad_frame_rate``)."""
    n = len(data)
    if n < 4:
        return "short"
    magic = struct.unpack_from("<H", data)[0]
    if magic == MAGIC_16:
        fmt = PACKET_16
    elif magic == MAGIC_32:
        fmt = PACKET_32
    else:
        return "bad_magic" if n in (PACKET_16.size, PACKET_32.size) else ("short" if n < PACKET_16.size else "bad_size")
    if n != fmt.size:
        return "short" if n < fmt.size else "bad_size"
    f = fmt.unpack(data)
    if f[1] == 0:
        return "bad_frame_rate"
    return ServoPacket((f[0], f[1], f[2], f[3:]))


def build_servo_packet(pwm, frame_rate: int = 1200, frame_count: int = 0, channels: int = 16) -> bytes:
    """A servo packet as SITL sends it (for tests and tools)."""
    fmt, magic = (PACKET_16, MAGIC_16) if channels == 16 else (PACKET_32, MAGIC_32)
    pwm = list(pwm) + [0] * (channels - len(pwm))
    return fmt.pack(magic, frame_rate, frame_count, *pwm[:channels])


def json_line(t: float, gyro, accel_body, position, quaternion, velocity) -> bytes:
    """The reply for one frame, framed by newlines (module docstring)."""
    vals = (t, *gyro, *accel_body, *position, *quaternion, *velocity)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"non-finite physics state at t = {t}")
    doc = {"timestamp": t,
           "imu": {"gyro": list(gyro), "accel_body": list(accel_body)},
           "position": list(position),
           "quaternion": list(quaternion),
           "velocity": list(velocity)}
    return b"\n" + json.dumps(doc, separators=(",", ":")).encode("ascii") + b"\n"


class ArduPilotJsonPhysics:
    """Servo packets in, JSON lines out, the FMU in between (no sockets: see JsonPhysicsServer).

    Parameters
    ----------
    plant_params : dict
        FMU parameters (scenario.plant_params); the vehicle starts on the ground below
        (x0, y0) with yaw psi0.
    rotor : RotorParams
    fmu_path : path or None

    Attributes
    ----------
    stats : collections.Counter
        ``frames`` (answered), ``duplicates`` (frame_count repeated: SITL resent), ``gaps``
        (frames missing), ``resets`` (SITL restarted), ``rejected_<reason>``.
    start : (x0, y0)
        Offset subtracted from the FMU's x, y for ``position`` (SITL home = the start point).
    """

    def __init__(self, plant_params: dict, rotor: RotorParams = RotorParams(), fmu_path=None):
        self.plant_params = dict(plant_params)
        self.rotor = rotor
        self.fmu_path = fmu_path
        self.stats: collections.Counter[str] = collections.Counter()
        self.body = GroundedPlant(self.plant_params, start="ground", fmu_path=fmu_path)
        self.vehicle = VehicleParams.from_params(self.body.params)
        self.actuators = HeliActuators(self.vehicle, rotor)
        self.start = (self.body.params["x0"], self.body.params["y0"])
        self.last_frame: int | None = None
        self.last_pwm: tuple = ()
        self.time_ns = 0               # physics time, integer ns (no float drift over a long run)
        self.on_step = None            # optional callable(self) after every physics step

    @property
    def time(self) -> float:
        """Physics time of the last reply, s (monotonic across SITL restarts)."""
        return self.time_ns * 1e-9

    def close(self) -> None:
        self.body.close()

    def _restart(self) -> None:
        self.body.close()
        self.body = GroundedPlant(self.plant_params, start="ground", fmu_path=self.fmu_path)
        self.actuators = HeliActuators(self.vehicle, self.rotor)

    def handle(self, data: bytes) -> bytes | None:
        """One datagram -> the reply (bytes) or None if rejected (counted in ``stats``)."""
        pkt = parse_servo_packet(data)
        if isinstance(pkt, str):
            self.stats["rejected_" + pkt] += 1
            return None
        fc = pkt.frame_count
        if self.last_frame is not None:
            if fc < self.last_frame:
                self.stats["resets"] += 1
                log.warning("servo frame_count went back (%d -> %d): SITL restarted, resetting the vehicle",
                            self.last_frame, fc)
                self._restart()
            elif fc == self.last_frame:
                self.stats["duplicates"] += 1
            elif fc > self.last_frame + 1:
                self.stats["gaps"] += fc - self.last_frame - 1
        self.last_frame = fc
        self.last_pwm = pkt.pwm
        self.time_ns += round(1e9 / pkt.frame_rate)
        self.step(pkt.pwm, 1.0 / pkt.frame_rate)
        self.stats["frames"] += 1
        b = self.body
        x, y, z = b.position()
        return json_line(self.time, b.gyro(), b.accel_body(), (x - self.start[0], y - self.start[1], z),
                         b.quaternion(), b.velocity())

    def step(self, pwm, dt: float) -> None:
        """Servos -> (u, tau) -> FMU over dt."""
        b = self.body
        cmd = decode_ardupilot(pwm, self.rotor)
        u, tau = self.actuators.step(cmd, dt, b.gyro(), b.velocity_body())
        b.step(u, tau, dt)
        if self.on_step is not None:
            self.on_step(self)


class JsonPhysicsServer:
    """UDP server for :class:`ArduPilotJsonPhysics` (port 9002 by default).

    ``poll(timeout)`` answers every datagram that has arrived (to its sender). Raises OSError
    with a clear message if the port is taken.
    """

    def __init__(self, physics: ArduPilotJsonPhysics, host: str = "127.0.0.1", port: int = JSON_PORT):
        self.physics = physics
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_or_explain(self.sock, host, port, "UDP", "the JSON physics backend",
                        "is another SITL physics backend running?")
        self.sock.setblocking(False)
        self.peer = None
        self.send_errors = 0

    @property
    def address(self):
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self, timeout: float = 0.0, max_packets: int = 10000) -> int:
        """Serve what is waiting (waiting up to ``timeout`` s for the first); returns the count."""
        import select
        if timeout > 0 and not select.select([self.sock], [], [], timeout)[0]:
            return 0
        n = 0
        while n < max_packets:
            try:
                data, addr = self.sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionResetError:
                continue
            reply = self.physics.handle(data)
            n += 1
            if reply is None:
                continue
            self.peer = addr
            try:
                self.sock.sendto(reply, addr)
            except OSError:
                self.send_errors += 1
        return n

    def close(self) -> None:
        self.sock.close()
