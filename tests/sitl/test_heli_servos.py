"""The servo -> (u, tau) map against ArduPilot's own mixer and SIM_Helicopter's formulas."""
from __future__ import annotations

import math

import pytest

from fmu_plant import PARAMETER_DEFAULTS
from sitl.heli_servos import (
    ArduPilotCollective,
    HeliActuators,
    HeliCommand,
    Px4HeliLayout,
    RotorParams,
    VehicleParams,
    collective_for_thrust,
    decode_ardupilot,
    decode_px4,
    px4_thrust_command,
    thrust_for_collective,
)

VEH = VehicleParams.from_params(PARAMETER_DEFAULTS)
RP = RotorParams()
COL = ArduPilotCollective()


def ardupilot_h3_120(roll_out, pitch_out, coll, yaw_out=0.0, rsc_pwm=1660):
    """AP_MotorsHeli_Single::move_actuators for H3_120 (servos at -60, 60, 180 deg), SERVOn 1000..2000."""
    pos = (-60.0, 60.0, 180.0)
    scaled = coll * (COL.col_max_pwm - COL.col_min_pwm) * 1e-3 + (COL.col_min_pwm - 1000) * 1e-3
    pwm = []
    for a in pos:
        rf, pf = math.cos(math.radians(a + 90)), math.cos(math.radians(a))
        out = (rf * roll_out + pf * pitch_out) * 0.45 + scaled
        pwm.append(1000 + 1000 * out)
    return pwm + [1500 + 500 * yaw_out, 1500, 1500, 1500, rsc_pwm] + [1500] * 8


def test_decode_recovers_ardupilot_mixer_inputs():
    for roll, pitch, c, yaw in ((0, 0, 0.5, 0), (0.3, 0, 0.5, 0.2), (0, -0.4, 0.2, -0.5), (0.2, 0.2, 0.9, 1)):
        cmd = decode_ardupilot(ardupilot_h3_120(roll, pitch, c, yaw))
        assert cmd.coll_deg == pytest.approx(-2.0 + 14.0 * c, abs=1e-9)     # 1460..1740 us = -2..12 deg
        assert cmd.ctrl_x == pytest.approx(roll / RP.cyclic_scalar, rel=2e-3, abs=1e-9)
        assert cmd.ctrl_y == pytest.approx(pitch / RP.cyclic_scalar, rel=2e-3, abs=1e-9)
        assert cmd.yaw_cmd == pytest.approx(yaw) and cmd.rsc == pytest.approx(0.66)


def test_newton_to_collective_map_and_hover_at_half():
    mg = VEH.m * VEH.g
    assert collective_for_thrust(mg, VEH) == pytest.approx(0.5)
    for u in (0.0, 10.0, mg, 80.0, 100.0):
        c = collective_for_thrust(u, VEH)
        assert thrust_for_collective(c, VEH) == pytest.approx(u)
    assert collective_for_thrust(1e4, VEH) == 1.0 and collective_for_thrust(-1e4, VEH) == 0.0
    # through the real chain: mixer at collective c -> servos -> actuator model at speed
    act = HeliActuators(VEH, RP, rotor_speed=1.0)
    for c in (0.3, 0.5, 0.8):
        u, _ = act.step(decode_ardupilot(ardupilot_h3_120(0, 0, c)), 0.1, (0, 0, 0), (0, 0, 0))
    assert u == pytest.approx(thrust_for_collective(0.8, VEH))


def test_servo_delay_rotor_runup_and_thrust_scaling():
    act = HeliActuators(VEH, RP)
    hover = decode_ardupilot(ardupilot_h3_120(0, 0, 0.5))
    dt = 1 / 1200
    for _ in range(1200):          # 1 s of run-up: n = 1/8
        u, _ = act.step(hover, dt, (0, 0, 0), (0, 0, 0))
    assert act.n == pytest.approx(1 / RP.runup_time_s, rel=1e-6)
    assert u == pytest.approx(act.n * VEH.m * VEH.g, rel=1e-6)   # thrust proportional to rotor speed
    act = HeliActuators(VEH, RP, rotor_speed=1.0)
    low = decode_ardupilot(ardupilot_h3_120(0, 0, 0.0))
    us = [act.step(low if k < 10 else hover, dt, (0, 0, 0), (0, 0, 0))[0] for k in range(200)]
    k_change = next(k for k, u in enumerate(us) if u > us[0] + 1e-9)
    assert k_change * dt == pytest.approx(10 * dt + RP.servo_delay_s, abs=1.5 * dt)


def test_flapping_steady_state_and_moments():
    act = HeliActuators(VEH, RP, rotor_speed=1.0)
    cmd = HeliCommand(5.0, 0.01, -0.02, 0.0, 1.0)
    for _ in range(3000):
        u, tau = act.step(cmd, 1 / 1200, (0, 0, 0), (0, 0, 0))
    # steady state of SIM_Helicopter's update_rotor_dynamics at zero rates
    det = 1 - RP.Lfa1s * RP.Mfb1s
    b1s = ((RP.Lflt * cmd.ctrl_x + RP.Lflg * cmd.ctrl_y) + RP.Lfa1s * (RP.Mflt * cmd.ctrl_x + RP.Mflg * cmd.ctrl_y)) / det
    a1s = (RP.Mflt * cmd.ctrl_x + RP.Mflg * cmd.ctrl_y) + RP.Mfb1s * b1s
    assert act.b1s == pytest.approx(b1s, rel=1e-6) and act.a1s == pytest.approx(a1s, rel=1e-6)
    assert tau[0] == pytest.approx(VEH.Ixx * RP.Lb1s * b1s / VEH.l1, rel=1e-6)
    assert tau[1] == pytest.approx(VEH.Iyy * RP.Ma1s * a1s / VEH.l1, rel=1e-6)
    # rotor damping: a steady roll rate tilts the rotor against it
    act2 = HeliActuators(VEH, RP, rotor_speed=1.0)
    for _ in range(3000):
        act2.step(HeliCommand(5.0, 0, 0, 0, 1.0), 1 / 1200, (0.5, 0, 0), (0, 0, 0))
    assert act2.tau[0] < 0


def test_tail_cancels_the_fmu_reaction_torque():
    p = PARAMETER_DEFAULTS
    u = VEH.m * VEH.g
    yaw = (p["c1"] * u + p["c2"]) / (VEH.Izz * RP.tail_accel_per_cmd)
    act = HeliActuators(VEH, RP, rotor_speed=1.0)
    _, tau = act.step(HeliCommand(5.0, 0, 0, yaw, 1.0), 0.1, (0, 0, 0), (0, 0, 0))
    assert VEH.l2 * tau[2] == pytest.approx(p["c1"] * u + p["c2"])     # P_33 T_T = c1 u + c2


def px4_mix(collective, roll, pitch, layout=Px4HeliLayout()):
    """PX4 ActuatorEffectivenessHelicopter swash mixing."""
    return [collective + pitch * math.cos(math.radians(a)) * L - roll * math.sin(math.radians(a)) * L
            for a, L in zip(layout.swash_angles_deg, layout.swash_arms)]


def test_px4_decode_inverts_its_swashplate_mixer():
    for coll, roll, pitch in ((0.25, 0.0, 0.0), (0.1, 0.3, -0.2), (-0.2, -0.5, 0.4)):
        controls = [0.9, 0.1] + px4_mix(coll, roll, pitch) + [0.0] * 11
        cmd = decode_px4(controls)
        assert cmd.coll_deg == pytest.approx(20.0 * coll)
        assert cmd.ctrl_x == pytest.approx(roll / RP.cyclic_scalar)
        assert cmd.ctrl_y == pytest.approx(pitch / RP.cyclic_scalar)
        assert cmd.rsc == pytest.approx(0.9) and cmd.yaw_cmd == pytest.approx(0.1)
    # hover thrust command 0.5 -> collective 0.25 -> 5 deg -> m g
    assert px4_thrust_command(VEH.m * VEH.g, VEH) == pytest.approx(0.5)
