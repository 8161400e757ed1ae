"""Prebuilt ``struct`` packers and parsers for the messages of the control loop.

pymavlink's generic path costs ~6-10 us per message and side (message objects, header objects,
per-call field loops); the lockstep loop moves five messages per step. For the few messages of
the loop (:data:`LOOP_MESSAGES`) this module builds, at import, one :class:`MessageWire` per
message from the class the generated dialect holds (:mod:`mavlink_bridge.dialect`): message id,
CRC_EXTRA, the wire-order ``struct`` format, field order and array lengths all come from that
class (mavgen's output of the XML), and the two per-message functions (field order -> wire order,
wire order -> field order) are generated from them, so nothing here is typed per field and
nothing can drift from pymavlink.

A frame packed here is byte for byte the frame pymavlink's ``MAVLink.send`` writes for the same
message, sequence number and signing state: MAVLink 2 header, payload with trailing zero bytes
cut (at least one byte kept), CRC-16/MCRF4XX over header and payload and CRC_EXTRA, and, when
signing, link id + 48-bit timestamp + the first 6 bytes of SHA-256(key + frame so far). The
sequence number and the signing timestamp are those of the link's pymavlink ``MAVLink`` object
(advanced the same way: sequence + 1 mod 256, timestamp + 1 per signed frame), so frames from
here and from pymavlink interleave on one link. :meth:`MessageWire.decode` returns the same
pymavlink message object pymavlink's ``MAVLink.decode`` would (fields, header, ``_signed``,
``_link_id``, ``_crc``; ``_msgbuf`` and ``_payload`` as bytes where pymavlink has bytearrays)
for a frame the link has already checked (length, CRC, signature). ``tests/mavlink_bridge/test_wire.py`` checks both directions against
pymavlink, unsigned and signed, with random and extreme values.
"""
from __future__ import annotations

import hashlib
import struct

from mavlink_bridge import dialect

mav = dialect.load()

#: the messages of the control loop that get a prebuilt packer and parser (names as in the XML)
LOOP_MESSAGES = ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "IMAGE_FEATURES",
                 "THRUST_TORQUE_SETPOINT", "SET_ATTITUDE_TARGET", "IBVS_DIAGNOSTICS")
_HEADER = struct.Struct("<BBBBBBBHB")        # MAVLink 2 header, as MAVLink_header.pack writes it
_CRC = struct.Struct("<H")
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_sha256 = hashlib.sha256
_Header = mav.MAVLink_header


def _mcrf4xx_of(x25crc):
    """CRC-16/MCRF4XX (data, initial value) -> CRC through pymavlink's ``x25crc`` class."""
    def mcrf4xx(data, crc: int) -> int:
        c = x25crc()
        c.crc = crc
        c.accumulate(data)
        return c.crc
    return mcrf4xx


#: CRC-16/MCRF4XX (data, initial value) -> CRC: the fastcrc function pymavlink uses where it has
#: one (pymavlink >= 2.4.41 with fastcrc), else its own ``x25crc`` (the declared lower bound 2.4.40)
mcrf4xx = getattr(mav, "mcrf4xx", None) or _mcrf4xx_of(mav.x25crc)


def _generated(name: str, args: list[str], body: str, constants: dict | None = None):
    """Compile ``def name(args): return body`` with ``constants`` as its globals (the
    per-message reordering functions)."""
    scope = dict(constants or {})
    exec(f"def {name}({', '.join(args)}):\n    return {body}\n", scope)  # noqa: S102 - built from mavgen's tables
    return scope[name]


class MessageWire:
    """Packer and parser of one message type, derived from its pymavlink class.

    Parameters
    ----------
    cls : type
        A ``MAVLink_*_message`` class of the generated dialect without text (``char``) fields
        (ValueError otherwise).

    Attributes
    ----------
    cls : type
        That class.
    msg_id : int
        Message id.
    fields : tuple of str
        Field names in XML order: the order :meth:`pack` takes the values in (the class
        constructor's order; arrays as sequences of their length).
    """

    def __init__(self, cls):
        if "char" in cls.fieldtypes:
            raise ValueError(f"{cls.msgname}: text fields are left to pymavlink (none in the control loop)")
        self.cls = cls
        self.msg_id = cls.id
        self.fields = tuple(cls.fieldnames)
        self._struct = cls.unpacker
        self._size = cls.unpacker.size
        self._zeros = bytes(cls.unpacker.size)
        self.crc_extra = bytes((cls.crc_extra,))
        self._id_lo, self._id_hi = cls.id & 0xFFFF, cls.id >> 16
        # flat wire-order positions of each field (arrays expanded), from mavgen's tables
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))   # (wire order)
        flat, start = {}, 0
        for name in cls.ordered_fieldnames:
            n = lengths[name]
            flat[name] = (start, n)
            start += max(n, 1)
        #: the wire-order values as (argument index in :attr:`fields` order, array index or None)
        self._terms = []
        for name in cls.ordered_fieldnames:
            i, n = self.fields.index(name), flat[name][1]
            self._terms.extend([(i, j) for j in range(n)] if n else [(i, None)])
        self._flatten = _generated("flatten", [f"a{i}" for i in range(len(self.fields))],
                                   "(" + ", ".join(self.terms("a{}")) + ",)")
        # the attributes pymavlink's decode gives the message object, from the unpacked tuple t
        attrs = []
        for name in self.fields:
            s, n = flat[name]
            attrs.append(f"{name!r}: " + ("[" + ", ".join(f"t[{s + j}]" for j in range(n)) + "]" if n else f"t[{s}]"))
        attrs += ["'_fieldnames': FIELDNAMES", "'_type': TYPE", "'_instance_field': INSTANCE_FIELD",
                  "'_instance_offset': INSTANCE_OFFSET", "'_instances': None", "'_link_id': None",
                  "'_signed': False", "'_msgbuf': frame", "'_payload': frame[6:end]",
                  "'_crc': frame[end] | (frame[end + 1] << 8)"]
        self._attributes = _generated("attributes", ["t", "frame", "end"], "{" + ", ".join(attrs) + "}", {
            "FIELDNAMES": cls.fieldnames, "TYPE": cls.msgname, "INSTANCE_FIELD": cls.instance_field,
            "INSTANCE_OFFSET": cls.instance_offset})

    def terms(self, arg: str) -> list[str]:
        """The wire-order values as Python expressions, ``arg.format(i)`` naming the value of
        the i-th field (:attr:`fields` order): code generation of the packers."""
        return [arg.format(i) + ("" if j is None else f"[{j}]") for i, j in self._terms]

    def pack(self, mavlink, values: tuple) -> bytes:
        """One frame of this message with ``values`` (XML field order), as ``mavlink.send`` would
        write it; advances ``mavlink``'s sequence number (and signing timestamp) the same way.

        Parameters
        ----------
        mavlink : pymavlink MAVLink
            The sending endpoint: source ids, sequence number, signing state.
        values : tuple
            Field values in :attr:`fields` order.
        """
        payload = self._struct.pack(*self._flatten(*values))
        plen = len(payload.rstrip(b"\0")) or 1        # MAVLink 2: trailing zeros cut, one byte kept
        signing = mavlink.signing
        sign = signing.sign_outgoing
        frame = _HEADER.pack(253, plen, _SIGNED if sign else 0, 0, mavlink.seq, mavlink.srcSystem,
                             mavlink.srcComponent, self._id_lo, self._id_hi) + payload[:plen]
        frame += _CRC.pack(mcrf4xx(self.crc_extra, mcrf4xx(frame[1:], 0xFFFF)))
        if sign:
            frame += bytes((signing.link_id,)) + (signing.timestamp & 0xFFFFFFFFFFFF).to_bytes(6, "little")
            frame += _sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        mavlink.seq = (mavlink.seq + 1) % 256
        mavlink.total_packets_sent += 1
        mavlink.total_bytes_sent += len(frame)
        return frame

    def decode(self, frame: bytes, signed: bool, verified: bool):
        """The pymavlink message object of a checked MAVLink 2 frame (length, CRC and, when
        ``signed``, its signature block present; ``verified``: the signature was checked), equal
        to what pymavlink's ``MAVLink.decode`` returns for it."""
        end = len(frame) - (15 if signed else 2)
        payload = frame[10:end]
        if len(payload) < self._size:                 # trailing zeros were cut: put them back
            payload += self._zeros[len(payload):]
        d = self._attributes(self._struct.unpack(payload[:self._size]), frame, end)
        if verified:
            d["_signed"], d["_link_id"] = True, frame[-13]
        d["_header"] = _Header(self.msg_id, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6])
        m = self.cls.__new__(self.cls)
        m.__dict__ = d
        return m


class FrameGroup:
    """One datagram holding exactly one frame of each of ``wires``, in that order, every payload
    whole (the control loop's state and reply chunks): checked and read with one ``struct`` call.

    Parameters
    ----------
    wires : tuple of MessageWire

    Notes
    -----
    :meth:`unpack` checks what the link's generic path checks on the bytes of a frame (MAVLink 2
    magic, incompatibility flags, message id, length, CRC); the sender's ids and the signature
    are the link's (:meth:`mavlink_bridge.link.Link.expect_group`). A chunk of another shape,
    among them a frame whose payload had trailing zeros cut, is not this group's: ``None``, and
    the generic path reads it, so nothing is accepted here that it would refuse.
    """

    def __init__(self, wires: tuple[MessageWire, ...]):
        self.wires = tuple(wires)
        #: per frame: (start, end of payload = start of the CRC) in an unsigned chunk
        self._spans, fmt, start = [], "<", 0
        for w in self.wires:
            self._spans.append((start, start + 10 + w._size))
            fmt += "10x" + w._struct.format.lstrip("<") + "{crc}"
            start += 12 + w._size
        self._unpackers = {False: struct.Struct(fmt.format(crc="2x")), True: struct.Struct(fmt.format(crc="15x"))}
        self._buffers = {signed: bytearray(u.size) for signed, u in self._unpackers.items()}
        self._heads = [(bytes((253, w._size)), bytes((w._id_lo & 0xFF, w._id_lo >> 8, w._id_hi))) for w in self.wires]
        offsets, flat = [], 0
        for w in self.wires:
            offsets.append(flat)
            flat += len(w._struct.unpack(w._zeros))
        self._offsets = tuple(offsets)
        #: where each frame starts in a chunk, unsigned (False) and signed (True)
        self.starts = {signed: tuple(a + 13 * i * signed for i, (a, _) in enumerate(self._spans))
                       for signed in (False, True)}
        self._pack_unsigned = self._generate_unsigned_packer()
        self._unpack_unsigned = self._generate_unsigned_reader()

    def _generate_unsigned_reader(self):
        """``unpack_unsigned(chunk, ids) -> tuple | None``: :meth:`unpack` of an unsigned chunk
        in straight-line code (the loop costs ~1.5x as much; it stays for signed chunks)."""
        lines = ["def unpack_unsigned(chunk, ids):", f"    if len(chunk) != {self.size(False)}:", "        return None"]
        for k, (w, (a, e)) in enumerate(zip(self.wires, self._spans)):
            lines += [f"    if (chunk[{a}:{a + 3}] != H{k} or chunk[{a + 7}:{a + 10}] != M{k}"
                      f" or (ids is not None and chunk[{a + 5}:{a + 7}] != ids)",
                      f"            or crc(E{k}, crc(chunk[{a + 1}:{e}], 0xFFFF)) != chunk[{e}] | (chunk[{e + 1}] << 8)):",
                      "        return None"]
        lines.append("    return unpack(chunk)")
        scope = {"unpack": self._unpackers[False].unpack, "crc": mcrf4xx}
        for k, (w, (head, mid)) in enumerate(zip(self.wires, self._heads)):
            scope |= {f"H{k}": head + b"\0", f"M{k}": mid, f"E{k}": w.crc_extra}
        exec("\n".join(lines) + "\n", scope)  # noqa: S102 - built from mavgen's tables, as _generated
        return scope["unpack_unsigned"]

    def _generate_unsigned_packer(self):
        """``pack_unsigned(buf, seq, src, comp, parts) -> bytes | None``: the unsigned chunk in
        straight-line code, headers and payloads in one ``struct`` call (the generic loop of
        :meth:`pack` costs ~2x as much; it stays for signed chunks)."""
        fmt, values, lines = "<", [], []
        for k, (w, (a, e)) in enumerate(zip(self.wires, self._spans)):
            fmt += _HEADER.format.lstrip("<") + w._struct.format.lstrip("<") + "2x"
            values += ["253", str(w._size), "0", "0", f"(seq + {k}) & 255" if k else "seq", "src", "comp",
                       str(w._id_lo), str(w._id_hi)] + w.terms(f"p{k}[{{}}]")
            lines.append(f"    p{k} = parts[{k}][1]")
        body = [f"    if not buf[{a + 9 + w._size}]:\n        return None" for w, (a, _) in zip(self.wires, self._spans)]
        crcs = [f"    c = crc(E{k}, crc(buf[{a + 1}:{e}], 0xFFFF))\n    buf[{e}] = c & 255\n    buf[{e + 1}] = c >> 8"
                for k, (a, e) in enumerate(self._spans)]
        code = ("def pack_unsigned(buf, seq, src, comp, parts):\n" + "\n".join(lines)
                + f"\n    pack_into(buf, 0, {', '.join(values)})\n" + "\n".join(body) + "\n"
                + "\n".join(crcs) + "\n    return bytes(buf)\n")
        packer = struct.Struct(fmt)
        assert packer.size == self._unpackers[False].size
        scope = {"pack_into": packer.pack_into, "crc": mcrf4xx} | {f"E{k}": w.crc_extra for k, w in enumerate(self.wires)}
        exec(code, scope)  # noqa: S102 - built from mavgen's tables, as _generated
        return scope["pack_unsigned"]

    def size(self, signed: bool) -> int:
        """Bytes of the whole chunk."""
        return self._unpackers[signed].size

    def at(self, i: int, field: str) -> int:
        """Position in :meth:`unpack`'s tuple of ``field`` (the first element of an array) of the
        ``i``-th message."""
        w = self.wires[i]
        lengths = dict(zip(w.cls.ordered_fieldnames, w.cls.array_lengths))
        pos = self._offsets[i]
        for name in w.cls.ordered_fieldnames:
            if name == field:
                return pos
            pos += max(lengths[name], 1)
        raise KeyError(f"{w.cls.msgname} has no field {field!r}")

    def frames(self, chunk: bytes, signed: bool) -> list[bytes]:
        """The frames of a chunk :meth:`unpack` accepted."""
        extra = 13 if signed else 0
        return [chunk[a:a + 12 + w._size + extra] for w, a in zip(self.wires, self.starts[signed])]

    def unpack(self, chunk: bytes, signed: bool, ids: bytes | None = None) -> tuple | None:
        """All fields of all frames, each message's in wire order with arrays expanded (the
        order of the dialect's ``unpacker``), or None when ``chunk`` is not this group
        (class docstring). ``signed``: every frame must carry a signature block (not checked
        here). ``ids``: ``bytes((system, component))`` every frame must come from (None: any)."""
        if not signed:
            return self._unpack_unsigned(chunk, ids)
        s = self._unpackers[True]
        if len(chunk) != s.size:
            return None
        shift = 0
        for w, (a, e), (head, mid) in zip(self.wires, self._spans, self._heads):
            a, e = a + shift, e + shift
            if (chunk[a:a + 2] != head or chunk[a + 2] != _SIGNED or chunk[a + 7:a + 10] != mid
                    or (ids is not None and chunk[a + 5:a + 7] != ids)):
                return None
            if mcrf4xx(w.crc_extra, mcrf4xx(chunk[a + 1:e], 0xFFFF)) != chunk[e] | (chunk[e + 1] << 8):
                return None
            shift += 13
        return s.unpack(chunk)

    def pack(self, mavlink, parts) -> bytes | None:
        """The chunk :meth:`MessageWire.pack` would give for ``parts`` ((wire, values) of this
        group's messages, values in XML field order), frame by frame, with one ``struct`` call
        for the payloads; ``mavlink``'s sequence number and signing timestamp advance as they
        would. None, with nothing advanced, when a payload ends in a zero byte (MAVLink 2 would
        cut it): pack those frame by frame."""
        signing = mavlink.signing
        sign = bool(signing.sign_outgoing)
        buf = self._buffers[sign]
        if not sign:
            chunk = self._pack_unsigned(buf, mavlink.seq, mavlink.srcSystem, mavlink.srcComponent, parts)
            if chunk is not None:
                n = len(self.wires)
                mavlink.seq = (mavlink.seq + n) % 256
                mavlink.total_packets_sent += n
                mavlink.total_bytes_sent += len(chunk)
            return chunk
        flat = ()                                     # signed: frame by frame after one struct call
        for w, values in parts:
            flat += w._flatten(*values)
        self._unpackers[True].pack_into(buf, 0, *flat)
        starts = self.starts[True]
        for w, a in zip(self.wires, starts):
            if not buf[a + 9 + w._size]:
                return None
        seq, src, comp = mavlink.seq, mavlink.srcSystem, mavlink.srcComponent
        for i, (w, a) in enumerate(zip(self.wires, starts)):
            e = a + 10 + w._size
            _HEADER.pack_into(buf, a, 253, w._size, _SIGNED, 0, (seq + i) % 256, src, comp, w._id_lo, w._id_hi)
            _CRC.pack_into(buf, e, mcrf4xx(w.crc_extra, mcrf4xx(buf[a + 1:e], 0xFFFF)))
            buf[e + 2] = signing.link_id
            buf[e + 3:e + 9] = (signing.timestamp & 0xFFFFFFFFFFFF).to_bytes(6, "little")
            buf[e + 9:e + 15] = _sha256(signing.secret_key + buf[a:e + 9]).digest()[:6]
            signing.timestamp += 1
        n = len(self.wires)
        mavlink.seq = (seq + n) % 256
        mavlink.total_packets_sent += n
        mavlink.total_bytes_sent += len(buf)
        return bytes(buf)

    def values_of(self, msgs) -> tuple:
        """The tuple :meth:`unpack` gives, from the messages' own fields (one per wire, in order)."""
        out = ()
        for w, m in zip(self.wires, msgs):
            out += w._flatten(*(getattr(m, f) for f in w.fields))
        return out

    def messages(self, chunk: bytes, signed: bool, verified: bool) -> list:
        """The chunk's frames as the pymavlink message objects the generic path decodes."""
        return [w.decode(f, signed, verified) for w, f in zip(self.wires, self.frames(chunk, signed))]


#: message id -> its MessageWire, for :data:`LOOP_MESSAGES`
BY_ID = {w.msg_id: w for w in (MessageWire(mav.mavlink_map[getattr(mav, "MAVLINK_MSG_ID_" + n)])
                               for n in LOOP_MESSAGES)}
ATTITUDE = BY_ID[mav.MAVLINK_MSG_ID_ATTITUDE]
LOCAL_POSITION_NED = BY_ID[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
IMAGE_FEATURES = BY_ID[mav.MAVLINK_MSG_ID_IMAGE_FEATURES]
THRUST_TORQUE_SETPOINT = BY_ID[mav.MAVLINK_MSG_ID_THRUST_TORQUE_SETPOINT]
SET_ATTITUDE_TARGET = BY_ID[mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET]
IBVS_DIAGNOSTICS = BY_ID[mav.MAVLINK_MSG_ID_IBVS_DIAGNOSTICS]
