"""A MAVLink 2 endpoint over a transport: framing (pymavlink), signing, rejection counts, tlog.

Received bytes go through pymavlink's parser in robust mode; whatever is not a valid, accepted
frame is dropped and counted by reason in :attr:`Link.rejections` (no exception escapes
:meth:`Link.poll`). Reasons counted here: ``garbage`` (bytes outside frames), ``truncated`` (a
datagram ending inside a frame), ``bad_crc``, ``malformed``, ``unknown_id``, ``unsigned`` and
``bad_signature`` (signing on). The nodes add their own (``wrong_source``, invalid setpoints) with
:meth:`Link.reject`.

Signing (MAVLink 2, 32-byte shared key): outgoing frames are signed; incoming frames must carry a
valid signature with a fresh timestamp. pymavlink 2.4.50 records a stream's timestamp before it
compares the signature, so one forged frame with a far-future timestamp would lock the genuine
peer out; :class:`_VerifiedMAVLink` checks the HMAC first.

tlog: every frame sent and every frame received (accepted or not) is appended to the tlog as
pymavlink writes it: an 8-byte big-endian wall-clock time in us, then the raw frame. The file is
unbuffered, one write per batch, so a crash loses nothing written before it.
"""
from __future__ import annotations

import collections
import hashlib
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from mavlink_bridge import dialect

mav = dialect.load()
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_EPOCH_2015 = 1420070400          # signing timestamps count 10 us units since 2015-01-01 UTC
KEY_ENV = "HELIVS_MAVLINK_KEY"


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
        p = Path(path)
        where = f"signing key file {str(path)!r}"
        try:
            raw = p.read_bytes()
        except FileNotFoundError:
            raise SigningKeyError(f"{where}: no such file") from None
        except IsADirectoryError:
            raise SigningKeyError(f"{where}: is a directory") from None
        except PermissionError:
            raise SigningKeyError(f"{where}: not readable (permission denied)") from None
        except OSError as exc:
            raise SigningKeyError(f"{where}: cannot be read ({exc.strerror or exc})") from None
        return _parse_key(raw, where)
    if env is not None:
        if not env or not all(c.isalnum() or c == "_" for c in env):
            raise SigningKeyError(f"--signing-key-env {env!r}: not an environment variable name")
        value = os.environ.get(env)
        if not value or not value.strip():
            raise SigningKeyError(f"environment variable {env} is {'empty' if value is not None else 'not set'}: "
                                  f"it should hold the key as 64 hex digits")
        return _parse_key(value.encode("utf-8", "surrogateescape"), f"environment variable {env}")
    return None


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
    """

    sysid: int
    compid: int
    signing_key: bytes | None = None
    link_id: int = 0
    tlog: Path | None = None


class _VerifiedMAVLink(mav.MAVLink):
    def check_signature(self, msgbuf, srcSystem, srcComponent):  # noqa: N803 - pymavlink's names
        digest = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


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

    def __init__(self, transport, cfg: LinkConfig):
        self.transport = transport
        self.cfg = cfg
        self._out = _Collector()
        self.mav = _VerifiedMAVLink(self._out, cfg.sysid, cfg.compid)
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = cfg.signing_key, True, cfg.link_id
            s.timestamp = int((time.time() - _EPOCH_2015) * 1e5)
            s.allow_unsigned_callback = lambda _mav, _msgid: False
        self._tlog = open(cfg.tlog, "ab", buffering=0) if cfg.tlog else None
        self.rejections: collections.Counter[str] = collections.Counter()
        self.frames_sent = 0
        self.frames_received = 0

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

    def send(self, *msgs) -> None:
        """Encode ``msgs`` (pymavlink objects) and send them as one chunk."""
        for m in msgs:
            self.mav.send(m)
        frames, self._out.frames = self._out.frames, []
        self.frames_sent += len(frames)
        self._log(frames)
        self.transport.send(b"".join(frames))

    def poll(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for one chunk; return its accepted messages (maybe none)."""
        data = self.transport.recv(timeout)
        if not data:
            return []
        out, logged = [], []
        for m in self.mav.parse_buffer(data) or ():
            buf = m.get_msgbuf()
            if m.get_type() == "BAD_DATA":
                reason = self._classify(m)
                if reason != "garbage":
                    logged.append(bytes(buf))
                self.rejections[reason] += 1
                continue
            logged.append(bytes(buf))
            if m.get_msgId() == mav.MAVLINK_MSG_ID_UNKNOWN:
                self.rejections["unknown_id"] += 1
                continue
            out.append(m)
        if self.transport.datagram and self.mav.buf_len() > 0:
            self.rejections["truncated"] += 1
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            self.mav.expected_length = mav.HEADER_LEN_V1 + 2
        self.frames_received += len(logged)
        self._log(logged)
        return out

    @staticmethod
    def _classify(m) -> str:
        reason = str(m.reason)
        if reason.startswith("Bad prefix") or not m.data or m.data[0] not in (253, 254):
            return "garbage"
        if "CRC" in reason:
            return "bad_crc"
        if "signature" in reason:
            signed = m.data[0] == 253 and len(m.data) > 2 and m.data[2] & _SIGNED
            return "bad_signature" if signed else "unsigned"
        return "malformed"

    def _log(self, frames: list[bytes]) -> None:
        if self._tlog is not None and frames:
            stamp = struct.pack(">Q", int(time.time() * 1e6))
            self._tlog.write(b"".join(stamp + f for f in frames))

    def close(self) -> None:
        """Close the transport and the tlog (idempotent)."""
        self.transport.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
