"""``helivs sitl ardupilot|px4 --binary PATH [SCENARIO]``: fly the controller through a SITL autopilot.

ArduPilot (docs/sitl.md has the full sequence and the reasons):

1. Checks: the binary exists and is executable; UDP 9002 (JSON physics) and TCP 5760 (SITL's
   serial0) are free.
2. Starts the JSON physics server (ardupilot_json.py: the FMU, on the ground below the
   scenario's start point) and ``BINARY --model JSON:127.0.0.1 --speedup S --defaults FILE -I0
   --home LAT,LON,ALT,0 -w`` in DIR/sitl (log: DIR/sitl/arducopter.log). FILE is ArduPilot's
   copter-heli.parm values plus GUID_OPTIONS 8 (SET_ATTITUDE_TARGET thrust = collective) and
   ATC_HOVR_ROL_TRM 0 (the FMU has no tail-rotor side force); ``--defaults`` replaces it.
3. Connects to tcp:127.0.0.1:5760 as a ground station (router.py), asks for SYS_STATUS,
   ATTITUDE and LOCAL_POSITION_NED, sets the motor interlock low (MAV_CMD_DO_AUX_FUNCTION 218,
   function 32, switch low): SITL's RC8 starts high and arming is refused while it is high.
4. Waits until ready to arm: SYS_STATUS health has MAV_SYS_STATUS_PREARM_CHECK and the EKF
   publishes LOCAL_POSITION_NED (it uses GPS). ``--ready-timeout`` s of vehicle time, else
   "EKF not ready" with the autopilot's last STATUSTEXTs.
5. GUIDED while disarmed (after arming, mode changes wait for the rotor run-up), arms (refusal:
   the MAV_RESULT and the PreArm/Arm STATUSTEXTs), interlock high, MAV_CMD_NAV_TAKEOFF to the
   scenario's height (an air start falls before the rotor has run up: the vehicle starts on the
   ground and climbs); waits until the FMU is within 1 m of z0 and slower than 0.3 m/s for 2 s.
6. Engages: starts the controller process (rate mode, via the router), the camera node (the
   FMU's image features as IMAGE_FEATURES at ``--camera-rate``) and records the FMU truth for
   ``duration_s`` of vehicle time from then (t = 0 of the results = engagement).
7. Ends: POWEROFF heartbeat to the controller, stops the SITL process group.

Outputs in DIR (default runs/sitl-ardupilot-<scenario>): trajectory.csv (FMU truth; u, tau are
the FMU inputs the servo map produced), summary.json, figures, link.tlog (controller link),
autopilot.tlog (the ArduPilot link, both directions), controller.log, sitl/.

Exit status: 0 run completed, 1 run diverged / controller failed, 2 setup error (message).
"""
from __future__ import annotations

from pathlib import Path

from run_core.scenario import Scenario
from sitl.ardupilot_run import (
    COPTER_HELI_PARM,
    HELIVS_OVERRIDES,
    ArduPilotRun,
    write_param_file,
)
from sitl.flight import SitlError, check_tcp_port_free, log, resolve_binary
from sitl.px4_run import Px4Run

__all__ = ["ARDUPILOT_ENV", "PX4_ENV", "fly", "SitlError", "resolve_binary", "check_tcp_port_free",
           "write_param_file", "COPTER_HELI_PARM", "HELIVS_OVERRIDES"]

ARDUPILOT_ENV = "HELIVS_ARDUPILOT_SITL"
PX4_ENV = "HELIVS_PX4_SITL"


# --- one flight ----------------------------------------------------------------------------

def fly(autopilot: str, scenario: Scenario, out: Path, binary: Path, *, defaults: Path | None = None,
        ideal_ahrs: bool = False,
        rootfs: Path | None = None, autostart: int = 10016, **options) -> dict:
    """Fly ``scenario`` through the ``autopilot`` ("ardupilot" or "px4") SITL ``binary``.

    ``options`` are SitlRun's (camera_rate_hz, speedup, ready_timeout_s, climb_timeout_s,
    factory). Returns the summary written to ``out/summary.json``.
    """
    out.mkdir(parents=True, exist_ok=True)
    if autopilot == "ardupilot":
        runner = ArduPilotRun(scenario, out, binary, defaults=defaults, ideal_ahrs=ideal_ahrs, **options)
    else:
        runner = Px4Run(scenario, out, binary, rootfs=rootfs, autostart=autostart, **options)
    try:
        runner.setup()
        runner.prepare()
        return runner.fly()
    except BaseException as exc:
        if runner.summary is None:
            reason = ("interrupted" if isinstance(exc, KeyboardInterrupt) else
                      str(exc) if isinstance(exc, SitlError) else f"internal error: {exc!r}")
            try:
                runner.failure_summary(reason)
            except Exception as inner:  # noqa: BLE001 - the original error matters more
                log.error("summary.json not written: %r", inner)
        raise
    finally:
        runner.close()
