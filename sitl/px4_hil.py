"""PX4's simulator MAVLink API, served from the FMU.

Protocol (PX4 src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp/.hpp):

- The simulator listens on TCP 4560 (+ instance); PX4 SITL connects as the client, sends a
  HEARTBEAT and asks for HIL_STATE_QUATERNION (SET_MESSAGE_INTERVAL).
- The simulator sends HIL_SENSOR (id 0 is the primary IMU: PX4 sets its clock to its
  ``time_usec`` and steps its lockstep scheduler once per message), HIL_GPS and optionally
  HIL_STATE_QUATERNION (ground truth).
- PX4 answers HIL_ACTUATOR_CONTROLS whenever its actuator outputs update (in lockstep: after
  each sensor step): controls[16] = actuator_outputs_sim (motors 0..1, servos -1..1 by
  pwm_out_sim), mode bit 128 = armed, flags bit 0 = lockstep.

HIL_SENSOR fields we fill (units as PX4 reads them): xacc..zacc specific force m/s^2 FRD
(gravity included: (0, 0, -g) at rest), xgyro..zgyro rad/s, xmag..zmag gauss (the documented
constant NED field rotated into the body), abs_pressure hPa (ISA), diff_pressure 0 hPa,
pressure_alt m, temperature degC (ISA), fields_updated = ACCEL | GYRO | MAG | BARO =
0b111 | 0b111000 | 0b111000000 | 0b1101000000000 (SensorSource of SimulatorMavlink.hpp), id 0.
HIL_GPS: fix 3 (3D), lat/lon degE7, alt mm MSL, eph/epv cm, vel/vn/ve/vd cm/s, cog cdeg
(65535 when slower than 0.1 m/s), 10 satellites, yaw 0 (not provided), at ``gps_rate_hz``.

Lockstep here: sensors of step k are stamped t_k; the FMU steps from t_k to t_k+1 only after a
HIL_ACTUATOR_CONTROLS has arrived in answer (PX4 answers every sensor step once it runs its
controllers). Until PX4's first HIL_ACTUATOR_CONTROLS the server paces itself to the wall clock
(PX4 is still booting and sends nothing to wait for). Disarmed outputs (mode without bit 128)
are all zero: throttle 0, servos centred.
"""
from __future__ import annotations

import collections
import logging
import math
import random
import select
import socket
import time
from dataclasses import dataclass, field

from mavlink_bridge import dialect
from mavlink_bridge.transport import bind_or_explain
from sitl.heli_servos import (
    HeliActuators,
    Px4HeliLayout,
    RotorParams,
    VehicleParams,
    decode_px4,
)
from sitl.sensors import (
    GeoOrigin,
    GroundedPlant,
    MagneticField,
    body_from_ned,
    isa_pressure_pa,
    isa_temperature_c,
    ned_to_geodetic,
)

log = logging.getLogger("helivs.sitl.px4")
mav = dialect.load()

PX4_PORT = 4560
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000
FIELDS_UPDATED = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO
ARMED_FLAG = 128


@dataclass(frozen=True)
class Px4SimConfig:
    """Sensor rates and models of the PX4 simulator.

    step_s : physics step = HIL_SENSOR period, s (250 Hz like PX4's Gazebo models)
    gps_rate_hz : HIL_GPS rate, Hz
    eph_cm, epv_cm : reported GPS accuracies, cm
    origin, mag : sensors.GeoOrigin, sensors.MagneticField
    accel_noise_mps2, gyro_noise_rps, mag_noise_gauss, baro_noise_hpa : standard deviations of
        white noise added to HIL_SENSOR (0 = exact values). PX4 marks a sensor whose value never
        changes STALE and its EKF then never aligns on the ground; the runner turns on 0.01 m/s^2,
        0.001 rad/s, 0.0005 G, 0.002 hPa (docs/sitl.md)
    noise_seed : seed of the noise generator (runs are reproducible)
    """

    step_s: float = 0.004
    gps_rate_hz: float = 10.0
    eph_cm: int = 30
    epv_cm: int = 40
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    mag: MagneticField = field(default_factory=MagneticField)
    accel_noise_mps2: float = 0.0
    gyro_noise_rps: float = 0.0
    mag_noise_gauss: float = 0.0
    baro_noise_hpa: float = 0.0
    noise_seed: int = 0

    @classmethod
    def for_px4(cls) -> "Px4SimConfig":
        """The configuration a real PX4 needs: small seeded sensor noise (see above)."""
        return cls(accel_noise_mps2=0.01, gyro_noise_rps=0.001, mag_noise_gauss=0.0005, baro_noise_hpa=0.002)


class Px4HilModel:
    """FMU + sensor models + actuator map, no sockets (see Px4SimulatorServer).

    Parameters
    ----------
    plant_params : dict
    cfg : Px4SimConfig
    layout : heli_servos.Px4HeliLayout
    rotor : heli_servos.RotorParams
    start : "ground" or "air"
    """

    def __init__(self, plant_params: dict, cfg: Px4SimConfig = Px4SimConfig(),
                 layout: Px4HeliLayout = Px4HeliLayout(), rotor: RotorParams = RotorParams(),
                 start: str = "ground", fmu_path=None):
        self.cfg, self.layout, self.rotor = cfg, layout, rotor
        self.body = GroundedPlant(plant_params, start=start, fmu_path=fmu_path)
        self.vehicle = VehicleParams.from_params(self.body.params)
        self.actuators = HeliActuators(self.vehicle, rotor, rotor_speed=0.0 if start == "ground" else 1.0)
        self.controls = [0.0] * 16
        self.armed = False
        self.step_count = 0
        self.stats: collections.Counter[str] = collections.Counter()
        self._rng = random.Random(cfg.noise_seed)

    def _noisy(self, values, sigma: float) -> list[float]:
        if sigma <= 0.0:
            return [float(v) for v in values]
        return [float(v) + self._rng.gauss(0.0, sigma) for v in values]

    @property
    def time_usec(self) -> int:
        return int(round(self.body.t * 1e6))

    def close(self) -> None:
        self.body.close()

    # --- sensors -------------------------------------------------------------------------
    def hil_sensor(self):
        """HIL_SENSOR for the current state (module docstring)."""
        b, c = self.body, self.cfg
        acc, gyro = self._noisy(b.accel_body(), c.accel_noise_mps2), self._noisy(b.gyro(), c.gyro_noise_rps)
        m = self._noisy(body_from_ned(b.quaternion(), (c.mag.north, c.mag.east, c.mag.down)), c.mag_noise_gauss)
        alt = c.origin.alt_m - b.position()[2]
        p_hpa = self._noisy((isa_pressure_pa(alt) / 100.0,), c.baro_noise_hpa)[0]
        return mav.MAVLink_hil_sensor_message(
            self.time_usec, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], m[0], m[1], m[2],
            p_hpa, 0.0, alt, isa_temperature_c(alt), FIELDS_UPDATED, 0)

    def hil_gps(self):
        """HIL_GPS for the current state."""
        b, c = self.body, self.cfg
        x, y, z = b.position()
        vn, ve, vd = b.velocity()
        lat, lon, alt = ned_to_geodetic(c.origin, x, y, z)
        ground = math.hypot(vn, ve)
        cog = 65535 if ground < 0.1 else int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) % 36000
        return mav.MAVLink_hil_gps_message(
            self.time_usec, 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            c.eph_cm, c.epv_cm, int(round(ground * 100)), int(round(vn * 100)), int(round(ve * 100)),
            int(round(vd * 100)), cog, 10, 0, 0)

    def hil_state_quaternion(self):
        """HIL_STATE_QUATERNION (ground truth) for the current state."""
        b, c = self.body, self.cfg
        x, y, z = b.position()
        vn, ve, vd = b.velocity()
        lat, lon, alt = ned_to_geodetic(c.origin, x, y, z)
        acc = b.accel_body()
        mg = [int(round(a / self.body.g * 1000)) for a in acc]
        sp = int(round(math.sqrt(vn * vn + ve * ve + vd * vd) * 100))
        return mav.MAVLink_hil_state_quaternion_message(
            self.time_usec, list(b.quaternion()), *b.gyro(), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)),
            sp, sp, *mg)

    def sensor_messages(self) -> list:
        """What to send for the current step: HIL_SENSOR, plus HIL_GPS at gps_rate_hz."""
        msgs = [self.hil_sensor()]
        every = max(1, round(1.0 / (self.cfg.gps_rate_hz * self.cfg.step_s)))
        if self.step_count % every == 0:
            msgs.append(self.hil_gps())
        return msgs

    # --- actuators and stepping -----------------------------------------------------------
    def apply_actuators(self, msg) -> None:
        """Take a HIL_ACTUATOR_CONTROLS: outputs held until the next one (zero when disarmed)."""
        self.armed = bool(msg.mode & ARMED_FLAG)
        controls = [float(v) for v in msg.controls]
        if not all(math.isfinite(v) for v in controls):
            controls = [0.0 if not math.isfinite(v) else v for v in controls]
            self.stats["non_finite_controls"] += 1
        self.controls = controls if self.armed else [0.0] * 16
        self.stats["actuator_messages"] += 1

    def step(self, dt: float | None = None) -> dict:
        """Advance the FMU by dt (default cfg.step_s) with the held actuator outputs."""
        dt = self.cfg.step_s if dt is None else dt
        b = self.body
        cmd = decode_px4(self.controls, self.layout, self.rotor)
        u, tau = self.actuators.step(cmd, dt, b.gyro(), b.velocity_body())
        self.step_count += 1
        return b.step(u, tau, dt)


class Px4Stalled(ConnectionError):
    """PX4 stopped answering the simulator's sensor steps (lockstep)."""


class Px4SimulatorServer:
    """TCP server PX4 SITL connects to (port 4560 + instance); lockstep on HIL_SENSOR time.

    ``accept(timeout)`` waits for PX4; ``run_step()`` does one lockstep step (send sensors,
    wait for the answer, step); ``on_message`` is called with every other message PX4 sends.
    """

    def __init__(self, model: Px4HilModel, host: str = "127.0.0.1", port: int = PX4_PORT,
                 answer_timeout_s: float = 0.2, stall_s: float = 5.0):
        self.model = model
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        bind_or_explain(self.listener, host, port, "TCP", "PX4's simulator link", "is another simulator running?")
        self.listener.listen(1)
        self.conn: socket.socket | None = None
        self.parser = mav.MAVLink(None, 1, 51)     # sim ids: system 1, component 51 (like Gazebo)
        self.parser.robust_parsing = True
        self.answer_timeout_s = answer_timeout_s
        #: wall seconds of consecutive unanswered steps after which PX4 is declared stalled
        self.stall_s = stall_s
        self._unanswered_since: float | None = None
        #: pace: simulation seconds per wall second (None = as fast as PX4 answers)
        self.speed: float | None = None
        self._pace0: tuple[float, float] | None = None     # (wall, sim) of the pacing origin
        self.lockstep = False
        self.on_message = None
        self.heartbeats = 0
        self.timeouts = 0
        self.wall0: float | None = None

    @property
    def address(self):
        return self.listener.getsockname()

    def accept(self, timeout: float) -> bool:
        if not select.select([self.listener], [], [], timeout)[0]:
            return False
        self.conn, _ = self.listener.accept()
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.wall0 = time.monotonic()
        return True

    def send(self, *msgs) -> None:
        data = b"".join(m.pack(self.parser) for m in msgs)
        self.conn.sendall(data)

    def _receive(self, timeout: float) -> bool:
        """Read what arrives within timeout; True if a HIL_ACTUATOR_CONTROLS was among it."""
        got = False
        if not select.select([self.conn], [], [], max(timeout, 0.0))[0]:
            return False
        data = self.conn.recv(65536)
        if not data:
            raise ConnectionError("PX4 closed the simulator connection")
        for m in self.parser.parse_buffer(data) or ():
            mid = m.get_msgId()
            if mid == mav.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                self.model.apply_actuators(m)
                self.lockstep = True
                got = True
            elif mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
                self.heartbeats += 1
            elif self.on_message is not None:
                self.on_message(m)
        return got

    def run_step(self) -> None:
        """Send the sensors of t_k, wait for PX4's answer (lockstep) or pace (boot), step to t_k+1."""
        m = self.model
        if m.step_count == 0:
            self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        self.send(*m.sensor_messages())
        if self.lockstep:
            deadline = time.monotonic() + self.answer_timeout_s
            answered = False
            while not (answered := self._receive(deadline - time.monotonic())):
                if time.monotonic() >= deadline:
                    break
            if answered:
                self._unanswered_since = None
            else:
                self.timeouts += 1
                now = time.monotonic()
                self._unanswered_since = self._unanswered_since or now
                log.warning("no HIL_ACTUATOR_CONTROLS within %.1f s at t = %.3f s", self.answer_timeout_s, m.body.t)
                if now - self._unanswered_since > self.stall_s:
                    raise Px4Stalled(f"PX4 stopped answering the simulator at t = {m.body.t:.3f} s "
                                     f"(no HIL_ACTUATOR_CONTROLS for {now - self._unanswered_since:.1f} s)")
            self._pace()
        else:
            target = self.wall0 + m.body.t + m.cfg.step_s
            while (left := target - time.monotonic()) > 0:
                self._receive(left)
            self._receive(0.0)
        m.step()

    def _pace(self) -> None:
        """With ``speed``: hold the simulation at most ``speed`` x the wall clock."""
        if not self.speed:
            return
        t = self.model.body.t
        if self._pace0 is None:
            self._pace0 = (time.monotonic(), t)
        target = self._pace0[0] + (t - self._pace0[1]) / self.speed
        while (left := target - time.monotonic()) > 0:
            self._receive(left)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.listener.close()
