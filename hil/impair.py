"""Link impairment for hardware-in-the-loop rehearsals (``helivs hil --impair SPEC``).

:class:`ImpairedTransport` wraps the plant node's transport (UDP socket or pty master) and
impairs both directions of the link between controller and plant:

``down``  plant -> controller (telemetry: ATTITUDE, LOCAL_POSITION_NED, IMAGE_FEATURES, HEARTBEAT)
``up``    controller -> plant (commands: setpoints, IBVS_DIAGNOSTICS, COMMAND_LONG, HEARTBEAT)

It runs in the plant node's thread: a packet leaving the plant is queued with the time it is due
and handed to the real transport when the node next polls the link (the real-time loop polls
whenever it is not stepping the FMU, so the granularity is the FMU step, ~0.1-0.3 ms); a packet
arriving from the controller is held in the same way before the plant node's parser sees it.

Packets: a datagram on UDP; one MAVLink frame on a serial (stream) link, where the byte stream
is cut into frames by their length fields (bytes outside frames travel as a packet of their own
and the parser counts them as ``garbage``). Nothing is built or re-encoded here: a frame leaves
bit for bit as it came, unless the spec corrupts it.

Time: every duration in a spec is **simulation time**. With a speed factor K the wall-clock
durations are divided by K, so a run at K = 4 sees the same link, relative to its dynamics, as
one at K = 1. Scripted windows (``outage@T:D``) are placed on the plant's simulation clock
(``sim_clock``: the time of the step the plant node is executing), so an outage at t = 10 s
starts with the state of t = 10 s even when the loop runs late; without a ``sim_clock`` they
count from ``set_origin`` on the wall clock. Before the real-time loop starts (the start-up
handshake) only the random impairments apply.

Per packet and direction, in this order:

1. line (``rate`` or the serial baud rate): the packet occupies the line for ``bytes / rate``;
   it starts when the previous one has left (a FIFO queue). ``queue``: bytes the sender's
   buffer holds; a packet that does not fit is dropped (``overflow``).
2. ``outage@T:D`` windows: dropped while T <= t < T + D (``outage``).
3. ``loss``: dropped with this probability (``loss``).
4. ``corrupt`` (one random bit of one random byte flipped, per packet with this probability)
   and ``ber`` (every bit flipped independently with this probability).
5. ``delay`` + ``jitter`` (uniform in [-jitter, +jitter], at least 0). On a stream link the
   byte order is kept (a packet is never delivered before the one sent before it); on UDP a
   jittered datagram may overtake another, as on a real network.
6. ``reorder``: with this probability a packet is held back by a further ``reorder_gap`` and
   later packets overtake it (also on a serial link: frames stay whole).
7. ``dup``: with this probability the packet is delivered twice.

Spec grammar (comma separated, ``up.`` / ``down.`` prefix = one direction only, else both)::

    delay=10ms  jitter=2ms  loss=5%  dup=1%  reorder=1%  reorder_gap=5ms  corrupt=1%
    ber=1e-6  rate=20000 (bytes/s) | rate=57600bps (bit/s, 10 bits a byte)  queue=4096 (bytes)
    outage@10:0.5   (no packet either way for 0.5 s from t = 10 s)
    occlude@3:1     (not a link fault: the camera reports the feature not visible for 1 s)
    seed=7          (default 0)

Times take ``s``, ``ms`` or ``us`` (bare numbers are seconds); probabilities ``%`` or a
fraction. Randomness: one ``random.Random`` per direction, seeded from (seed, direction), so the
same seed gives the same decision sequence for the same sequence of packets.
"""
from __future__ import annotations

import bisect
import collections
import dataclasses
import heapq
import math
import random
import re
import time
from dataclasses import dataclass, field

DIRECTIONS = ("down", "up")
_TIME = re.compile(r"^([0-9.eE+-]+)\s*(s|ms|us)?$")
_WINDOW = re.compile(r"^(?:(up|down)\.)?(outage|occlude)@([^:]+):(.+)$")


class SpecError(ValueError):
    """An impairment spec that cannot be parsed (the message says what and how to write it)."""


def parse_time(text: str, what: str = "time") -> float:
    """'10ms' / '0.01s' / '0.01' / '500us' -> seconds."""
    m = _TIME.match(text.strip())
    if not m:
        raise SpecError(f"{what}: {text!r} is not a time (write e.g. 10ms, 0.5s, 0.5, 200us)")
    v = float(m.group(1)) * {"s": 1.0, None: 1.0, "ms": 1e-3, "us": 1e-6}[m.group(2)]
    if not v >= 0 or v == float("inf"):
        raise SpecError(f"{what}: {text!r} must be a finite time >= 0")
    return v


def parse_probability(text: str, what: str) -> float:
    """'5%' / '0.05' -> 0.05."""
    t = text.strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise SpecError(f"{what}: {text!r} is not a probability (write e.g. 5% or 0.05)") from None
    if not 0.0 <= v <= 1.0:
        raise SpecError(f"{what}: {text!r} must be between 0 and 1 (0 % and 100 %)")
    return v


def parse_rate(text: str, what: str = "rate") -> float:
    """'20000' (bytes/s) or '57600bps' / '57600baud' (bit/s, 10 bits per byte: 8N1) -> bytes/s."""
    t = text.strip().lower()
    bits = t.endswith("bps") or t.endswith("baud")
    t = t.removesuffix("bps").removesuffix("baud").removesuffix("b/s")
    try:
        v = float(t)
    except ValueError:
        raise SpecError(f"{what}: {text!r} is not a rate (bytes/s, or e.g. 57600bps)") from None
    if not v > 0 or v == float("inf"):
        raise SpecError(f"{what}: {text!r} must be > 0")
    return v / 10.0 if bits else v


@dataclass(frozen=True)
class Direction:
    """Random impairments of one direction (all times in simulation seconds)."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    reorder_gap_s: float = 0.005
    corrupt: float = 0.0
    ber: float = 0.0
    rate_bytes_s: float | None = None
    queue_bytes: int | None = None

    @property
    def active(self) -> bool:
        return self != Direction()


@dataclass(frozen=True)
class Window:
    """A scripted event: ``kind`` "outage" (link down) or "occlude" (feature hidden from the
    camera), from ``start_s`` for ``duration_s`` (simulation time); ``direction`` "both",
    "up" or "down" (outages only)."""

    kind: str
    start_s: float
    duration_s: float
    direction: str = "both"

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def covers(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


_KEYS = {"delay": ("delay_s", parse_time), "jitter": ("jitter_s", parse_time),
         "loss": ("loss", parse_probability), "dup": ("dup", parse_probability),
         "reorder": ("reorder", parse_probability), "reorder_gap": ("reorder_gap_s", parse_time),
         "corrupt": ("corrupt", parse_probability), "ber": ("ber", parse_probability),
         "rate": ("rate_bytes_s", parse_rate), "queue": ("queue_bytes", None)}


@dataclass(frozen=True)
class ImpairSpec:
    """A parsed ``--impair`` spec: per-direction impairments, scripted windows and the seed."""

    down: Direction = Direction()
    up: Direction = Direction()
    windows: tuple[Window, ...] = ()
    seed: int = 0
    text: str = ""

    @classmethod
    def parse(cls, text: str | None) -> "ImpairSpec":
        """Parse the grammar of the module docstring (None or '' = no impairment)."""
        text = (text or "").strip()
        values = {"down": {}, "up": {}}
        windows, seed = [], 0
        for item in filter(None, (s.strip() for s in re.split(r"[,\s]+", text))):
            if "@" in item:
                m = _WINDOW.match(item)
                if not m:
                    raise SpecError(f"{item!r}: a scripted event is KIND@START:DURATION with KIND "
                                    f"outage or occlude, e.g. outage@10:0.5")
                d, kind, start, dur = m.groups()
                if kind == "occlude" and d:
                    raise SpecError(f"{item!r}: occlude has no direction (it hides the feature "
                                    f"from the camera)")
                w = Window(kind, parse_time(start, f"{item} start"), parse_time(dur, f"{item} duration"),
                           d or "both")
                if w.duration_s <= 0:
                    raise SpecError(f"{item!r}: the duration must be > 0")
                windows.append(w)
                continue
            key, eq, val = item.partition("=")
            if not eq:
                raise SpecError(f"{item!r}: expected KEY=VALUE or KIND@START:DURATION; keys: "
                                f"{', '.join(sorted(_KEYS))}, seed")
            if key == "seed":
                try:
                    seed = int(val)
                except ValueError:
                    raise SpecError(f"seed: {val!r} is not an integer") from None
                continue
            dirs = DIRECTIONS
            if "." in key:
                pre, _, key = key.partition(".")
                if pre not in DIRECTIONS:
                    raise SpecError(f"{item!r}: direction prefix must be up. or down.")
                dirs = (pre,)
            if key not in _KEYS:
                raise SpecError(f"{item!r}: unknown key {key!r}; known: {', '.join(sorted(_KEYS))}, seed")
            name, conv = _KEYS[key]
            if conv is None:
                try:
                    v = int(val)
                except ValueError:
                    raise SpecError(f"{key}: {val!r} is not a whole number of bytes") from None
                if v <= 0:
                    raise SpecError(f"{key}: must be > 0 bytes")
            else:
                v = conv(val, key)
            for d in dirs:
                values[d][name] = v
        return cls(down=Direction(**values["down"]), up=Direction(**values["up"]),
                   windows=tuple(sorted(windows, key=lambda w: w.start_s)), seed=seed, text=text)

    def direction(self, name: str) -> Direction:
        return self.down if name == "down" else self.up

    def with_line_rate(self, bytes_s: float | None) -> "ImpairSpec":
        """The spec on a line of ``bytes_s`` (serial baud / 10): the lower of it and ``rate``."""
        if bytes_s is None:
            return self

        def lim(d: Direction) -> Direction:
            r = bytes_s if d.rate_bytes_s is None else min(d.rate_bytes_s, bytes_s)
            return dataclasses.replace(d, rate_bytes_s=r)
        return dataclasses.replace(self, down=lim(self.down), up=lim(self.up))

    def outages(self) -> list[Window]:
        return [w for w in self.windows if w.kind == "outage"]

    def occluded(self, t: float) -> bool:
        """Is the feature hidden from the camera at simulation time t [s]?"""
        return any(w.kind == "occlude" and w.covers(t) for w in self.windows)

    def to_json(self) -> dict:
        return {"text": self.text, "seed": self.seed, "down": dataclasses.asdict(self.down),
                "up": dataclasses.asdict(self.up), "windows": [dataclasses.asdict(w) for w in self.windows]}


# --- framing ---------------------------------------------------------------------------------

def frame_length(buf, i: int = 0) -> int | None:
    """Length of the MAVLink frame starting at buf[i] (v1 0xFE or v2 0xFD), or None if the
    header is not complete yet. Does not check anything but the magic and the length fields."""
    if len(buf) - i < 3:
        return None
    if buf[i] == 0xFD:
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
    return 8 + buf[i + 1]


def split_frames(buf: bytes | bytearray) -> tuple[list[bytes], bytes]:
    """Cut a byte stream into MAVLink frames; returns (packets, incomplete rest).

    Bytes before a frame marker come out as one packet of their own (the parser will count them
    as garbage); the rest is a frame that has not fully arrived yet.
    """
    out, i, n = [], 0, len(buf)
    while i < n:
        if buf[i] not in (0xFD, 0xFE):
            j = i
            while j < n and buf[j] not in (0xFD, 0xFE):
                j += 1
            out.append(bytes(buf[i:j]))
            i = j
            continue
        ln = frame_length(buf, i)
        if ln is None or i + ln > n:
            break
        out.append(bytes(buf[i:i + ln]))
        i += ln
    return out, bytes(buf[i:])


def count_frames(data: bytes) -> int:
    """Number of (complete) frame markers a packet holds."""
    packets, _ = split_frames(data)
    return sum(1 for p in packets if p and p[0] in (0xFD, 0xFE))


def _frames_hit(data: bytes, flips: list[int]) -> int:
    """How many frames (or runs of bytes outside frames) of the clean packet the flipped bit
    positions fall into."""
    packets, rest = split_frames(data)
    bounds, end = [], 0
    for p in packets + ([rest] if rest else []):
        end += len(p)
        bounds.append(end)
    return len({bisect.bisect_right(bounds, b // 8) for b in flips})


# --- the impaired transport -----------------------------------------------------------------

@dataclass
class DirectionStats:
    """What happened to one direction's traffic (packets, frames, bytes)."""

    packets: int = 0
    frames: int = 0
    bytes: int = 0
    delivered_packets: int = 0
    delivered_frames: int = 0
    dropped: collections.Counter = field(default_factory=collections.Counter)        # packets, by cause
    dropped_frames: collections.Counter = field(default_factory=collections.Counter)
    corrupted_packets: int = 0
    corrupted_frames: int = 0
    corrupted_bits: int = 0
    duplicated: int = 0
    reordered: int = 0
    max_queue_delay_s: float = 0.0       # longest wait for the line, simulation s

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["dropped"], d["dropped_frames"] = dict(self.dropped), dict(self.dropped_frames)
        d["lost_frames"] = sum(self.dropped_frames.values())
        return d


class ImpairedTransport:
    """A transport that impairs what passes through ``inner`` in both directions.

    Parameters
    ----------
    inner : mavlink_bridge.transport.Transport
        The plant node's real transport.
    spec : ImpairSpec
        Include the serial line rate with :meth:`ImpairSpec.with_line_rate`.
    speed : float
        Speed factor K: simulation seconds per wall-clock second.
    wall : callable
        Wall clock, s (tests pass a fake one).
    """

    def __init__(self, inner, spec: ImpairSpec, speed: float = 1.0, wall=time.perf_counter):
        if not speed > 0:
            raise ValueError("speed must be > 0")
        self.inner, self.spec, self.speed, self.wall = inner, spec, float(speed), wall
        self.datagram = inner.datagram
        self.origin_wall: float | None = None          # wall clock at simulation time 0
        #: optional () -> simulation time now [s] or None (the plant node's step clock)
        self.sim_clock = None
        self.stats = {d: DirectionStats() for d in DIRECTIONS}
        self._rng = {d: random.Random(f"helivs-impair/{spec.seed}/{d}") for d in DIRECTIONS}
        self._busy = {d: -float("inf") for d in DIRECTIONS}      # line free again at (sim clock)
        self._last_due = {d: -float("inf") for d in DIRECTIONS}
        self._queue = {d: [] for d in DIRECTIONS}                # heap of (due, seq, bytes)
        self._seq = 0
        self._rx_rest = b""
        self._rx_rest_since = 0.0
        self._passthrough = not (spec.down.active or spec.up.active or spec.outages())
        #: source address of the packet ``recv`` returned last (UDP), for ``confirm_source``
        self.source = None

    # clocks: "tau" = wall * K, a simulation-scaled monotone clock for scheduling
    def _tau(self) -> float:
        return self.wall() * self.speed

    def sim_time(self) -> float | None:
        """Simulation time now (None before the real-time loop has started)."""
        if self.sim_clock is not None:
            return self.sim_clock()
        if self.origin_wall is None:
            return None
        return (self.wall() - self.origin_wall) * self.speed

    def set_origin(self, wall_at_t0: float) -> None:
        """Start the scripted windows: ``wall_at_t0`` is the wall clock of simulation time 0."""
        self.origin_wall = wall_at_t0

    @property
    def send_errors(self) -> int:
        return getattr(self.inner, "send_errors", 0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- impairing ---------------------------------------------------------------------------
    def _in_outage(self, d: str) -> bool:
        t = self.sim_time()
        return t is not None and any(w.covers(t) and w.direction in ("both", d)
                                     for w in self.spec.windows if w.kind == "outage")

    def _corrupt(self, d: str, data: bytes, cfg: Direction, rng: random.Random) -> bytes:
        flips = []
        if cfg.corrupt and rng.random() < cfg.corrupt and data:
            flips.append(rng.randrange(len(data) * 8))
        if cfg.ber:
            nbits = len(data) * 8
            # geometric gaps between flipped bits (exact for independent flips)
            pos = -1
            lq = math.log1p(-cfg.ber) if cfg.ber < 1 else -float("inf")
            while True:
                pos += 1 + (int(math.log(1.0 - rng.random()) / lq) if lq != -float("inf") else 0)
                if pos >= nbits:
                    break
                flips.append(pos)
        if not flips:
            return data
        buf = bytearray(data)
        for b in flips:
            buf[b // 8] ^= 1 << (b % 8)
        st = self.stats[d]
        st.corrupted_packets += 1
        st.corrupted_frames += _frames_hit(data, flips)
        st.corrupted_bits += len(flips)
        return bytes(buf)

    def _admit(self, d: str, data: bytes, src=None) -> None:
        """One packet enters direction ``d`` now: decide its fate and queue it."""
        cfg, st, rng = self.spec.direction(d), self.stats[d], self._rng[d]
        nf = count_frames(data) if data and data[0] in (0xFD, 0xFE) else 0
        st.packets += 1
        st.frames += nf
        st.bytes += len(data)
        now = self._tau()
        done = now
        if cfg.rate_bytes_s:
            start = max(now, self._busy[d])
            if cfg.queue_bytes is not None and (start - now) * cfg.rate_bytes_s + len(data) > cfg.queue_bytes:
                self._drop(d, "overflow", nf)
                return
            st.max_queue_delay_s = max(st.max_queue_delay_s, start - now)
            done = start + len(data) / cfg.rate_bytes_s
            self._busy[d] = done
        if self._in_outage(d):
            self._drop(d, "outage", nf)
            return
        if cfg.loss and rng.random() < cfg.loss:
            self._drop(d, "loss", nf)
            return
        data = self._corrupt(d, data, cfg, rng)
        delay = cfg.delay_s
        if cfg.jitter_s:
            delay = max(0.0, delay + rng.uniform(-cfg.jitter_s, cfg.jitter_s))
        due = done + delay
        if cfg.reorder and rng.random() < cfg.reorder:
            st.reordered += 1
            due += cfg.reorder_gap_s
        else:
            if not self.datagram:
                due = max(due, self._last_due[d])
            self._last_due[d] = max(self._last_due[d], due)
        copies = 2 if cfg.dup and rng.random() < cfg.dup else 1
        st.duplicated += copies - 1
        for _ in range(copies):
            self._seq += 1
            heapq.heappush(self._queue[d], (due, self._seq, data, nf, src))

    def _drop(self, d: str, cause: str, nf: int) -> None:
        self.stats[d].dropped[cause] += 1
        self.stats[d].dropped_frames[cause] += nf

    def _due(self, d: str, now: float):
        q = self._queue[d]
        if q and q[0][0] <= now:
            _, _, data, nf, src = heapq.heappop(q)
            if d == "up":
                self.source = src
            st = self.stats[d]
            st.delivered_packets += 1
            st.delivered_frames += nf
            return data
        return None

    def _flush_down(self) -> None:
        now = self._tau()
        while (data := self._due("down", now)) is not None:
            self.inner.send(data)

    def _ingest(self, data: bytes) -> None:
        if self.datagram:
            self._admit("up", data, getattr(self.inner, "source", None))
            return
        packets, self._rx_rest = split_frames(self._rx_rest + data)
        self._rx_rest_since = self.wall()
        for p in packets:
            self._admit("up", p)

    def _next_event_wall(self) -> float | None:
        heads = [q[0][0] for q in self._queue.values() if q]
        if self._rx_rest:
            heads.append((self._rx_rest_since + 0.1) * self.speed)
        return min(heads) / self.speed if heads else None

    # --- the Transport interface -------------------------------------------------------------
    def send(self, data: bytes) -> None:
        """Queue one chunk from the plant (split into frames on a stream link)."""
        if self._passthrough:
            st, nf = self.stats["down"], count_frames(data)
            st.packets += 1
            st.delivered_packets += 1
            st.frames += nf
            st.delivered_frames += nf
            st.bytes += len(data)
            self.inner.send(data)
            return
        packets = [data] if self.datagram else split_frames(data)[0]
        for p in packets:
            self._admit("down", p)
        self._flush_down()

    def recv(self, timeout: float) -> bytes | None:
        """The next packet from the controller that is due, waiting at most ``timeout`` s (wall);
        meanwhile deliver the plant's packets that fall due."""
        if self._passthrough:
            data = self.inner.recv(timeout)
            self.source = getattr(self.inner, "source", None)
            if data:
                st, nf = self.stats["up"], count_frames(data)
                st.packets += 1
                st.delivered_packets += 1
                st.frames += nf
                st.delivered_frames += nf
                st.bytes += len(data)
            return data
        deadline = self.wall() + max(timeout, 0.0)
        first = True
        while True:
            self._flush_down()
            data = self._due("up", self._tau())
            if data is not None:
                return data
            if self._rx_rest and self.wall() - self._rx_rest_since > 0.1:
                rest, self._rx_rest = self._rx_rest, b""       # a frame that never completed
                self._admit("up", rest)
                continue
            now = self.wall()
            if now >= deadline and not first:
                return None
            first = False
            wait = deadline - now
            nxt = self._next_event_wall()
            if nxt is not None:
                wait = min(wait, nxt - now)
            got = self.inner.recv(max(wait, 0.0))
            if got:
                self._ingest(got)

    def confirm_source(self, addr=None) -> None:
        """The link confirmed the packet last returned: the inner transport answers its source
        (:meth:`mavlink_bridge.transport.UdpTransport.confirm_source`)."""
        confirm = getattr(self.inner, "confirm_source", None)
        if confirm is not None:
            confirm(self.source if addr is None else addr)

    @property
    def peer_changes(self):
        return getattr(self.inner, "peer_changes", None)

    def drain(self, max_wait_s: float = 1.0) -> None:
        """Deliver what is still queued towards the controller (at its due times, at most
        ``max_wait_s`` of wall clock), e.g. the plant's final HEARTBEATs; what the controller sends
        meanwhile is discarded."""
        deadline = self.wall() + max_wait_s
        while self._queue["down"] and self.wall() < deadline:
            self.recv(min(0.01, max(deadline - self.wall(), 0.0)))

    def close(self) -> None:
        self.inner.close()

    def report(self) -> dict:
        """Per-direction statistics (JSON-ready)."""
        return {d: self.stats[d].to_json() for d in DIRECTIONS}
