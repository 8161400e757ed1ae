"""Byte transports for MAVLink frames: UDP, TCP, serial (pyserial; a pty or a real port), in-memory.

A transport moves opaque chunks of bytes; framing, signing and logging live in
:mod:`mavlink_bridge.link`. ``datagram`` transports (UDP, memory) deliver chunks that each hold
whole frames, so a parser may drop what is left of a chunk; stream transports (serial, TCP) do
not (the link reassembles frames per source: :attr:`TcpTransport.source`).

URLs (pymavlink spelling): ``udpin:HOST:PORT`` listens and answers its peer,
``udpout:HOST:PORT`` sends to HOST:PORT, ``tcp:HOST:PORT`` connects to a TCP server,
``tcpin:HOST:PORT`` is one (accepting connections), ``serial:DEVICE:BAUD`` (or ``DEVICE:BAUD``)
opens a serial device. Every transport is a context manager; ``close`` is idempotent.

TCP server peers follow the UDP rule: every accepted connection is read (at most
:attr:`TcpTransport.max_connections`; the oldest unconfirmed one is closed for a newer one), but
data is sent only on the connection the link confirmed (a valid frame from the expected ids came
on it); a confirmed connection that closes unbinds, and the next confirmed one binds.

Peers (UDP): a listening socket does not answer whoever sent the last datagram. It remembers the
source of each datagram (:attr:`UdpTransport.source`) and answers an address only once the link
has confirmed it (``confirm_source``: the datagram held a frame that parsed, came from the
expected ids and, with signing on, verified; :mod:`mavlink_bridge.link`). A ``udpout`` socket
has its peer from the URL and drops datagrams from any other address, counted as
``wrong_address`` through ``on_reject`` (the link sets it). ``recv(0)`` costs one non-blocking
``recvfrom`` (no ``select``), so a link can drain a flood cheaply; ``recv(timeout)`` one ``poll``
on a prebuilt poll object, then that ``recvfrom``.

Busy wait (UDP, :attr:`UdpTransport.spin_s`, default 0 = off): ``recv(timeout)`` first retries the
non-blocking ``recvfrom`` for up to ``spin_s`` of wall clock, and only then blocks in ``poll``. A
datagram that arrives within the spin is read without the scheduler waking the process (on this
project's 2-core machine that halves a raw two-process ping-pong, 24 -> 12 us). Lockstep runs turn
it on (``helivs run``: 300 us on both ends), where each end waits about one step of the other;
real-time links leave it off: the spin would burn CPU every control period. A spin that comes
back empty (the peer was slower: on a busy machine it may be waiting for the CPU this spin holds)
makes the next waits block at once: 1 after a first empty spin, then twice as many plus one after
each further one in a row, at most :data:`SPIN_BACKOFF`; each spin that catches its datagram
halves that number again. A machine that stays busy soon spins once in ~100 waits; on an idle one
an odd slow step (the controller storing an image, a block of the trajectory written) costs one
blocked wait, not 100 (a sender into a blocked receiver pays its wake-up: a 167-byte ``sendto``
took 25.6 us against 5.6 us into a spinning one, measured 2026-12-17). A datagram the spin caught after it had
seen the socket empty sets :attr:`UdpTransport.idle_before`: nothing else was waiting behind it,
so the link need not look again (:meth:`mavlink_bridge.link.Link.drain`). The counts
:meth:`UdpTransport.busy_wait` returns go into the run's summary (``busy_wait``, both ends).
"""
from __future__ import annotations

import os
import queue
import select
import socket
import time
from typing import Protocol


#: most waits that block without spinning after spins that came back empty (module docstring)
SPIN_BACKOFF = 100


class TransportError(ValueError):
    """A transport URL or device that cannot be opened (bad URL, unknown host, a serial device
    that is missing or busy): the user's to fix."""


class PortBusyError(OSError):
    """A port that cannot be bound (in use, or not ours to bind): raised by :func:`bind_or_explain`."""


def bind_or_explain(sock: socket.socket, host: str, port: int, kind: str, purpose: str = "",
                    hint: str = "") -> None:
    """Bind ``sock`` to (host, port); if that fails, close it and raise an OSError naming the port.

    The message reads "{kind} port host:port[ for {purpose}] is busy (reason)[: {hint}]",
    e.g. kind "UDP", purpose "the JSON physics backend", hint a likely cause.
    """
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        what = f"{kind} port {host}:{port}" + (f" for {purpose}" if purpose else "")
        raise PortBusyError(exc.errno, f"{what} is busy ({exc.strerror})" + (f": {hint}" if hint else "")) from None

class Transport(Protocol):
    """What :class:`mavlink_bridge.link.Link` needs from a transport."""

    datagram: bool

    def send(self, data: bytes) -> None: ...

    def recv(self, timeout: float) -> bytes | None: ...

    def close(self) -> None: ...


class _Closing:
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class UdpTransport(_Closing):
    """MAVLink over UDP.

    Parameters
    ----------
    host, port : str, int
        Address to bind (``listen=True``; port 0 picks a free port, see :attr:`address`) or peer
        to send to (``listen=False``).
    listen : bool
        udpin (bind; answer the confirmed peer) or udpout (send to host:port, hear only it).
    """

    datagram = True
    max_datagram = 65535

    def __init__(self, host: str, port: int, listen: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._poller = select.poll()
        self._poller.register(self.sock, select.POLLIN)
        self.peer: tuple[str, int] | None = None
        if listen:
            bind_or_explain(self.sock, host, port, "UDP", "the MAVLink link")
        else:                      # bound by the first sendto; nothing can arrive before it
            try:
                self.peer = (socket.gethostbyname(host), port)
            except OSError as exc:
                self.sock.close()
                raise TransportError(f"udpout:{host}:{port}: unknown host ({exc})") from None
        self.listen = listen
        self.send_errors = 0
        #: source address of the datagram ``recv`` returned last
        self.source: tuple[str, int] | None = None
        #: (reason) -> None, set by the link: counts a datagram dropped here
        self.on_reject = None
        #: how many times the peer was (re)bound by a confirmed datagram
        self.peer_changes = 0
        #: datagrams read (from any address)
        self.datagrams_received = 0
        #: longest busy wait of ``recv(timeout)`` before it blocks, s (module docstring); 0 = none
        self.spin_s = 0.0
        self._spin_skip = 0        # waits left that block at once (after a spin that came empty)
        self._backoff = 0          # waits the next empty spin makes block: grows, decays (module docstring)
        #: the datagram ``recv`` returned last came in a spin that had seen the socket empty
        #: first (so no other datagram was waiting behind it); False for every other read
        self.idle_before = False
        #: busy waits (module docstring): spins that caught a datagram, spins that came back
        #: empty, waits that blocked at once because of the back-off
        self.spins_caught = self.spins_empty = self.waits_blocked = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def send(self, data: bytes) -> None:
        """Send one datagram; dropped while a listening socket has not heard a peer yet."""
        if self.peer is None:
            return
        try:
            self.sock.sendto(data, self.peer)
        except OSError:            # peer gone (ICMP unreachable) or buffer full: the link counts it
            self.send_errors += 1

    def recv(self, timeout: float) -> bytes | None:
        """One datagram, or None when none arrives within ``timeout`` s (0: do not wait).

        udpout: a datagram from another address than the peer is dropped and counted
        (``wrong_address``); ``b""`` is returned (something was read, nothing to parse).
        """
        got = None
        self.idle_before = False
        if self.spin_s > 0 and timeout > 0:
            if self._spin_skip:
                self._spin_skip -= 1
                self.waits_blocked += 1
            else:
                got = self._spin(min(self.spin_s, timeout))
                timeout -= min(self.spin_s, timeout)     # what is left of it for the blocking wait
                if got is None:
                    self.spins_empty += 1
                    self._backoff = self._spin_skip = min(2 * self._backoff + 1, SPIN_BACKOFF)
                    if timeout <= 0:
                        return None
                else:
                    self.spins_caught += 1
                    self._backoff //= 2
        if got is None:
            if timeout > 0 and not self._poller.poll(timeout * 1e3):
                return None
            try:
                got = self.sock.recvfrom(self.max_datagram, socket.MSG_DONTWAIT)
            except OSError:            # nothing waiting (BlockingIOError), or an ICMP error
                return None
        data, addr = got
        self.datagrams_received += 1
        if not self.listen and addr != self.peer:
            if self.on_reject is not None:
                self.on_reject("wrong_address")
            return b""
        self.source = addr
        return data

    def busy_wait(self) -> dict | None:
        """How the busy waits went (JSON-ready): ``spin_s`` and the counts of spins that caught
        their datagram, spins that came back empty and waits that blocked at once (back-off);
        None when the busy wait is off."""
        if self.spin_s <= 0:
            return None
        return {"spin_s": self.spin_s, "caught": self.spins_caught, "empty": self.spins_empty,
                "blocked": self.waits_blocked}

    def _spin(self, duration: float):
        """Non-blocking ``recvfrom`` retried for up to ``duration`` s: (data, address) or None
        (nothing came; the caller then blocks in ``poll`` for the rest of its timeout). Sets
        :attr:`idle_before` when the datagram came after a look that found the socket empty."""
        end = time.perf_counter() + duration
        recvfrom, size, flags = self.sock.recvfrom, self.max_datagram, socket.MSG_DONTWAIT
        try:
            return recvfrom(size, flags)
        except BlockingIOError:
            pass
        except OSError:
            return None
        while True:
            try:
                got = recvfrom(size, flags)
                self.idle_before = True
                return got
            except BlockingIOError:
                if time.perf_counter() >= end:
                    return None
            except OSError:        # an ICMP error: let the blocking path see the next datagram
                return None

    def confirm_source(self, addr: tuple[str, int] | None = None) -> None:
        """The datagram last returned (or from ``addr``) came from our peer: answer it from now on."""
        addr = self.source if addr is None else addr
        if self.listen and addr is not None and addr != self.peer:
            self.peer = addr
            self.peer_changes += 1

    def close(self) -> None:
        self.sock.close()


class FdTransport(_Closing):
    """A byte stream on a file descriptor (the master side of a pty). Owns and closes ``fd``.

    ``write_timeout_s``: None (default) waits until every byte is written (flow control: a
    lockstep run never loses a byte); a number gives up after that long with the pty buffer full
    (nobody reading the other end, as a UART whose receiver is gone), drops the rest of the chunk
    and counts it in ``send_errors`` / ``dropped_bytes``.
    """

    datagram = False

    def __init__(self, fd: int, write_timeout_s: float | None = None):
        self.fd = fd
        os.set_blocking(fd, False)
        self.send_errors = 0
        self.dropped_bytes = 0
        self.write_timeout_s = write_timeout_s

    def send(self, data: bytes) -> None:
        view = memoryview(data)
        give_up = None if self.write_timeout_s is None else time.monotonic() + self.write_timeout_s
        while view:
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                if give_up is not None and time.monotonic() >= give_up:
                    self.send_errors += 1
                    self.dropped_bytes += len(view)
                    return
                select.select([], [self.fd], [], 1.0 if give_up is None else give_up - time.monotonic())
            except OSError:
                self.send_errors += 1
                return

    def recv(self, timeout: float) -> bytes | None:
        if self.fd < 0 or not select.select([self.fd], [], [], max(timeout, 0.0))[0]:
            return None
        try:
            return os.read(self.fd, 65536) or None
        except (BlockingIOError, OSError):
            return None

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class SerialTransport(_Closing):
    """A serial device through pyserial (a real port or a pty slave such as /dev/pts/3).

    Parameters
    ----------
    device : str
    baud : int
        Bit rate, bit/s (a pty ignores it).
    """

    datagram = False

    def __init__(self, device: str, baud: int):
        try:
            import serial
        except ImportError as exc:
            raise RuntimeError("the serial transport needs pyserial (pip install pyserial)") from exc
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=1.0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TransportError(f"serial:{device}:{baud}: cannot open the device ({exc})") from None
        self.send_errors = 0

    def send(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except Exception:  # noqa: BLE001 - pyserial raises SerialException/SerialTimeoutException/OSError
            self.send_errors += 1

    def recv(self, timeout: float) -> bytes | None:
        if not select.select([self.port.fileno()], [], [], max(timeout, 0.0))[0]:
            return None
        try:
            return self.port.read(self.port.in_waiting or 1) or None
        except Exception:  # noqa: BLE001 - device vanished: nothing to read
            return None

    def close(self) -> None:
        self.port.close()


class MemoryTransport(_Closing):
    """One end of an in-process pipe pair (tests; the ``memory`` transport). Thread-safe."""

    datagram = True

    def __init__(self, rx: queue.SimpleQueue, tx: queue.SimpleQueue):
        self._rx, self._tx = rx, tx
        self.closed = False
        self.send_errors = 0

    @classmethod
    def pair(cls) -> tuple["MemoryTransport", "MemoryTransport"]:
        """Two connected endpoints."""
        a, b = queue.SimpleQueue(), queue.SimpleQueue()
        return cls(a, b), cls(b, a)

    def send(self, data: bytes) -> None:
        if not self.closed:
            self._tx.put(bytes(data))

    def recv(self, timeout: float) -> bytes | None:
        try:
            return self._rx.get(timeout=max(timeout, 0.0)) if timeout > 0 else self._rx.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed = True


class TcpTransport(_Closing):
    """MAVLink over TCP: a client (``listen=False``: connects to host:port) or a server
    (``listen=True``: binds host:port, port 0 picks one, see :attr:`address`).

    ``write_timeout_s``: None waits until a chunk is written whole (flow control, as a pty: a
    lockstep run never loses a byte); a number gives up on a chunk not started within that long
    (the peer's buffer full: counted in ``send_errors`` / ``dropped_bytes``; a chunk once started
    is finished, so the stream stays framed). A client whose connection is lost does not
    reconnect (``disconnects`` counts it); a server accepts new connections at any time.
    """

    datagram = False
    max_connections = 8
    connect_timeout_s = 5.0

    def __init__(self, host: str, port: int, listen: bool, write_timeout_s: float | None = None):
        self.listen = listen
        self.write_timeout_s = write_timeout_s
        self.conns: dict[tuple, socket.socket] = {}
        self.peer: tuple | None = None
        self.source: tuple | None = None
        self.server: socket.socket | None = None
        self.send_errors = self.dropped_bytes = self.disconnects = 0
        self.peer_changes = 0
        self.connections_accepted = 0
        #: (source) -> None, set by the link: a connection is gone (its partial frame with it)
        self.on_stream_closed = None
        if listen:
            self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            bind_or_explain(self.server, host, port, "TCP", "the MAVLink link")
            self.server.listen(self.max_connections)
            self.server.setblocking(False)
        else:
            try:
                sock = socket.create_connection((host, port), timeout=self.connect_timeout_s)
            except OSError as exc:
                raise OSError(exc.errno, f"cannot connect to TCP {host}:{port} ({exc.strerror or exc})") from None
            self._add(sock)
            self.peer = sock.getpeername()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) of a server; the local address of a client."""
        if self.server is not None:
            return self.server.getsockname()
        return next(iter(self.conns.values())).getsockname() if self.conns else ("", 0)

    def _add(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conns[sock.getpeername()] = sock

    def _drop(self, addr: tuple) -> None:
        sock = self.conns.pop(addr, None)
        if sock is not None:
            sock.close()
            self.disconnects += 1
        if addr == self.peer and self.listen:
            self.peer = None
        if self.on_stream_closed is not None:
            self.on_stream_closed(addr)

    def _accept(self) -> None:
        if self.server is None:
            return
        while True:
            try:
                sock, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.connections_accepted += 1
            if len(self.conns) >= self.max_connections:      # make room: the oldest unconfirmed one
                old = next((a for a in self.conns if a != self.peer), None)
                if old is None:
                    sock.close()
                    continue
                self._drop(old)
            try:
                self._add(sock)
            except OSError:
                sock.close()

    def _read_any(self) -> bytes | None:
        for addr in list(self.conns):
            sock = self.conns[addr]
            try:
                data = sock.recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop(addr)
                continue
            if not data:
                self._drop(addr)
                continue
            self.conns[addr] = self.conns.pop(addr)          # round robin: served last next time
            self.source = addr
            return data
        return None

    def recv(self, timeout: float) -> bytes | None:
        """Bytes from one connection (:attr:`source` says which), or None within ``timeout`` s."""
        self._accept()
        data = self._read_any()
        if data is not None or timeout <= 0:
            return data
        socks = list(self.conns.values()) + ([self.server] if self.server is not None else [])
        if not socks:
            time.sleep(timeout)
            return None
        if not select.select(socks, [], [], timeout)[0]:
            return None
        self._accept()
        data = self._read_any()
        return b"" if data is None else data

    def confirm_source(self, addr: tuple | None = None) -> None:
        """The bytes last returned (or from ``addr``) came from our peer: send on that connection."""
        addr = self.source if addr is None else addr
        if self.listen and addr is not None and addr != self.peer and addr in self.conns:
            self.peer = addr
            self.peer_changes += 1

    def send(self, data: bytes) -> None:
        """Write a chunk on the peer's connection (dropped while there is none)."""
        sock = self.conns.get(self.peer) if self.peer is not None else None
        if sock is None:
            return
        view = memoryview(data)
        started = False
        give_up = None if self.write_timeout_s is None else time.monotonic() + self.write_timeout_s
        while view:
            try:
                n = sock.send(view, socket.MSG_DONTWAIT | getattr(socket, "MSG_NOSIGNAL", 0))
                view, started = view[n:], True
                continue
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self.send_errors += 1
                self._drop(self.peer)
                return
            if not started and give_up is not None and time.monotonic() >= give_up:
                self.send_errors += 1
                self.dropped_bytes += len(view)
                return
            wait = 1.0 if give_up is None or started else max(give_up - time.monotonic(), 0.0)
            select.select([], [sock], [], wait)

    def close(self) -> None:
        for addr in list(self.conns):
            self.conns.pop(addr).close()
        if self.server is not None:
            self.server.close()
            self.server = None


def open_transport(url: str, write_timeout_s: float | None = None) -> Transport:
    """Open a transport from a URL (see module docstring); TransportError for a bad URL or a
    device that cannot be opened, PortBusyError for a port that cannot be bound.
    ``write_timeout_s`` applies to TCP (see :class:`TcpTransport`; the observer output uses 0:
    never wait for a slow GCS)."""
    scheme, _, rest = url.partition(":")
    if scheme in ("udpin", "udp", "udpout"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535 or (scheme == "udpout" and int(port) == 0):
            raise TransportError(f"bad UDP URL {url!r}: want udpin:HOST:PORT or udpout:HOST:PORT "
                                 f"(PORT 1..65535; 0 = any free port for udpin)")
        try:
            return UdpTransport(host, int(port), listen=scheme != "udpout")
        except PortBusyError:
            raise
        except OSError as exc:
            raise TransportError(f"{url}: cannot open ({exc.strerror or exc})") from None
    if scheme in ("tcp", "tcpin"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535 or (scheme == "tcp" and int(port) == 0):
            raise TransportError(f"bad TCP URL {url!r}: want tcp:HOST:PORT or tcpin:HOST:PORT "
                                 f"(PORT 1..65535; 0 = any free port for tcpin)")
        try:
            return TcpTransport(host, int(port), listen=scheme == "tcpin", write_timeout_s=write_timeout_s)
        except PortBusyError:
            raise
        except OSError as exc:
            raise TransportError(f"{url}: cannot open ({exc.strerror or exc})") from None
    if scheme == "serial":
        url = rest
    device, _, baud = url.rpartition(":")
    if device.startswith("/dev/") or device.upper().startswith("COM"):
        if not baud.isdigit() or int(baud) <= 0:
            raise TransportError(f"bad serial URL {url!r}: want serial:DEVICE:BAUD")
        return SerialTransport(device, int(baud))
    raise TransportError(f"unknown transport URL {url!r} (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                         f"tcpin:HOST:PORT, serial:DEVICE:BAUD)")
