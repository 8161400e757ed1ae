"""A HIL rehearsal's options (``HilConfig``, ``Fault``) and its link budget."""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

from hil import budget
from hil.impair import ImpairSpec, SpecError, parse_time

_FAULT = re.compile(r"^(kill|restart)@([^:]+)(?::(.+))?$")


class HilError(ValueError):
    """A rehearsal that must not start (bad option, link budget exceeded)."""


@dataclass(frozen=True)
class Fault:
    """``kill@T``: the controller process gets SIGKILL at simulation time T [s];
    ``restart@T:D``: killed at T and a new controller process started D s (simulation) later."""

    kind: str
    t_s: float
    restart_after_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> "Fault":
        m = _FAULT.match(text.strip())
        if not m:
            raise HilError(f"--fault {text!r}: write kill@T or restart@T:D (seconds of simulation time)")
        kind, t, d = m.groups()
        try:
            t_s = parse_time(t, f"--fault {text} time")
            d_s = parse_time(d, f"--fault {text} delay") if d is not None else None
        except SpecError as exc:
            raise HilError(str(exc)) from None
        if kind == "restart" and d_s is None:
            raise HilError(f"--fault {text!r}: restart needs the delay, restart@T:D")
        if kind == "kill" and d_s is not None:
            raise HilError(f"--fault {text!r}: kill takes no delay (did you mean restart@{t}:{d}?)")
        return cls(kind, t_s, d_s)


@dataclass
class HilConfig:
    """A rehearsal's options (the command line of ``helivs hil``; times in simulation seconds).

    Attributes
    ----------
    link : "udp" or "serial"
    baud : int
        Serial bit rate (the line model: baud / 10 bytes/s each way).
    impair : ImpairSpec
    speed : float
        Speed factor K (1 = real time).
    faults : tuple of Fault
    controller_mode : "torque" or "rate"
    controller_factory : str
    signing_key : bytes or None
    setpoint_timeout_s : float
        Age of the held setpoint that fires the plant's failsafe.
    failsafe_hold_s : float
        Hover-hold phase of the failsafe (recovery possible), then descent (latched).
    failsafe_duration_s : float
        Failsafe flight after which the run ends.
    recover : bool
        Hand control back when the link returns during the hover-hold phase.
    resume_blend_s : float
    max_gap_s : float, "timeout" or None
        Controller clock clamp after an outage (mavlink_bridge.controller_node); "timeout" (the
        default) = ``setpoint_timeout_s``: a gap the plant's failsafe has covered is not
        integrated over, a shorter one (held setpoint applied all along) is; None = off.
    slip_after_s : float or None
        A plant step later than this moves its schedule instead of racing to catch up
        (mavlink_bridge.plant_node); None = catch up.
    silence_timeout_s : float
        The controller exits after this long without the vehicle (converted to wall time).
    allow_overload : bool
        Start even when the message rates exceed the link (default: refuse).
    delay_margin_s : float, "auto" or None
        Delay margin to compare the loop delay with; "auto": ``stability`` after the run.
    diagnostics : bool
        The controller sends IBVS_DIAGNOSTICS.
    convergence_window_s : float
        Windows of the convergence verdict (first vs last).
    fmu_path : path or None
        The plant FMU (FMI 2.0 or 3.0) the rehearsal drives and the delay margin is computed
        from; None = ``fmu_plant.ensure_fmu()``.
    mavlink_out : tuple of str
        Observer URLs (``--mavlink-out``): telemetry and GCS requests outside the control link
        (mavlink_bridge.observer); never on the impaired link.
    mavlink_out_rate_hz : float
        Their telemetry rate, Hz of wall clock.
    """

    link: str = "udp"
    baud: int = 921600
    impair: ImpairSpec = field(default_factory=ImpairSpec)
    speed: float = 1.0
    faults: tuple[Fault, ...] = ()
    controller_mode: str = "torque"
    controller_factory: str = "controller:make_controller"
    signing_key: bytes | None = None
    setpoint_timeout_s: float = 0.1
    failsafe_hold_s: float = 2.0
    failsafe_duration_s: float = 5.0
    recover: bool = True
    resume_blend_s: float = 0.2
    max_gap_s: float | str | None = "timeout"
    silence_timeout_s: float = 2.0
    allow_overload: bool = False
    delay_margin_s: float | str | None = "auto"
    diagnostics: bool = True
    convergence_window_s: float = 3.0
    grace_s: float = 5.0
    slip_after_s: float | None = 0.02
    fmu_path: str | None = None
    mavlink_out: tuple[str, ...] = ()
    mavlink_out_rate_hz: float = 10.0

    def problems(self, duration_s: float | None = None) -> list[str]:
        """Every option out of its range, one ``"--option: ..."`` line each (empty: all fine).

        ``duration_s`` (the scenario's) also bounds the fault times.
        """
        out = []

        def finite(x) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        if self.link not in ("udp", "serial"):
            out.append(f"--link {self.link!r}: udp or serial")
        if self.controller_mode not in ("torque", "rate"):
            out.append(f"--controller-mode {self.controller_mode!r}: torque or rate")
        if not (finite(self.speed) and 0.01 <= self.speed <= 100):
            out.append(f"--speed {self.speed}: must be between 0.01 and 100")
        if self.link == "serial" and not (isinstance(self.baud, int) and 300 <= self.baud <= 20_000_000):
            out.append(f"--baud {self.baud}: must be an integer from 300 to 20000000")
        for opt, value, low, strict in (("--setpoint-timeout", self.setpoint_timeout_s, 0.0, True),
                                        ("--failsafe-hold", self.failsafe_hold_s, 0.0, False),
                                        ("--failsafe-duration", self.failsafe_duration_s, 0.0, True),
                                        ("--resume-blend", self.resume_blend_s, 0.0, False),
                                        ("--silence-timeout", self.silence_timeout_s, 0.0, True)):
            if not (finite(value) and (value > low if strict else value >= low)):
                out.append(f"{opt} {value}: must be a finite number {'>' if strict else '>='} {low:g}")
        for opt, value in (("--max-gap", self.max_gap_s), ("--slip-after", self.slip_after_s)):
            if value not in (None, "timeout") and not (finite(value) and value >= 0):
                out.append(f"{opt} {value}: must be a finite number >= 0")
        if self.delay_margin_s not in (None, "auto") and not (finite(self.delay_margin_s)
                                                             and self.delay_margin_s > 0):
            out.append(f"--delay-margin {self.delay_margin_s}: must be > 0, auto or none")
        for f in self.faults:
            if not (finite(f.t_s) and f.t_s >= 0):
                out.append(f"--fault {f.kind}@{f.t_s}: the time must be >= 0")
            elif duration_s is not None and f.t_s >= duration_s:
                out.append(f"--fault {f.kind}@{f.t_s:g}: after the end of the run ({duration_s:g} s)")
            if f.restart_after_s is not None and not (finite(f.restart_after_s) and f.restart_after_s > 0):
                out.append(f"--fault {f.kind}@{f.t_s:g}:{f.restart_after_s}: the delay must be > 0")
        return out

    def check(self, duration_s: float | None = None) -> None:
        """Raise one HilError listing every problem of :meth:`problems`."""
        problems = self.problems(duration_s)
        if problems:
            raise HilError(problems[0] if len(problems) == 1
                           else f"{len(problems)} problems: " + "; ".join(problems))


# --- link budget -----------------------------------------------------------------------------

def link_capacity(cfg: HilConfig) -> float | None:
    """bytes/s of the narrowest direction: the serial line, or an impairment ``rate`` limit."""
    caps = []
    if cfg.link == "serial":
        caps.append(cfg.baud / 10.0)
    for d in (cfg.impair.down, cfg.impair.up):
        if d.rate_bytes_s:
            caps.append(d.rate_bytes_s)
    return min(caps) if caps else None


def budget_report(scenario, cfg: HilConfig) -> dict:
    """The link budget of ``scenario`` on ``cfg``'s link: rows, totals, utilisation, verdict."""
    rows = budget.link_budget(scenario.period_s, cfg.controller_mode, cfg.signing_key is not None,
                              cfg.diagnostics)
    cap = link_capacity(cfg)
    res = budget.check(rows, cap)
    title = (f"link budget: {scenario.name}, {1 / scenario.period_s:g} Hz control, "
             f"{'signed' if cfg.signing_key else 'unsigned'}, "
             + (f"serial {cfg.baud} baud" if cfg.link == "serial" else "UDP"))
    return {"rows": [dict(dataclasses.asdict(r), bytes_s=r.bytes_s) for r in rows], **res,
            "table": budget.table(rows, cap, title),
            "verdict": budget.verdict_text(res, cfg.baud if cfg.link == "serial" else None)}
