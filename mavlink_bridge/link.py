"""A MAVLink 2 endpoint over a transport: framing, signing, peer binding, rejection counts, tlog.

Receiving: the link cuts received bytes into frames itself (by their length fields, as pymavlink's
parser does) and checks each frame, cheapest test first, before pymavlink decodes it; whatever
fails is dropped and counted by reason in :attr:`Link.rejections` (no exception escapes
:meth:`Link.poll`). The work per frame is bounded: a run of bytes outside frames is skipped with
one ``bytes.find``, the header, CRC (fastcrc) and HMAC (hashlib) are C code, and only frames that
passed every check are decoded. In order:

``garbage`` (bytes outside frames, one count per run), ``truncated`` (a datagram ending inside a
frame), ``malformed`` (unknown incompatibility flags, a payload pymavlink cannot decode),
``unknown_id``, ``bad_crc``, ``mavlink1`` (a MAVLink 1 frame, unless ``allow_mavlink1``), then with
signing on ``unsigned``, ``bad_signature`` (HMAC), ``replay`` (timestamp not newer than the
last one of its stream), ``timestamp_too_old`` (a new stream more than 60 s behind our signing
clock, pymavlink's rule), ``timestamp_too_new`` (more than ``signing_window_s`` ahead of our wall
clock), and, once a node has named its peer (:meth:`expect_peer`), ``wrong_source`` (another
system/component; HEARTBEATs of other ids are counted in :attr:`foreign_heartbeats` instead, and
a ground station's requests (:data:`GCS_MESSAGES`: PARAM_*, COMMAND_*, PING, TIMESYNC, MISSION_*,
REQUEST_DATA_STREAM, SYSTEM_TIME) from other ids in :attr:`gcs_messages`, by message name: a GCS
or a router on the link is not an attack; neither is ever acted upon). The transport may add
``wrong_address`` (:mod:`mavlink_bridge.transport`).

Peer binding: a chunk that held at least one frame that passed every check above (so: parsed,
from the expected ids and, with signing on, verified and fresh) confirms its source address to
the transport (``confirm_source``): a listening UDP socket answers only that address. Garbage,
strangers, unsigned or replayed frames never change where we send.

Signing (MAVLink 2, 32-byte shared key): outgoing frames are signed; incoming frames must carry a
valid signature with a fresh timestamp. The HMAC is checked before anything is recorded about a
stream (pymavlink 2.4.50 records a stream's timestamp before it compares the signature, so one
forged frame with a far-future timestamp would lock the genuine peer out).

Sending: :meth:`Link.send` packs pymavlink message objects (pymavlink's own path);
:meth:`Link.send_wire` packs the control loop's messages with the prebuilt packers of
:mod:`mavlink_bridge.wire` (the same bytes, sequence numbers and signing stream). Receiving
decodes those messages with :mod:`mavlink_bridge.wire` too, into the same pymavlink objects,
after the same checks; everything else is decoded by pymavlink.

tlog: every frame sent and every frame received (accepted or not) is appended to the tlog as
pymavlink writes it: an 8-byte big-endian wall-clock time in us, then the raw frame. The records
are collected in memory and written in blocks: when :data:`TLOG_BLOCK_BYTES` have gathered, when
the oldest record waiting is ``LinkConfig.tlog_block_s`` (default :data:`TLOG_BLOCK_S`) old at
the next record, and on :meth:`Link.close` (which the nodes' ``with`` blocks reach on every
exception, Ctrl-C and SIGTERM). A hard crash (SIGKILL, power loss) loses at most the unwritten
block: less than :data:`TLOG_BLOCK_BYTES`, and only records from within ``tlog_block_s`` before
the last one. ``tlog_block_s = 0`` writes every chunk's records at once (a crash loses nothing
logged; ``helivs hil`` does this, a rehearsal of a real flight). A datagram taken whole (:meth:`Link.expect_group`)
is stamped when it is read and goes into the block with the next record or flush, so the tlog
costs the control loop's critical path nothing; records sent are appended after their datagram
is out, except with ``tlog_block_s = 0``, where they are written before it goes (what went out
is on file even when the process is killed between the two); the tlog stays in order of time.
"""
from __future__ import annotations

import collections
import hashlib
import hmac
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from mavlink_bridge import wire
from run_core.userfiles import read_user_file

mav = wire.mav
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_V1, _V2 = mav.PROTOCOL_MARKER_V1, mav.PROTOCOL_MARKER_V2
_SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN
_EPOCH_2015 = 1420070400          # signing timestamps count 10 us units since 2015-01-01 UTC
_NEW_STREAM_LAG = 6000 * 1000     # pymavlink: a new stream may be at most 60 s behind our clock
_HEARTBEAT = mav.MAVLINK_MSG_ID_HEARTBEAT
_CRC_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mav.mavlink_map.items()}   # as CRC input
_WIRE = wire.BY_ID
_mcrf4xx = wire.mcrf4xx
_TLOG_STAMP = struct.Struct(">Q")
KEY_ENV = "HELIVS_MAVLINK_KEY"
#: the tlog is written when this many bytes are waiting, B
TLOG_BLOCK_BYTES = 65536
#: default ``LinkConfig.tlog_block_s``: the tlog is also written when the oldest record waiting is
#: this old at the next record, s
TLOG_BLOCK_S = 0.25
#: what a ground station sends: counted apart (``gcs_messages``) when it comes from other ids
GCS_MESSAGES = frozenset(getattr(mav, "MAVLINK_MSG_ID_" + n) for n in (
    "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "PARAM_EXT_REQUEST_LIST",
    "PARAM_EXT_REQUEST_READ", "PARAM_EXT_SET", "COMMAND_LONG", "COMMAND_INT", "PING", "TIMESYNC",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
    "REQUEST_DATA_STREAM", "SYSTEM_TIME", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE",
    "FILE_TRANSFER_PROTOCOL", "LOG_REQUEST_LIST", "SET_MODE"))
_MSG_NAME = {mid: cls.msgname for mid, cls in mav.mavlink_map.items()}


class SigningKeyError(ValueError):
    """A signing key that cannot be used (missing, unreadable, wrong size, not hex), or an
    environment variable named for it that is unset or empty."""


def _parse_key(raw: bytes, where: str) -> bytes:
    """32 raw bytes, or 64 hex digits (surrounding whitespace allowed)."""
    if len(raw) == 32:
        return raw
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(f"{where}: {len(raw)} bytes, not ASCII: want 32 raw bytes or 64 hex digits") from None
    if not text:
        raise SigningKeyError(f"{where}: empty: want 32 raw bytes or 64 hex digits")
    if any(c not in "0123456789abcdefABCDEF" for c in text):
        raise SigningKeyError(f"{where}: {len(raw)} bytes, neither 32 raw bytes nor hex digits "
                              f"(want 32 raw bytes or 64 hex digits)")
    if len(text) != 64:
        raise SigningKeyError(f"{where}: {len(text)} hex digits, want 64 (a 32-byte key)")
    return bytes.fromhex(text)


def load_key(path: str | os.PathLike | None = None, env: str | None = None) -> bytes | None:
    """Read a 32-byte signing key from a file (32 raw bytes or 64 hex digits) or an env variable
    (64 hex digits).

    Returns None when neither is given; raises SigningKeyError (a ValueError) for every key that
    cannot be used: a missing, unreadable or directory path, an empty file, a wrong size, non-hex
    text, an env variable that is unset or empty.
    """
    if path is not None:
        where = f"signing key file {str(path)!r}"
        return _parse_key(read_user_file(path, where, SigningKeyError), where)
    if env is not None:
        if not env or not all(c.isalnum() or c == "_" for c in env):
            raise SigningKeyError(f"--signing-key-env {env!r}: not an environment variable name")
        value = os.environ.get(env)
        if not value or not value.strip():
            raise SigningKeyError(f"environment variable {env} is {'empty' if value is not None else 'not set'}: "
                                  f"it should hold the key as 64 hex digits")
        return _parse_key(value.encode("utf-8", "surrogateescape"), f"environment variable {env}")
    return None


def signing_clock() -> int:
    """Now, in MAVLink 2 signing units (10 us since 2015-01-01 UTC)."""
    return int((time.time() - _EPOCH_2015) * 1e5)


@dataclass(frozen=True)
class LinkConfig:
    """Identity and security of one endpoint.

    Attributes
    ----------
    sysid, compid : int
        Our system and component id.
    signing_key : bytes or None
        32-byte shared key; None = signing off.
    link_id : int
        MAVLink 2 signing link id of our outgoing frames.
    tlog : path or None
        File that receives every frame on the link.
    allow_mavlink1 : bool
        Accept MAVLink 1 frames (unsigned links only: MAVLink 1 has no signature). Default: rejected.
    signing_window_s : float
        Largest lead of a signed frame's timestamp over our wall clock, s.
    tlog_block_s : float
        Longest a tlog record waits in memory before the block holding it is written, s (measured
        at the next record; module docstring); 0 = written at once.
    """

    sysid: int
    compid: int
    signing_key: bytes | None = None
    link_id: int = 0
    tlog: Path | None = None
    allow_mavlink1: bool = False
    signing_window_s: float = 60.0
    tlog_block_s: float = TLOG_BLOCK_S


class _VerifiedMAVLink(mav.MAVLink):
    """pymavlink's MAVLink, with the signature check done by :class:`Link` before decoding."""

    verdict = False

    def check_signature(self, msgbuf, srcSystem, srcComponent):  # noqa: N803 - pymavlink's names
        return self.verdict


class _Collector:
    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Link:
    """MAVLink endpoint. Use as a context manager; closing closes the transport and the tlog.

    Parameters
    ----------
    transport : mavlink_bridge.transport.Transport
    cfg : LinkConfig
    """

    #: default wall-clock budget of one :meth:`drain` after its first chunk, s
    DRAIN_BUDGET_S = 0.0005
    #: most chunks one :meth:`drain` reads
    DRAIN_MAX_CHUNKS = 4096

    def __init__(self, transport, cfg: LinkConfig):
        self.transport = transport
        self.cfg = cfg
        self._out = _Collector()
        self.mav = _VerifiedMAVLink(self._out, cfg.sysid, cfg.compid)
        self.mav.robust_parsing = True
        self._key = cfg.signing_key
        if cfg.signing_key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = cfg.signing_key, True, cfg.link_id
            s.timestamp = signing_clock()
            s.allow_unsigned_callback = lambda _mav, _msgid: False
        self._tlog = open(cfg.tlog, "ab") if cfg.tlog else None
        self._tlog_buf = bytearray()
        self._tlog_since = 0.0             # wall clock of the oldest record in _tlog_buf, s
        #: whole datagrams taken (expect_group) whose records are not in _tlog_buf yet:
        #: (wall clock of receipt, group, chunk, signed), written before any later record
        self._tlog_later: list[tuple] = []
        self.rejections: collections.Counter[str] = collections.Counter()
        self.frames_sent = 0
        self.frames_received = 0
        self.foreign_heartbeats = 0
        #: ground-station messages from other ids than the peer's, by name (never acted upon)
        self.gcs_messages: collections.Counter[str] = collections.Counter()
        #: (system, component) whose frames are accepted; None = any (set by the nodes)
        self.peer_ids: frozenset[tuple[int, int]] | None = None
        self._streams: dict[tuple[int, int, int], int] = {}   # signing stream -> last timestamp
        #: stream transports: per source (a TCP connection; None for a pty or a serial port) the
        #: start of a frame still arriving
        self._rx: dict = {}
        self._confirm = getattr(transport, "confirm_source", None)
        self._group: tuple | None = None   # (FrameGroup, its sender (system, component), those as bytes): expect_group
        self._read = None                  # the group's compiled reader (expect_group)
        if hasattr(transport, "on_reject"):
            transport.on_reject = self.reject
        if hasattr(transport, "on_stream_closed"):
            transport.on_stream_closed = lambda src: self._rx.pop(src, None)

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def rejected(self) -> int:
        """Total number of rejected frames, chunks and messages."""
        return sum(self.rejections.values())

    def reject(self, reason: str) -> None:
        """Count a message the node refused (never acted upon)."""
        self.rejections[reason] += 1

    def expect_peer(self, ids: tuple[int, int] | None, *more: tuple[int, int]) -> None:
        """Accept frames from (system, component) ``ids`` (and ``more``: a vehicle's other
        components, e.g. its camera) only (None: from anyone)."""
        self.peer_ids = None if ids is None else frozenset((int(a), int(b)) for a, b in (ids, *more))

    def expect_group(self, group: wire.FrameGroup | None, source: tuple[int, int] | None = None,
                     read=None) -> None:
        """Read a datagram that is exactly ``group``'s frames, all from ``source`` (system,
        component), in one piece: :meth:`poll` and :meth:`drain` return it as one item
        ``(values, chunk)`` (``values`` as :meth:`FrameGroup.unpack` gives them) instead of its
        messages, after the checks the generic path makes (CRC, ids, signature, freshness) and
        with the same bookkeeping (counts, tlog, peer binding). Any other datagram, and one of
        these that fails a check, goes the generic way. None: no group.

        ``read``: on an unsigned link, ``read(chunk)`` is asked first (a compiled reader of
        :mod:`mavlink_bridge.loopjit`, which makes the same frame checks); what it returns,
        unless None, is the item's ``values`` (None: :meth:`FrameGroup.unpack` decides)."""
        self._group = None if group is None else (group, (int(source[0]), int(source[1])),
                                                  bytes((int(source[0]), int(source[1]))))
        self._read = read if group is not None and self._key is None else None

    def send(self, *msgs) -> None:
        """Encode ``msgs`` (pymavlink objects) and send them as one chunk."""
        for m in msgs:
            self.mav.send(m)
        frames, self._out.frames = self._out.frames, []
        self.frames_sent += len(frames)
        self._send(b"".join(frames), lambda: frames)

    def send_wire(self, *parts) -> None:
        """Pack ``parts``, each a (:class:`mavlink_bridge.wire.MessageWire`, values) pair (values
        in the message's XML field order), with the prebuilt packers and send them as one chunk."""
        mavlink = self.mav
        frames = [w.pack(mavlink, values) for w, values in parts]
        self.frames_sent += len(frames)
        self._send(b"".join(frames), lambda: frames)

    def send_group(self, group: wire.FrameGroup, parts) -> None:
        """:meth:`send_wire` of ``parts``, which are ``group``'s messages in its order, packed
        with the group's one-call packer (the same bytes; frame by frame when it declines)."""
        chunk = group.pack(self.mav, parts)
        if chunk is None:
            self.send_wire(*parts)
            return
        self.send_chunk(group, chunk)

    def send_chunk(self, group: wire.FrameGroup, chunk: bytes) -> None:
        """Send ``chunk``, ``group``'s frames packed already with this link's ``mav`` (sequence
        numbers advanced: :meth:`FrameGroup.pack` or a writer of :mod:`mavlink_bridge.loopjit`)."""
        self.frames_sent += len(group.wires)
        self._send(chunk, lambda: group.frames(chunk, self._key is not None))

    def _send(self, chunk: bytes, frames) -> None:
        """Send ``chunk`` and log its frames (``frames()``, called only with a tlog): first when
        every chunk is written at once (``tlog_block_s = 0``: a chunk that went out is on file,
        also when the process is killed right after the send), after the send otherwise (the
        records only join the block in memory, and the critical path does not wait for them)."""
        if self._tlog is None:
            self.transport.send(chunk)
        elif self.cfg.tlog_block_s <= 0:
            self._log(frames())
            self.transport.send(chunk)
        else:
            self.transport.send(chunk)
            self._log(frames())

    def poll(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for one chunk; return its accepted messages (maybe none)."""
        data = self.transport.recv(timeout)
        if not data:
            return []
        return self._ingest(data)

    def drain(self, timeout: float, budget_s: float | None = None) -> list:
        """Wait up to ``timeout`` s for a chunk, then read whatever else is already waiting, for
        at most ``budget_s`` s of wall clock (default :attr:`DRAIN_BUDGET_S`) or
        :attr:`DRAIN_MAX_CHUNKS` chunks; return the accepted messages, in order of arrival.
        A chunk that came after the transport had seen itself empty (``idle_before``, a UDP
        busy wait) is returned alone: nothing was waiting behind it."""
        data = self.transport.recv(timeout)
        if data is None:
            return []
        out = self._ingest(data) if data else []
        if getattr(self.transport, "idle_before", False):
            return out
        deadline = time.perf_counter() + (self.DRAIN_BUDGET_S if budget_s is None else budget_s)
        for _ in range(self.DRAIN_MAX_CHUNKS):
            data = self.transport.recv(0.0)
            if data is None:
                break
            if data:
                out.extend(self._ingest(data))
            if time.perf_counter() >= deadline:
                break
        return out

    # --- receiving -----------------------------------------------------------------------
    def _ingest(self, data: bytes) -> list:
        """Frames of one chunk -> accepted messages; everything else counted."""
        stream = not self.transport.datagram
        if not isinstance(data, bytes):
            data = bytes(data)
        if self._group is not None and not stream:
            values = self._take(data)
            if values is not None:
                return [(values, data)]
        src = getattr(self.transport, "source", None) if stream else None
        head = self._rx.get(src) if stream else None
        buf = head + data if head else data
        n, i = len(buf), 0
        out, logged, confirmed = [], [], False
        rej = self.rejections
        while i < n:
            b0 = buf[i]
            if b0 != _V2 and b0 != _V1:
                j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                j = min(j for j in (j2, j1, n) if j >= 0)
                rej["garbage"] += 1
                i = j
                continue
            if b0 == _V2:
                if n - i < 3:
                    break
                length = 12 + buf[i + 1] + (_SIG_LEN if buf[i + 2] & _SIGNED else 0)
            else:
                if n - i < 2:
                    break
                length = 8 + buf[i + 1]
            if n - i < length:
                break
            frame = buf[i:i + length]
            i += length
            logged.append(frame)
            m = self._check(frame)
            if isinstance(m, str):
                if m == "foreign_heartbeat":
                    self.foreign_heartbeats += 1
                elif m == "gcs":
                    self.gcs_messages[_MSG_NAME[frame[7] | (frame[8] << 8) | (frame[9] << 16)
                                                if frame[0] == _V2 else frame[5]]] += 1
                else:
                    rej[m] += 1
                continue
            out.append(m)
            confirmed = True
        rest = buf[i:]
        if stream:
            if rest:
                self._rx[src] = bytes(rest)     # < one frame (<= 280 bytes): a frame still arriving
            else:
                self._rx.pop(src, None)
        elif rest:
            rej["truncated"] += 1
        self.frames_received += len(logged)
        self._log(logged)
        if confirmed and self._confirm is not None:
            self._confirm()
        return out

    def _take(self, data: bytes) -> tuple | None:
        """The values of ``data`` when it is the expected group (:meth:`expect_group`) and
        passes every check of :meth:`_check`, else None with nothing recorded."""
        group, (src, comp), ids = self._group
        signed = self._key is not None
        values = None if self._read is None else self._read(data)
        if values is None:
            values = group.unpack(data, signed, ids)
            if values is None:
                return None
        if self.peer_ids is not None and (src, comp) not in self.peer_ids:
            return None
        if signed:
            signing = self.mav.signing
            saved = dict(self._streams), signing.timestamp
            for f in group.frames(data, signed):
                if self._verify(f, src, comp) is not None:
                    self._streams, signing.timestamp = saved    # as if never seen: the generic path decides
                    return None
        self.frames_received += len(group.wires)
        if self._tlog is not None:
            if self.cfg.tlog_block_s > 0:       # recorded at the next record or flush, stamped now
                self._tlog_later.append((time.time(), group, data, signed))
            else:
                self._log(group.frames(data, signed))
        if self._confirm is not None:
            self._confirm()
        return values

    def _check(self, frame: bytes):
        """One whole frame -> the decoded message, or the name of its rejection."""
        if frame[0] == _V2:
            flags = frame[2]
            if flags & ~_SIGNED:
                return "malformed"
            hlen, src, comp = 10, frame[5], frame[6]
            mid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
            signed = flags & _SIGNED
        else:
            hlen, src, comp, mid, signed = 6, frame[3], frame[4], frame[5], 0
        extra = _CRC_EXTRA.get(mid)
        if extra is None:
            return "unknown_id"
        end = len(frame) - (_SIG_LEN if signed else 0)
        if _mcrf4xx(extra, _mcrf4xx(frame[1:end - 2], 0xFFFF)) != frame[end - 2] | (frame[end - 1] << 8):
            return "bad_crc"
        if hlen == 6 and not self.cfg.allow_mavlink1:
            return "mavlink1"
        if self._key is not None:
            if not signed:
                return "unsigned"
            why = self._verify(frame, src, comp)
            if why is not None:
                return why
        if self.peer_ids is not None and (src, comp) not in self.peer_ids:
            if mid == _HEARTBEAT:
                return "foreign_heartbeat"
            return "gcs" if mid in GCS_MESSAGES else "wrong_source"
        verified = bool(signed) and self._key is not None
        w = _WIRE.get(mid)
        if w is not None and hlen == 10:
            return w.decode(frame, signed, verified)
        self.mav.verdict = verified
        try:
            m = self.mav.decode(bytearray(frame))
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError and, on odd payloads, others
            return "malformed"
        finally:
            self.mav.verdict = False
        if m.get_msgId() == mav.MAVLINK_MSG_ID_UNKNOWN:
            return "unknown_id"
        return m

    def _verify(self, frame: bytes, src: int, comp: int) -> str | None:
        """Signature of a signed frame: None when valid and fresh, else the rejection."""
        digest = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return "bad_signature"
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, src, comp)
        last = self._streams.get(key)
        if last is not None and stamp <= last:
            return "replay"
        signing = self.mav.signing
        if last is None and stamp + _NEW_STREAM_LAG < signing.timestamp:
            return "timestamp_too_old"
        if stamp > signing_clock() + self.cfg.signing_window_s * 1e5:
            return "timestamp_too_new"
        self._streams[key] = stamp
        signing.timestamp = max(signing.timestamp, stamp)
        return None

    def _log(self, frames: list[bytes]) -> None:
        if self._tlog is None or not frames:
            return
        if self._tlog_later:
            self._log_later()
        now = time.time()
        self._append(now, frames)
        if len(self._tlog_buf) >= TLOG_BLOCK_BYTES or now - self._tlog_since >= self.cfg.tlog_block_s:
            self.flush()

    def _append(self, now: float, frames) -> None:
        stamp = _TLOG_STAMP.pack(int(now * 1e6))
        buf = self._tlog_buf
        if not buf:
            self._tlog_since = now
        for f in frames:
            buf += stamp
            buf += f

    def _log_later(self) -> None:
        """Move the records of the datagrams taken whole into the buffer, with their own times."""
        for now, group, chunk, signed in self._tlog_later:
            self._append(now, group.frames(chunk, signed))
        self._tlog_later.clear()

    def flush(self) -> None:
        """Write the tlog records still waiting (module docstring)."""
        if self._tlog is not None and self._tlog_later:
            self._log_later()
        if self._tlog is not None and self._tlog_buf:
            self._tlog.write(self._tlog_buf)
            self._tlog.flush()
            self._tlog_buf = bytearray()

    def close(self) -> None:
        """Close the transport, write what the tlog still holds and close it (idempotent)."""
        try:
            self.transport.close()
        finally:
            if self._tlog is not None:
                self.flush()
                self._tlog.close()
                self._tlog = None
