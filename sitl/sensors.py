"""The FMU as a vehicle on a ground, and the sensor models a SITL autopilot needs.

:class:`GroundedPlant` wraps :class:`fmu_plant.Plant` (which has no ground) with ground contact:

- The ground is the plane z = ``ground_z`` (NED, so z > ground_z is below it; default 0).
- A ground start puts the vehicle at (x0, y0, ground_z), level (roll = pitch = 0), yaw psi0, at
  rest, whatever the scenario's z0, velocities, attitude and rates are.
- While on the ground the FMU is *not stepped*: the vehicle is held level at rest (skids on the
  ground; tail and cyclic moments do not turn it), time still advances, and the sensors read
  accel_body = (0, 0, -g) (the specific force of a body at rest: the ground carries the weight
  minus the thrust), gyro = 0, velocity = 0.
- Lift-off when the main-rotor thrust u exceeds the weight m g (thrust is vertical, the vehicle
  is level); from then the FMU integrates from the ground pose.
- Touchdown when a step ends below the ground: the FMU is reset (fmi2Reset with x0, y0 = the
  touchdown point, z0 = ground_z, yaw kept, level, at rest) and the vehicle is on the ground
  again. The touchdown speed and tilt are recorded (``touchdowns``); more than
  ``HARD_LANDING_MPS`` or ``HARD_LANDING_TILT_RAD`` counts as a hard landing.

Sensor models (documented constants; noise-free):

- Gravity: the FMU's own g (specific force = R^T (dv/dt - g e3); at rest (0, 0, -g)).
- Magnetic field: a constant NED vector (:class:`MagneticField`, gauss, WMM-like for the
  location; default PX4 SITL's default home, Zurich 47.398 N 8.546 E: 21.4 uT north, 0.9 uT
  east, 43.0 uT down) rotated into the body frame: mag_body = R^T B_ned.
- Barometer: ISA troposphere, p = 101325 (1 - 2.25577e-5 h)^5.25588 Pa, T = 15 - 0.0065 h degC,
  with h = origin altitude - z (m above mean sea level).
- GNSS: flat earth around the origin (lat0, lon0, alt0): lat = lat0 + x / R, lon = lon0 +
  y / (R cos lat0), R = 6378137 m; NED velocity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fmu_plant import PARAMETER_DEFAULTS, Plant, ensure_fmu

EARTH_RADIUS_M = 6378137.0
HARD_LANDING_MPS = 3.0
HARD_LANDING_TILT_RAD = math.radians(30.0)


@dataclass(frozen=True)
class MagneticField:
    """Earth field in NED, gauss (default: Zurich, WMM-like, |B| = 48 uT, inclination 63.5 deg)."""

    north: float = 0.214
    east: float = 0.009
    down: float = 0.430


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the NED origin (on the ground): deg, deg, m above MSL."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


def isa_pressure_pa(alt_m: float) -> float:
    """ISA static pressure at altitude alt_m [m MSL], Pa (troposphere)."""
    return 101325.0 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def isa_temperature_c(alt_m: float) -> float:
    """ISA temperature at alt_m [m MSL], degC."""
    return 15.0 - 0.0065 * alt_m


def pressure_altitude_m(p_pa: float) -> float:
    """Inverse of :func:`isa_pressure_pa`."""
    return (1.0 - (p_pa / 101325.0) ** (1.0 / 5.25588)) / 2.25577e-5


def ned_to_geodetic(origin: GeoOrigin, x: float, y: float, z: float) -> tuple[float, float, float]:
    """NED position [m] -> (lat deg, lon deg, alt m MSL), flat earth around ``origin``."""
    lat = origin.lat_deg + math.degrees(x / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return lat, lon, origin.alt_m - z


def body_from_ned(q: tuple[float, float, float, float], v: tuple[float, float, float]) -> tuple[float, float, float]:
    """R^T v for the body->NED quaternion q = (w, x, y, z): an NED vector in body axes."""
    w, x, y, z = q
    r00 = 1 - 2 * (y * y + z * z); r01 = 2 * (x * y - w * z); r02 = 2 * (x * z + w * y)
    r10 = 2 * (x * y + w * z); r11 = 1 - 2 * (x * x + z * z); r12 = 2 * (y * z - w * x)
    r20 = 2 * (x * z - w * y); r21 = 2 * (y * z + w * x); r22 = 1 - 2 * (x * x + y * y)
    a, b, c = v
    return (r00 * a + r10 * b + r20 * c, r01 * a + r11 * b + r21 * c, r02 * a + r12 * b + r22 * c)


def quaternion_from_yaw(psi: float) -> tuple[float, float, float, float]:
    return (math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2))


@dataclass
class Touchdown:
    t: float
    speed_mps: float
    tilt_rad: float

    @property
    def hard(self) -> bool:
        return self.speed_mps > HARD_LANDING_MPS or self.tilt_rad > HARD_LANDING_TILT_RAD


class GroundedPlant:
    """The helicopter FMU with ground contact (module docstring).

    Parameters
    ----------
    params : dict
        FMU parameters (scenario.plant_params).
    start : {"ground", "air"}
        "ground": at (x0, y0, ground_z), level, yaw psi0, at rest; "air": the FMU's own initial
        state (which must be above the ground).
    ground_z : float
        NED z of the ground, m.
    fmu_path : path or None
        Default: fmu_plant.ensure_fmu().
    """

    def __init__(self, params: dict, start: str = "ground", ground_z: float = 0.0, fmu_path=None):
        p = {**PARAMETER_DEFAULTS, **{k: float(v) for k, v in params.items()}}
        if start == "ground":
            p.update(z0=ground_z, vx0=0.0, vy0=0.0, vz0=0.0, phi0=0.0, theta0=0.0, p0=0.0, q0=0.0, r0=0.0)
        elif start != "air":
            raise ValueError(f"start must be 'ground' or 'air', not {start!r}")
        elif p["z0"] > ground_z:
            raise ValueError(f"air start below the ground: z0 = {p['z0']} > ground_z = {ground_z}")
        self.params = p
        self.m, self.g = p["m"], p["g"]
        self.ground_z = float(ground_z)
        self.plant = Plant(fmu_path or ensure_fmu(), p)
        self.on_ground = start == "ground"
        self.t = 0.0
        self.touchdowns: list[Touchdown] = []
        self.liftoffs = 0
        self.y = self._read()

    def close(self) -> None:
        self.plant.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _read(self) -> dict:
        y = self.plant.outputs()
        if self.on_ground:
            y.update(vx=0.0, vy=0.0, vz=0.0, p=0.0, q=0.0, r=0.0, acc_x=0.0, acc_y=0.0, acc_z=-self.g)
        return y

    def _reset_to_ground(self, x: float, y: float, psi: float) -> None:
        pl = self.plant
        pl.params.update(x0=x, y0=y, z0=self.ground_z, vx0=0.0, vy0=0.0, vz0=0.0, phi0=0.0,
                         theta0=0.0, psi0=psi, p0=0.0, q0=0.0, r0=0.0)
        pl.reset()

    def step(self, u: float, tau, dt: float) -> dict:
        """Apply thrust u [N] and tau [N] over dt [s]; returns the outputs at the new time."""
        if self.on_ground:
            if u > self.m * self.g:
                self.on_ground = False
                self.liftoffs += 1
            else:
                self.t += dt
                self.y = self._read()
                return self.y
        pl = self.plant
        pl.set_inputs(u, tau[0], tau[1], tau[2])
        pl.do_step(dt)
        self.t += dt
        y = pl.outputs()
        if y["z"] > self.ground_z:
            tilt = math.acos(max(-1.0, min(1.0, math.cos(y["phi"]) * math.cos(y["theta"]))))
            self.touchdowns.append(Touchdown(self.t, math.sqrt(y["vx"] ** 2 + y["vy"] ** 2 + y["vz"] ** 2), tilt))
            self.on_ground = True
            self._reset_to_ground(y["x"], y["y"], y["psi"])
        self.y = self._read()
        return self.y

    # --- views of the state ------------------------------------------------------------------
    def quaternion(self) -> tuple[float, float, float, float]:
        y = self.y
        return (y["qw"], y["qx"], y["qy"], y["qz"])

    def gyro(self) -> tuple[float, float, float]:
        y = self.y
        return (y["p"], y["q"], y["r"])

    def accel_body(self) -> tuple[float, float, float]:
        """Specific force in body axes, m/s^2 ((0, 0, -g) at rest or in a level hover)."""
        y = self.y
        return (y["acc_x"], y["acc_y"], y["acc_z"])

    def position(self) -> tuple[float, float, float]:
        y = self.y
        return (y["x"], y["y"], y["z"])

    def velocity(self) -> tuple[float, float, float]:
        y = self.y
        return (y["vx"], y["vy"], y["vz"])

    def velocity_body(self) -> tuple[float, float, float]:
        return body_from_ned(self.quaternion(), self.velocity())
