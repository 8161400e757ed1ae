"""The control loop's per-step MAVLink work in compiled code: the state and reply datagrams
(:data:`mavlink_bridge.codec.STATE_GROUP`, :data:`~mavlink_bridge.codec.REPLY_GROUPS`) read,
judged and packed by numba-compiled functions (the switch of :mod:`controller.jit`), unsigned
links only.

Why: the ``struct`` path of :class:`mavlink_bridge.wire.FrameGroup` costs the loop a few dozen
small Python operations per datagram (slices, CRC calls, tuples, judges, the packed measurement);
here each datagram is one call. What: four readers and writers, each a twin of the reference
path for the **usual** case only, that declines (returns None) for anything else, which then goes
the reference way and is judged and counted there, by name:

- :class:`StateReader` (controller): a state datagram -> the packed measurement z (15,) and the
  three stamps, when :meth:`FrameGroup.unpack` would take it,
  :func:`codec.state_values_problem`'s one-pass check passes (one visible feature, every value
  finite and in range) and its three stamps are within the node's state window.
- :class:`ReplyWriter` (controller, torque mode): the Command and ``trace()`` answering a state
  -> the reply datagram :meth:`FrameGroup.pack` writes for ``codec.setpoint_fields`` +
  ``diagnostics_fields``, when the command is finite throughout (else the node's own check
  refuses to send it).
- :class:`ReplyReader` (plant, torque mode): a reply datagram -> its setpoint and diagnostics,
  when ``codec.reply_values`` finds nothing wrong with either (target, finite, in range; no
  infinite diagnostic, no negative norm).
- :class:`StateWriter` (plant): the FMU's output vector at t -> the state datagram of
  ``codec.state_fields`` (one feature point); with ``nominal=True`` only for a state that
  ``run_core.direct.divergence_reason`` and the view watch pass (the plant node then publishes
  before it judges).

Nothing here is typed per field: every offset, type and position comes from the groups' tables
(mavgen's output, through :mod:`mavlink_bridge.wire`) as integer *plans* passed to the compiled
functions, so the machine code does not depend on the dialect. A value a ``struct`` call would
refuse (an int out of its type's range, a finite float beyond float32's) and a payload ending in
a zero byte (MAVLink 2 would cut it) make a writer decline, as ``FrameGroup.pack`` does.
``tests/mavlink_bridge/test_loopjit.py`` checks every reader and writer against the reference
path and pymavlink, byte for byte, with random, extreme and malformed input.
"""
from __future__ import annotations

import re
import struct

import numpy as np

from numba.core.errors import TypingError

from controller.jit import njit
from controller.types import Command
from mavlink_bridge import codec, wire
from run_core.direct import ATTITUDE_LIMIT_RAD, STATE_NAMES

#: ``struct`` type characters of the loop's messages -> the plans' type codes (unsigned ints of
#: 1, 2, 4, 8 bytes; float32; float64)
_KIND = {"B": 0, "H": 1, "I": 2, "Q": 3, "f": 4, "d": 5}
_WIDTH = (1, 2, 4, 8, 4, 8)
_EXACT = 2.0 ** 53        # ints beyond this are not exact in a float64 value: decline


def group_plan(group: wire.FrameGroup) -> np.ndarray:
    """The integer plan of an unsigned ``group`` chunk: [n_frames, n_values, chunk size, then
    per frame (start, payload size, message id, CRC_EXTRA), then per value in
    :meth:`FrameGroup.unpack` order (offset in the chunk, type code)]."""
    frames, values = [], []
    for w, (a, e) in zip(group.wires, group._spans):
        frames += [a, w._size, w.msg_id, w.crc_extra[0]]
        off = a + 10
        for count, ch in re.findall(r"(\d*)([a-zA-Z])", w._struct.format.lstrip("<")):
            for _ in range(int(count or 1)):
                values += [off, _KIND[ch]]
                off += struct.calcsize("<" + ch)
        if off != e:
            raise ValueError(f"{w.cls.msgname}: the plan does not cover its payload")
    n_values = len(values) // 2
    if n_values != len(group._unpackers[False].unpack(bytes(group.size(False)))):
        raise ValueError("plan and struct disagree on the number of values")
    return np.array([len(group.wires), n_values, group.size(False), *frames, *values], np.int64)


# --- compiled: the generic frame work ------------------------------------------------------
@njit
def _crc(buf, a, e, extra):
    """CRC-16/MCRF4XX of buf[a:e] followed by the byte ``extra`` (MAVLink's checksum)."""
    c = 0xFFFF
    for i in range(a, e + 1):
        b = extra if i == e else int(buf[i])
        t = (b ^ (c & 0xFF)) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        c = ((c >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return c


@njit
def _scratch():
    """One uint32 and one uint64 cell, and their float32 / float64 views (bit casts)."""
    u4 = np.empty(1, np.uint32)
    u8 = np.empty(1, np.uint64)
    return u4, u8, u4.view(np.float32), u8.view(np.float64)


@njit
def _value_at(plan, nf, j):
    """(offset in the chunk, type code) of the j-th value of a plan with ``nf`` frames."""
    base = 3 + 4 * nf + 2 * j
    return plan[base], plan[base + 1]


@njit
def _read(chunk, plan, src, comp, out):
    """FrameGroup.unpack of an unsigned chunk into ``out`` (float64, the values in order); False
    where it returns None, and for an integer beyond 2**53 (not exact in a float64)."""
    nf, nv, size = plan[0], plan[1], plan[2]
    if len(chunk) != size:
        return False
    for k in range(nf):
        a, n, mid, extra = plan[3 + 4 * k], plan[4 + 4 * k], plan[5 + 4 * k], plan[6 + 4 * k]
        if chunk[a] != 253 or chunk[a + 1] != n or chunk[a + 2] != 0:
            return False
        if src >= 0 and (chunk[a + 5] != src or chunk[a + 6] != comp):
            return False
        if chunk[a + 7] != (mid & 0xFF) or chunk[a + 8] != ((mid >> 8) & 0xFF) or chunk[a + 9] != (mid >> 16):
            return False
        e = a + 10 + n
        if _crc(chunk, a + 1, e, extra) != (chunk[e] | (chunk[e + 1] << 8)):
            return False
    u4, u8, f4, f8 = _scratch()
    for j in range(nv):
        off, kind = _value_at(plan, nf, j)
        width = 4 if kind == 4 else (8 if kind == 5 else 1 << kind)
        u = np.uint64(0)
        for i in range(width):
            u |= np.uint64(chunk[off + i]) << np.uint64(8 * i)
        if kind == 4:
            u4[0] = np.uint32(u)
            out[j] = np.float64(f4[0])
        elif kind == 5:
            u8[0] = u
            out[j] = f8[0]
        elif u > np.uint64(9007199254740992):
            return False
        else:
            out[j] = np.float64(u)
    return True


@njit
def _write(buf, plan, seq, src, comp, vals):
    """FrameGroup.pack of an unsigned chunk from ``vals`` (float64, the values in order) into
    ``buf``; False (``buf`` garbage) where ``struct`` would refuse a value or a payload ends in
    a zero byte."""
    nf, nv = plan[0], plan[1]
    u4, u8, f4, f8 = _scratch()
    for j in range(nv):
        off, kind = _value_at(plan, nf, j)
        x = vals[j]
        if kind == 4:
            f4[0] = np.float32(x)
            if np.isinf(f4[0]) and np.isfinite(x):          # struct: "float too large to pack"
                return False
            u = np.uint64(u4[0])
            width = 4
        elif kind == 5:
            f8[0] = x
            u = u8[0]
            width = 8
        else:
            width = 1 << kind
            if not (x >= 0.0 and x == np.floor(x) and x < 2.0 ** (8 * width) and x <= 9007199254740992.0):
                return False                                  # struct refuses it (or not exact)
            u = np.uint64(x)
        for i in range(width):
            buf[off + i] = np.uint8((u >> np.uint64(8 * i)) & np.uint64(0xFF))
    for k in range(nf):
        a, n, mid, extra = plan[3 + 4 * k], plan[4 + 4 * k], plan[5 + 4 * k], plan[6 + 4 * k]
        if buf[a + 9 + n] == 0:                            # MAVLink 2 would cut the trailing zero
            return False
        buf[a], buf[a + 1], buf[a + 2], buf[a + 3] = 253, n, 0, 0
        buf[a + 4], buf[a + 5], buf[a + 6] = (seq + k) & 0xFF, src, comp
        buf[a + 7], buf[a + 8], buf[a + 9] = mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16
        e = a + 10 + n
        c = _crc(buf, a + 1, e, extra)
        buf[e], buf[e + 1] = c & 0xFF, c >> 8
    return True


# --- compiled: the loop's three calls ---------------------------------------------------------
@njit
def _take_state(chunk, plan, src, comp, pos, maxima, window_us, vals, out):
    """Controller: a state chunk -> out[0:15] = the packed measurement z (MEASUREMENT_LAYOUT),
    out[15:18] = the stamps of ATTITUDE, LOCAL_POSITION_NED, IMAGE_FEATURES [us]; False to
    decline, also when LOCAL_POSITION_NED's or IMAGE_FEATURES' stamp is ``window_us`` or more
    from ATTITUDE's. ``pos``: positions in the values of the 14 measured ones
    (``codec._MEASURED``), of count, visible, and of the three times (ms, ms, us)."""
    if not _read(chunk, plan, src, comp, vals):
        return False
    if vals[pos[14]] != 1.0 or (np.int64(vals[pos[15]]) & 1) == 0:
        return False
    for i in range(14):
        x = vals[pos[i]]
        if not abs(x) <= maxima[i]:                        # NaN fails too
            return False
        out[i] = x
    out[14] = 1.0
    out[15] = vals[pos[16]] * 1000.0
    out[16] = vals[pos[17]] * 1000.0
    out[17] = vals[pos[18]]
    return abs(out[16] - out[15]) < window_us and abs(out[17] - out[15]) < window_us


@njit
def _put_reply(buf, plan, seq, src, comp, vals, pos, stamp, u, tau, rates, diag):
    """Controller: the reply chunk of one step into ``buf``: at the positions ``pos`` the stamp,
    u, tau (3,), the stamp again and the four diagnostics (the rest as ``vals`` holds it); False
    when u, tau or the rates (3,) are not all finite (the node's check then names it)."""
    if not np.isfinite(u):
        return False
    for i in range(3):
        if not (np.isfinite(tau[i]) and np.isfinite(rates[i])):
            return False
    vals[pos[0]] = stamp
    vals[pos[1]] = u
    vals[pos[2]] = tau[0]
    vals[pos[3]] = tau[1]
    vals[pos[4]] = tau[2]
    vals[pos[5]] = stamp
    for i in range(4):
        vals[pos[6 + i]] = diag[i]
    return _write(buf, plan, seq, src, comp, vals)


@njit
def _take_torque_reply(chunk, plan, src, comp, pos, lim, us0, us1, vals, out):
    """Plant, torque mode: a reply chunk -> out = (time_usec, thrust, tau (3), the diagnostics'
    time_usec, theta_hat_norm, e_norm, e1 (2)) when ``codec.reply_values`` would find nothing
    wrong with either message; False to decline. ``pos``: the positions of those ten values,
    then of target_system, target_component; ``lim``: thrust_max_n, tau_max (3)."""
    if not _read(chunk, plan, src, comp, vals):
        return False
    if vals[pos[10]] != us0 or vals[pos[11]] != us1:
        return False
    for i in range(10):
        out[i] = vals[pos[i]]
    for i in range(1, 5):
        if not np.isfinite(out[i]):
            return False
    if not (out[1] >= 0.0 and out[1] <= lim[0]):
        return False
    for i in range(3):
        if abs(out[2 + i]) > lim[1 + i]:
            return False
    for i in range(6, 10):
        if np.isinf(out[i]):
            return False
    return not (out[6] < 0.0 or out[7] < 0.0)


@njit
def _put_state(buf, plan, seq, src, comp, vals, y, ymap, tpos, ms, usec, nominal, chk, att_max):
    """Plant: the state chunk of one step from the output vector ``y``: vals[ymap[2i]] =
    y[ymap[2i + 1]]; the times (``tpos[0:3]``: positions of the two time_boot_ms and of
    time_usec) ``ms``, ``ms``, ``usec``; the visible bit (position ``tpos[3]``) from y[tpos[4]].
    With ``nominal``, False unless the state is nominal: y[chk] (the plant state, STATE_NAMES
    order) all finite, |roll| and |pitch| (its entries 6 and 7, as in
    ``run_core.direct.packed_divergence_reason``) <= ``att_max`` [rad], the feature visible
    (``divergence_reason`` None, ``ViewWatch`` without a word)."""
    if nominal:
        if not y[tpos[4]] > 0.5:
            return False
        for i in range(12):
            if not np.isfinite(y[chk[i]]):
                return False
        if not (abs(y[chk[6]]) <= att_max and abs(y[chk[7]]) <= att_max):
            return False
    for i in range(len(ymap) // 2):
        vals[ymap[2 * i]] = y[ymap[2 * i + 1]]
    vals[tpos[0]] = ms
    vals[tpos[1]] = ms
    vals[tpos[2]] = usec
    vals[tpos[3]] = 1.0 if y[tpos[4]] > 0.5 else 0.0
    return _write(buf, plan, seq, src, comp, vals)


# --- the loop's objects --------------------------------------------------------------------
def _flat(parts) -> list:
    """The flat values (FrameGroup.unpack's order) of (MessageWire, values) parts."""
    out = []
    for w, values in parts:
        out += w._flatten(*values)
    return out


class _Group:
    """A group's plan and buffers; :meth:`_sent` advances ``mavlink`` as FrameGroup.pack does."""

    def __init__(self, group: wire.FrameGroup):
        self.group = group
        self.plan = group_plan(group)
        self.vals = np.zeros(self.plan[1])
        self.buf = np.zeros(group.size(False), np.uint8)
        self._n = len(group.wires)

    def warm_up(self) -> None:
        """Load (or compile: ~1-3 s cold, once per machine) the machine code now, not at the
        first datagram of a run."""
        raise NotImplementedError

    def _sent(self, mavlink) -> bytes:
        chunk = self.buf.tobytes()
        mavlink.seq = (mavlink.seq + self._n) % 256
        mavlink.total_packets_sent += self._n
        mavlink.total_bytes_sent += len(chunk)
        return chunk


class StateReader(_Group):
    """Controller: a state datagram -> (z, stamps) (module docstring).

    Parameters
    ----------
    limits : codec.StateLimits
    source : (int, int)
        The (system, component) every frame must come from.
    window_us : float
        Largest stamp difference within one state, us (the controller node's
        ``state_window_s``): a state whose stamps differ by this much or more is declined.
    """

    def __init__(self, limits: codec.StateLimits, source: tuple[int, int], window_us: float = np.inf):
        super().__init__(codec.STATE_GROUP)
        self.window_us = float(window_us)
        self.pos = np.array([*codec._MEASURED(range(self.plan[1])), codec._COUNT, codec._VISIBLE,
                             codec._T_ATT, codec._T_POS, codec._T_FEAT], np.int64)
        self.maxima = np.array(limits.state_maxima, float)
        self.src, self.comp = int(source[0]), int(source[1])

    def warm_up(self) -> None:
        self.read(bytes(self.group.size(False)))

    def read(self, chunk: bytes) -> np.ndarray | None:
        """A new (18,) array: z (15,) in MEASUREMENT_LAYOUT order, then the three stamps [us];
        None to decline (the reference path judges the chunk)."""
        out = np.empty(18)
        if _take_state(chunk, self.plan, self.src, self.comp, self.pos, self.maxima, self.window_us, self.vals, out):
            return out
        return None


class ReplyWriter(_Group):
    """Controller: one step's answer -> the reply datagram (module docstring), torque mode.

    Parameters
    ----------
    target : (int, int)
        The vehicle's (system, component), the setpoint's target.

    Notes
    -----
    Which value goes where is read off the reference functions themselves: ``setpoint_fields``
    and ``diagnostics_fields`` are called once on distinct marker values and the positions of
    the markers in the flat values are the plan's (the rest, e.g. the target ids, is kept).
    """

    def __init__(self, target: tuple[int, int]):
        super().__init__(codec.REPLY_GROUPS["torque"])
        stamp, m = 987654321, [0.5 + i for i in range(8)]          # markers (exact in float32)
        cmd = Command(m[0], np.array(m[1:4]), np.full(3, np.nan))
        parts = (codec.setpoint_fields(cmd, stamp, "torque", codec.SetpointLimits(), target),
                 codec.diagnostics_fields(tuple(m[4:8]), stamp))
        flat = _flat(parts)
        stamps = [j for j, x in enumerate(flat) if x == stamp]
        self.pos = np.array([stamps[0], *(flat.index(x) for x in m[:4]), stamps[1],
                             *(flat.index(x) for x in m[4:])], np.int64)
        self.vals[:] = flat
        #: set when the arguments of a call could not be typed (then the writer always declines)
        self.untyped = False

    def warm_up(self) -> None:
        _put_reply(self.buf, self.plan, 0, 1, 1, self.vals, self.pos, 0, 0.0, np.zeros(3), np.zeros(3), (0.0,) * 4)

    def pack(self, mavlink, stamp: int, u: float, tau, rates, diag: tuple) -> bytes | None:
        """The chunk of THRUST_TORQUE_SETPOINT(stamp, u, tau) + IBVS_DIAGNOSTICS(stamp, diag) of
        a command (u [N], tau (3,) [N], rates (3,) [rad/s]: a Command's) that is finite
        throughout; advances ``mavlink`` as FrameGroup.pack does; None (nothing advanced) to
        decline."""
        if stamp > _EXACT or self.untyped:  # not exact as a float64 / arguments it cannot take
            return None
        try:
            done = _put_reply(self.buf, self.plan, mavlink.seq, mavlink.srcSystem, mavlink.srcComponent,
                              self.vals, self.pos, stamp, u, tau, rates, diag)
        except TypingError:                  # e.g. a plug-in's trace() with an int in it: the struct
            self.untyped = True              # path from now on (no compile attempt per step)
            return None
        if not done:
            return None
        return self._sent(mavlink)


class ReplyReader(_Group):
    """Plant, torque mode: a reply datagram -> its setpoint and diagnostics (module docstring).

    Parameters
    ----------
    limits : codec.SetpointLimits
    us : (int, int)
        The vehicle's (system, component): the setpoint's target.
    source : (int, int)
        The controller's (system, component), the sender of every frame.
    """

    def __init__(self, limits: codec.SetpointLimits, us: tuple[int, int], source: tuple[int, int]):
        g = codec.REPLY_GROUPS["torque"]
        super().__init__(g)
        tau = g.at(0, "tau")
        self.pos = np.array([g.at(0, "time_usec"), g.at(0, "thrust"), tau, tau + 1, tau + 2,
                             g.at(1, "time_usec"), g.at(1, "theta_hat_norm"), g.at(1, "e_norm"),
                             g.at(1, "e1"), g.at(1, "e1") + 1,
                             g.at(0, "target_system"), g.at(0, "target_component")], np.int64)
        self.lim = np.array([limits.thrust_max_n, *limits.tau_max], float)
        self.us, self.src, self.comp = (int(us[0]), int(us[1])), int(source[0]), int(source[1])

    def warm_up(self) -> None:
        self.read(bytes(self.group.size(False)))

    def read(self, chunk: bytes) -> np.ndarray | None:
        """A new (10,) array: THRUST_TORQUE_SETPOINT's time_usec, thrust [N], tau (3) [N], then
        IBVS_DIAGNOSTICS' time_usec, theta_hat_norm, e_norm, e1 (2); None to decline (the
        reference path judges the chunk and names what is wrong)."""
        out = np.empty(10)
        if _take_torque_reply(chunk, self.plan, self.src, self.comp, self.pos, self.lim, self.us[0],
                              self.us[1], self.vals, out):
            return out
        return None


class StateWriter(_Group):
    """Plant: the output vector at t -> the state datagram (module docstring).

    Parameters
    ----------
    names : sequence of str
        The output vector's names (``fmu_plant.Plant.output_vector_names``).

    Notes
    -----
    As :class:`ReplyWriter`, the plan is read off ``codec.state_fields`` called on marker
    values (each output its own, the times t = 0.123456 s: 123 ms, 123456 us; ``visible`` from
    the one value that moves when it goes from 1 to 0).
    """

    def __init__(self, names):
        super().__init__(codec.STATE_GROUP)
        probe = {n: 1000.5 + i for i, n in enumerate(names)}
        seen = _flat(codec.state_fields({**probe, "visible": 1.0}, 0.123456))
        hidden = _flat(codec.state_fields({**probe, "visible": 0.0}, 0.123456))
        where = {x: j for j, x in enumerate(seen)}
        self.ymap = np.array([v for i, n in enumerate(names) if n != "visible" and probe[n] in where
                              for v in (where[probe[n]], i)], np.int64)
        ms = [j for j, x in enumerate(seen) if x == 123 and isinstance(x, int)]
        (vis,) = [j for j, (a, b) in enumerate(zip(seen, hidden)) if a != b]
        self.tpos = np.array([*ms, where[123456], vis, list(names).index("visible")], np.int64)
        self.vals[:] = seen
        #: the nominal check's positions in y: the plant state (STATE_NAMES)
        self.chk = np.array([list(names).index(n) for n in STATE_NAMES], np.int64)

    def warm_up(self) -> None:
        _put_state(self.buf, self.plan, 0, 1, 1, self.vals, np.zeros(int(self.tpos[4]) + 1), self.ymap, self.tpos,
                   0, 0, True, self.chk, ATTITUDE_LIMIT_RAD)

    def pack(self, mavlink, y: np.ndarray, t: float, nominal: bool = False) -> bytes | None:
        """The chunk of codec.state_fields(outputs, t) for the output vector ``y``; advances
        ``mavlink`` as FrameGroup.pack does; None (nothing advanced) to decline. ``nominal``:
        decline too unless the state is nominal, i.e. ``run_core.direct.divergence_reason``
        finds nothing and the feature is visible (the plant node then publishes before it has
        built the outputs dict and judged them)."""
        if not _put_state(self.buf, self.plan, mavlink.seq, mavlink.srcSystem, mavlink.srcComponent, self.vals,
                          y, self.ymap, self.tpos, round(t * 1e3), round(t * 1e6), nominal, self.chk,
                          ATTITUDE_LIMIT_RAD):
            return None
        return self._sent(mavlink)
