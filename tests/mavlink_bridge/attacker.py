"""A second sender on 127.0.0.1 for the security tests and benchmarks/bench_flood.py: hostile
frames built with pymavlink (never by hand), raw IPv4/UDP datagrams with a forged source address,
and a flood process.

``python -m tests.mavlink_bridge.attacker PAYLOADS PORT RATE SECONDS`` sends the datagrams
pickled in file PAYLOADS (a list of bytes, cycled) to 127.0.0.1:PORT at RATE datagrams/s for
SECONDS s of wall clock (paced in 1 ms slices, so the rate holds on average even when a slice is
late) and prints ``{"sent": N, "wall_s": T}`` as JSON.
"""
from __future__ import annotations

import json
import os
import pickle
import random
import socket
import struct
import sys
import time

import numpy as np

from controller.types import Command
from mavlink_bridge import codec
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport

mav = codec.mav
LIMITS = codec.SetpointLimits()
#: in-range setpoints a hijacker would like the FMU to fly (issue 13: 60 N, tau +-5)
HIJACK = Command(60.0, np.array([5.0, -5.0, 5.0]), np.zeros(3))


def frames(ids: tuple[int, int], *msgs, key: bytes | None = None, mavlink1: bool = False,
           timestamp: int | None = None) -> list[bytes]:
    """The frames a sender with (system, component) ``ids`` (signing with ``key``) puts on the
    wire for ``msgs``; one frame per message."""
    link = Link(MemoryTransport.pair()[0], LinkConfig(*ids, key))
    if timestamp is not None:
        link.mav.signing.timestamp = timestamp
    out = []
    for m in msgs:
        if mavlink1:
            link.mav.send(m, force_mavlink1=True)
        else:
            link.mav.send(m)
        out.extend(link._out.frames)
        link._out.frames = []
    return out


def setpoint(stamp_usec: int, cmd: Command = HIJACK, target=(1, 1)):
    return codec.setpoint_message(cmd, stamp_usec, "torque", LIMITS, target)


def junk(n: int, seed: int = 0) -> list[bytes]:
    """``n`` datagrams of garbage: 1 byte, random bytes of 2..1400 bytes (with frame markers in
    them), and cut-off frames."""
    rng = random.Random(seed)
    hb = frames((1, 191), codec.heartbeat("controller"))[0]
    out = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            out.append(bytes((rng.randrange(256),)))
        elif kind == 1:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(2, 1400))))
        else:
            out.append(hb[:rng.randrange(1, len(hb))])
    return out


def stranger_frames(stamps=range(0, 10_000_000, 2000)) -> list[bytes]:
    """Valid frames from ids that are not the controller's: in-range setpoints from (7, 191) and
    (1, 99), HEARTBEATs of a GCS (255, 190), MAVLink 1 setpoints with the controller's ids."""
    out = []
    for i, s in enumerate(stamps):
        if i % 4 == 0:
            out += frames((7, 191), setpoint(s))
        elif i % 4 == 1:
            out += frames((1, 99), setpoint(s))
        elif i % 4 == 2:
            out += frames((255, 190), codec.heartbeat("controller"))
        else:
            out += frames((1, 191), mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), mavlink1=True)
        if len(out) >= 400:
            break
    return out


def raw_socket() -> socket.socket | None:
    """A raw IPv4 socket (IP header included), or None without the privilege (CAP_NET_RAW)."""
    try:
        return socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    except PermissionError:
        return None


def send_forged(raw: socket.socket, src: tuple[str, int], dst: tuple[str, int], payload: bytes) -> None:
    """Send ``payload`` as a UDP datagram that claims to come from ``src`` (forged address)."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload      # checksum 0: none
    total = 20 + len(udp)
    hdr = struct.pack("!BBHHHBBH4s4s", 0x45, 0, total, random.randrange(65536), 0, 64,
                      socket.IPPROTO_UDP, 0, socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    csum = _ip_checksum(hdr)
    hdr = hdr[:10] + struct.pack("!H", csum) + hdr[12:]
    raw.sendto(hdr + udp, (dst[0], 0))


def _ip_checksum(b: bytes) -> int:
    s = sum(struct.unpack(f"!{len(b) // 2}H", b))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


def flood(payloads: list[bytes], port: int, rate: float, seconds: float) -> dict:
    """Send ``payloads`` (cycled) to 127.0.0.1:``port`` at ``rate`` datagrams/s for ``seconds``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    dst = ("127.0.0.1", port)
    n, sent, errors = len(payloads), 0, 0
    t0 = time.perf_counter()
    end = t0 + seconds
    while (now := time.perf_counter()) < end:
        due = int((now - t0) * rate)
        while sent < due:
            try:
                sock.sendto(payloads[sent % n], dst)
            except OSError:
                errors += 1
            sent += 1
        time.sleep(0.001)
    return {"sent": sent, "errors": errors, "wall_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    path, port, rate, seconds = (argv or sys.argv[1:])[:4]
    with open(path, "rb") as f:
        payloads = pickle.load(f)
    os.nice(0)
    print(json.dumps(flood(payloads, int(port), float(rate), float(seconds))), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
