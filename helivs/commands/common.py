"""Pieces shared by the subcommands: the exit codes and the one error/signal handler
(:func:`run_command`), link options, the FMI version option, the progress line, logging, id
pairs."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from fmu_plant import ensure_fmu
from run_core.outdir import fresh_out_dir, prepare_out_dir
from mavlink_bridge.link import KEY_ENV, TLOG_BLOCK_S, Link, LinkConfig, load_key
from mavlink_bridge.observer import Observer
from mavlink_bridge.transport import open_transport

#: Exit statuses of every ``helivs`` command (README.md "Exit status" and ``helivs --help``).
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_BUG, EXIT_SIGINT, EXIT_PIPE, EXIT_SIGTERM = 0, 1, 2, 70, 130, 141, 143
EXIT_CODES_TEXT = """\
exit status (every command):
  0    done: the run completed (stability: stable and every cross-check agrees; campaign: every
       run recorded)
  1    done, but the outcome is bad: the run diverged or ended in the failsafe (stability:
       unstable or a cross-check disagrees; campaign: some run failed)
  2    refused, nothing run: a user error (bad scenario or campaign file or value, bad option,
       --connect URL, busy port, signing key, unusable --out, no C compiler, link budget), one line
       on stderr starting "helivs COMMAND: error:"
  3, 4 helivs controller only: the vehicle went silent (3), a non-finite command (4)
  70   internal error: a bug in helivs (the traceback is printed: please report it)
  130  interrupted (SIGINT, Ctrl-C) / 143 terminated (SIGTERM): children ended, summary.json (and
       hil_report.json) written with reason "interrupted"
  141  stdout closed early (e.g. `helivs campaign ... --dry-run | head`): output stopped quietly
"""


class UsageError(Exception):
    """A command-line combination a command refuses (exit 2, one line)."""


class Terminated(KeyboardInterrupt):
    """Raised by the SIGTERM handler of :func:`run_command`: a KeyboardInterrupt, so every
    ``finally`` and ``except KeyboardInterrupt`` that winds a run up (summary.json with reason
    "interrupted", children ended) runs for SIGTERM exactly as for Ctrl-C."""


#: The exception types that are the user's to fix (one line on stderr and exit 2, no traceback),
#: as (module, class name). Looked up among the modules this process has imported (an error of a
#: module never imported cannot have been raised), so the controller process, which imports
#: helivs.commands.controller alone, does not load stability or campaign to start.
USER_ERRORS: tuple[tuple[str, str], ...] = (
    ("helivs.commands.common", "UsageError"),
    ("run_core.scenario", "ScenarioError"),          # scenario file, value, schema
    ("run_core.outdir", "OutputDirError"),           # --out a file, under a file, unwritable, not empty
    ("campaign.spec", "CampaignError"),              # campaign file
    ("campaign.store", "StoreError"),                # campaign results folder
    ("campaign.runner", "MissingExtra"),             # dask not installed
    ("hil.config", "HilError"),                      # HIL options, link budget
    ("hil.impair", "SpecError"),                     # --impair
    ("sitl.runner", "SitlError"),                    # SITL binary, startup
    ("fmu_plant.build", "BuildError"),               # no C compiler, build failed
    ("fmu_plant.driver", "FMUError"),                # the plant refused the scenario's parameters
    ("stability.common", "StabilityError"),          # no equilibrium for the scenario
    ("mavlink_bridge.link", "SigningKeyError"),      # --signing-key-file / --signing-key-env
    ("mavlink_bridge.transport", "TransportError"),  # --connect URL, serial device
    ("mavlink_bridge.transport", "PortBusyError"),   # a port in use
)


def user_error_types() -> tuple[type[BaseException], ...]:
    """The classes of :data:`USER_ERRORS` among the imported modules."""
    return tuple(getattr(sys.modules[m], n) for m, n in USER_ERRORS if m in sys.modules
                 and hasattr(sys.modules[m], n))


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line."""
    text = "; ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    return text or type(exc).__name__


_terminating = False


def _on_sigterm(signum, frame):
    global _terminating
    if _terminating:          # a second SIGTERM while winding up: let the wind-up finish
        return
    _terminating = True
    raise Terminated()


#: delay before an interrupt swallowed by a finalizer is sent again, s (:func:`_unraisable`)
_RESEND_S = 0.002


def _unraisable(hook):
    """A ``sys.unraisablehook`` that does not let an interrupt be lost: a KeyboardInterrupt (Ctrl-C,
    or :class:`Terminated`) raised while a finalizer ran (a ``__del__``, e.g. a Plant collected
    mid-analysis) is swallowed by Python with a traceback; this sends the signal again from a
    timer thread, ``_RESEND_S`` later, so that it is raised in the code that runs after the
    finalizer (should that be another finalizer, the same happens again), and delegates
    everything else to ``hook``."""
    def resend(sig):
        global _terminating
        if sig == signal.SIGTERM:
            _terminating = False
        os.kill(os.getpid(), sig)

    def on_unraisable(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            sig = signal.SIGTERM if isinstance(unraisable.exc_value, Terminated) else signal.SIGINT
            threading.Timer(_RESEND_S, resend, (sig,)).start()
        else:
            hook(unraisable)
    return on_unraisable


def run_command(name: str, func, args: argparse.Namespace) -> int:
    """Run ``func(args)`` as ``helivs NAME``: the one place where user errors, signals and bugs
    become exit statuses (:data:`EXIT_CODES_TEXT`). SIGTERM raises :class:`Terminated` while it
    runs; an interrupt that lands in a finalizer is raised again (:func:`_unraisable`)."""
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    previous_hook, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    nl = "\n" if sys.stderr.isatty() else ""        # end a progress line drawn in place
    try:
        return func(args)
    except Terminated:
        print(f"{nl}helivs {name}: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_SIGTERM
    except KeyboardInterrupt:
        print(f"{nl}helivs {name}: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    except BrokenPipeError:                 # stdout closed early (`helivs ... | head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PIPE
    except Exception as exc:  # noqa: BLE001 - sorted here: the user's error, or a bug
        if isinstance(exc, user_error_types()):
            print(f"{nl}helivs {name}: error: {one_line(exc)}", file=sys.stderr)
            return EXIT_USAGE
        traceback.print_exc()
        print(f"helivs {name}: internal error (a bug; the traceback is above)", file=sys.stderr)
        return EXIT_BUG
    finally:
        signal.signal(signal.SIGTERM, previous)
        sys.unraisablehook = previous_hook


LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def setup_logging(level: int = logging.INFO) -> None:
    """Log to stderr with the project's format (once per process)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level, format=LOG_FORMAT)


def progress_line(t: float, err: float) -> None:
    """The progress display of long runs on stderr: redrawn in place (``\\r``) on a terminal,
    one line per update (about once per simulated second) elsewhere (a log file, a pipe)."""
    text = f"  t = {t:7.2f} s   |dy| = {err:9.3f} px"
    if sys.stderr.isatty():
        print("\r" + text, end="", file=sys.stderr, flush=True)
    else:
        print(text, file=sys.stderr, flush=True)


def end_progress() -> None:
    """End the progress display (a newline after an in-place line on a terminal)."""
    if sys.stderr.isatty():
        print(file=sys.stderr, flush=True)


def phase_printer(command: str):
    """A ``progress(text)`` callback printing ``helivs COMMAND: [  12.3 s] text`` lines on
    stderr (elapsed wall time since this call): the progress of phased work (stability)."""
    t0 = time.monotonic()

    def say(text: str) -> None:
        print(f"helivs {command}: [{time.monotonic() - t0:6.1f} s] {text}", file=sys.stderr, flush=True)
    return say


#: Where the default result folders go (``runs/<name>-<timestamp>``), relative to the current folder.
RUNS_ROOT = "runs"


def add_out_options(p: argparse.ArgumentParser, default_name: str) -> None:
    """Add ``--out DIR`` and ``--force`` (the result-folder policy of run_core.outdir)."""
    p.add_argument("--out", metavar="DIR",
                   help=f"result folder; must be new or empty unless --force (default: a fresh "
                        f"{RUNS_ROOT}/{default_name}-YYYYmmdd-HHMMSS for every run)")
    p.add_argument("--force", action="store_true",
                   help="clear a non-empty --out first (only a folder helivs made: it has .helivs-run or "
                        "a summary.json); without it a non-empty --out is refused")


def out_dir_for(args: argparse.Namespace, name: str) -> Path:
    """``--out`` made ready (refused if not empty, cleared with ``--force``), or a fresh
    ``runs/<name>-<timestamp>`` folder; raises run_core.outdir.OutputDirError."""
    if args.out:
        return prepare_out_dir(args.out, force=args.force)
    return fresh_out_dir(RUNS_ROOT, name)


def add_fmi_option(p: argparse.ArgumentParser, what: str = "the run") -> None:
    """Add ``--fmi 2|3``: which FMU of the plant ``what`` drives (default 2)."""
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                   help=f"FMI version of the plant FMU {what} drives: 2 (Helicopter.fmu) or 3 "
                        f"(Helicopter3.fmu), both built on demand into the FMU cache (default: 2)")


def fmu_for(args: argparse.Namespace) -> Path:
    """The FMU of ``args.fmi`` (``fmu_plant.ensure_fmu(fmi_version=...)``: the cache, built if
    missing). Raises fmu_plant.BuildError when it cannot be built."""
    return ensure_fmu(fmi_version=args.fmi)


def id_pair(text: str) -> tuple[int, int]:
    """``"SYS,COMP"`` -> (sys, comp) (argparse type)."""
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write SYS,COMP (two integers)") from None
    return a, b


def add_observer_options(p: argparse.ArgumentParser) -> None:
    """Add --mavlink-out URL (repeatable) and --mavlink-out-rate HZ (the observer output)."""
    p.add_argument("--mavlink-out", action="append", default=[], metavar="URL",
                   help="observer output for ground stations (QGroundControl, MAVProxy, MAVSDK), outside "
                        "the control loop: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or "
                        "tcpin:HOST:PORT; repeatable; it can never command the vehicle (docs/mavlink.md)")
    p.add_argument("--mavlink-out-rate", type=float, default=10.0, metavar="HZ",
                   help="telemetry rate of --mavlink-out, Hz of wall clock (HEARTBEAT stays 1 Hz; "
                        "default: %(default)s)")


def open_observer(args: argparse.Namespace):
    """The Observer of ``args.mavlink_out`` (None when there is none)."""
    if not args.mavlink_out:
        return None
    return Observer(args.mavlink_out, args.mavlink_out_rate,
                    (getattr(args, "sysid", 1), getattr(args, "compid", 1)))


def add_link_options(p: argparse.ArgumentParser, sysid: int, compid: int) -> None:
    """Add --sysid, --compid, --signing-key-file, --signing-key-env, --allow-mavlink1 to ``p``."""
    p.add_argument("--sysid", type=int, default=sysid, help="our MAVLink system id (default: %(default)s)")
    p.add_argument("--compid", type=int, default=compid, help="our component id (default: %(default)s)")
    add_signing_options(p)
    p.add_argument("--allow-mavlink1", action="store_true",
                   help="also accept MAVLink 1 frames on an unsigned link (default: rejected, counted "
                        "as mavlink1)")
    p.add_argument("--tlog-block-s", type=float, default=TLOG_BLOCK_S, metavar="S",
                   help="write the tlog in blocks, a record waiting at most about S s (default: "
                        "%(default)s; 0: every record at once, so a hard crash loses none)")


def add_signing_options(p: argparse.ArgumentParser) -> None:
    """Add --signing-key-file and --signing-key-env to ``p``."""
    p.add_argument("--signing-key-file", metavar="PATH",
                   help="turn MAVLink 2 signing on with this 32-byte key (raw or 64 hex digits)")
    p.add_argument("--signing-key-env", metavar="VAR", nargs="?", const=KEY_ENV,
                   help=f"turn signing on with the key (64 hex digits) in env variable VAR "
                        f"(default VAR: {KEY_ENV})")


def open_link(args: argparse.Namespace, tlog: Path | None) -> Link:
    """Open ``args.connect`` as a Link with the ids and signing of ``args``; truncates ``tlog``.
    Raises SigningKeyError, TransportError or PortBusyError (user errors)."""
    key = load_key(args.signing_key_file, args.signing_key_env)
    if tlog is not None:
        tlog.unlink(missing_ok=True)
    return Link(open_transport(args.connect), LinkConfig(args.sysid, args.compid, key, tlog=tlog,
                                                         allow_mavlink1=getattr(args, "allow_mavlink1", False),
                                                         tlog_block_s=args.tlog_block_s))
