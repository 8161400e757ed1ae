"""Link budget of a run: bytes per message x rate, against a serial line's capacity.

The frame sizes are measured, not assumed: each message of the protocol (docs/mavlink.md) is
encoded by pymavlink with representative values (MAVLink 2 drops trailing zero bytes of a
payload, so a size can depend on the content; the values used are those of a flying run:
non-zero everywhere that matters) and, with signing, with the 13-byte signature.

A serial line at B bit/s carries B / 10 bytes/s (8N1: start bit, 8 data bits, stop bit).
Rates are per second of simulation time; the serial model of ``helivs hil`` runs in
simulation time too (see hil.impair), so the speed factor does not change the budget.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.types import Command
from mavlink_bridge import codec

mav = codec.mav
#: utilisation above which ``helivs hil`` warns (queueing delay grows quickly near 100 %)
WARN_UTILISATION = 0.8
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
                  1500000, 2000000, 3000000)


@dataclass(frozen=True)
class BudgetRow:
    """One message stream: name, direction ("down" plant -> controller, "up" controller ->
    plant), frame size [bytes], rate [Hz of simulation time]."""

    message: str
    direction: str
    frame_bytes: int
    rate_hz: float

    @property
    def bytes_s(self) -> float:
        return self.frame_bytes * self.rate_hz


def _frame_size(msg, signed: bool) -> int:
    m = mav.MAVLink(None, 1, 1)
    if signed:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = bytes(32), True, 1
    return len(msg.pack(m))


def _messages(controller_mode: str) -> dict:
    out = {"phi": 0.01, "theta": -0.02, "psi": 0.03, "p": 0.01, "q": 0.02, "r": -0.01, "x": 5.2,
           "y": -50.3, "z": -54.8, "vx": 0.1, "vy": -0.1, "vz": 0.01, "img_u": 390.5,
           "img_v": 270.25, "visible": 1.0}
    att, pos, feat = codec.state_messages(out, 1.234)
    cmd = Command(44.1, np.array([0.1, -0.2, 0.6]), np.array([0.01, 0.02, -0.01]))
    sp = codec.setpoint_message(cmd, 1_234_000, controller_mode, codec.SetpointLimits(), (1, 1))
    diag = codec.diagnostics_message({"theta_hat_norm": 1.3e5, "e_norm": 3.2, "e1": (1.0, -2.0)}, 1_234_000)
    return {"vehicle HEARTBEAT": codec.heartbeat("vehicle"), "ATTITUDE": att, "LOCAL_POSITION_NED": pos,
            "IMAGE_FEATURES": feat, "controller HEARTBEAT": codec.heartbeat("controller"),
            sp.get_type(): sp, "IBVS_DIAGNOSTICS": diag}


def link_budget(period_s: float, controller_mode: str = "torque", signed: bool = False,
                diagnostics: bool = True) -> list[BudgetRow]:
    """The scenario's message streams (control period ``period_s`` [s]) with their sizes."""
    msgs = _messages(controller_mode)
    f = 1.0 / period_s
    spec = [("vehicle HEARTBEAT", "down", 1.0), ("ATTITUDE", "down", f), ("LOCAL_POSITION_NED", "down", f),
            ("IMAGE_FEATURES", "down", f), ("controller HEARTBEAT", "up", 1.0)]
    sp_name = next(k for k in msgs if k in ("THRUST_TORQUE_SETPOINT", "SET_ATTITUDE_TARGET"))
    spec.append((sp_name, "up", f))
    if diagnostics:
        spec.append(("IBVS_DIAGNOSTICS", "up", f))
    return [BudgetRow(name, d, _frame_size(msgs[name], signed), rate) for name, d, rate in spec]


def totals(rows: list[BudgetRow]) -> dict[str, float]:
    """Bytes per second (simulation time) of each direction."""
    return {d: sum(r.bytes_s for r in rows if r.direction == d) for d in ("down", "up")}


def check(rows: list[BudgetRow], capacity_bytes_s: float | None) -> dict:
    """Utilisation of each direction on a line of ``capacity_bytes_s`` (None: no limit).

    Returns
    -------
    dict
        ``bytes_s`` per direction, ``capacity_bytes_s``, ``utilisation`` per direction (None without
        a limit), ``fits`` (every direction <= 100 %), ``warn`` (some direction > WARN_UTILISATION),
        ``min_baud`` (smallest standard baud rate at which every direction stays at or below
        WARN_UTILISATION).
    """
    tot = totals(rows)
    need = max(tot.values()) * 10.0 / WARN_UTILISATION
    min_baud = next((b for b in STANDARD_BAUDS if b >= need), None)
    if capacity_bytes_s is None:
        return {"bytes_s": tot, "capacity_bytes_s": None, "utilisation": None, "fits": True,
                "warn": False, "min_baud": min_baud}
    util = {d: v / capacity_bytes_s for d, v in tot.items()}
    return {"bytes_s": tot, "capacity_bytes_s": capacity_bytes_s, "utilisation": util,
            "fits": all(u <= 1.0 for u in util.values()),
            "warn": any(u > WARN_UTILISATION for u in util.values()), "min_baud": min_baud}


def table(rows: list[BudgetRow], capacity_bytes_s: float | None, title: str = "") -> str:
    """The budget as a plain-text table (what ``helivs hil`` prints)."""
    res = check(rows, capacity_bytes_s)
    lines = [title] if title else []
    lines.append(f"{'message':<24}{'dir':<6}{'bytes':>7}{'rate Hz':>10}{'bytes/s':>11}")
    for r in rows:
        lines.append(f"{r.message:<24}{r.direction:<6}{r.frame_bytes:>7}{r.rate_hz:>10.1f}{r.bytes_s:>11.0f}")
    for d in ("down", "up"):
        u = "" if res["utilisation"] is None else f"   {100 * res['utilisation'][d]:5.1f} % of the line"
        lines.append(f"{'total ' + d:<30}{'':>17}{res['bytes_s'][d]:>11.0f}{u}")
    if capacity_bytes_s is not None:
        lines.append(f"line capacity: {capacity_bytes_s:.0f} bytes/s ({capacity_bytes_s * 10:.0f} bit/s, 8N1)")
    return "\n".join(lines)


def verdict_text(res: dict, baud: int | None) -> str | None:
    """A one-line warning / refusal text, or None when the rates fit comfortably."""
    if res["utilisation"] is None:
        return None
    worst = max(res["utilisation"], key=res["utilisation"].get)
    u = res["utilisation"][worst]
    hint = (f"; at least {res['min_baud']} baud keeps every direction under "
            f"{100 * WARN_UTILISATION:.0f} %" if res["min_baud"] else "")
    line = f"{baud} baud" if baud else f"{res['capacity_bytes_s']:.0f} bytes/s"
    if not res["fits"]:
        return (f"the message rates do not fit the link: direction '{worst}' needs "
                f"{res['bytes_s'][worst]:.0f} bytes/s, {100 * u:.0f} % of {line}{hint} (or lower the "
                f"control rate)")
    if res["warn"]:
        return (f"the link is {100 * u:.0f} % loaded ('{worst}' at {line}): queueing adds latency and "
                f"any burst overflows{hint}")
    return None

