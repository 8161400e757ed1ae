"""SITL autopilots flying the helicopter FMU: ArduPilot's JSON physics backend, PX4's simulator
MAVLink API, the servo -> (u, tau) map and the ``helivs sitl`` runner. See docs/sitl.md."""
