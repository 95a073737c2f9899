"""MAVLink 2 framing for the simulator's hot messages, byte for byte as pymavlink frames them.

pymavlink spends 10–25 µs per message in Python (a message object, its pack, the CRC); with a
few dozen messages a second per vehicle and 100 vehicles that is a tenth of a core. Here:

* :func:`packed`: a message's payload is packed with one ``struct`` call (pymavlink's wire order
  and MAVLink 2 trailing-zero truncation) into a :class:`Packed`; the header, sequence number
  and CRC are added when it is sent (:func:`frame`), with the link's own pymavlink sequence.
* :class:`FrameReader`: splits a byte stream into frames; the messages the simulator receives
  most (SET_POSITION_TARGET_LOCAL_NED, HEARTBEAT) are decoded here, every other frame is handed
  whole to pymavlink's parser.

The X.25 CRC of MAVLink (CRC-16/MCRF4XX: reflected 0x1021, init 0xFFFF) is computed in C with
``binascii.crc_hqx`` (the non-reflected CRC) on bit-reversed bytes, then reflected back.
tests/test_sim_wire.py checks every packed message and the reader against pymavlink.
"""

from __future__ import annotations

import binascii
import inspect
import struct
from binascii import crc_hqx
from collections import namedtuple
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")
MAGIC_V2, MAGIC_V1 = 0xFD, 0xFE
IFLAG_SIGNED = 0x01


def x25crc(data: bytes | bytearray | memoryview) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (pymavlink's ``x25crc(data).crc``)."""
    c = binascii.crc_hqx(bytes(data).translate(_REV8), 0xFFFF)
    return (_REV8[c & 0xFF] << 8) | _REV8[c >> 8]


class Packed:
    """A message's MAVLink 2 payload, not yet framed (no sequence number, no CRC)."""

    __slots__ = ("msgid", "crc_extra", "payload")

    def __init__(self, msgid: int, crc_extra: int, payload: bytes) -> None:
        self.msgid = msgid
        self.crc_extra = crc_extra
        self.payload = payload


class _Packer:
    """Packs one message type from its fields in declaration order (the ``*_encode`` order)."""

    def __init__(self, cls: type) -> None:
        if any(n > 0 and t != "char" for n, t in zip(cls.array_lengths, _wire_types(cls))):
            raise ValueError(f"{cls.__name__} has array fields: use pymavlink")
        # the defaults of pymavlink's ``*_encode`` (extension fields, mavlink_version)
        encode = getattr(mavlink.MAVLink, f"{cls.msgname.lower()}_encode")
        params = list(inspect.signature(encode).parameters.values())[1:]
        if [p.name for p in params] != list(cls.fieldnames):
            raise ValueError(f"{cls.__name__}: encode arguments are not its fields")
        self.defaults = tuple(p.default for p in params)
        self.nfields = len(params)
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.struct = struct.Struct(cls.unpacker.format)
        # wire position → declaration index
        inv = [0] * len(cls.orders)
        for decl, wire in enumerate(cls.orders):
            inv[wire] = decl
        self.inv = tuple(inv)
        self.identity = self.inv == tuple(range(len(inv)))

    def __call__(self, *fields: object) -> Packed:
        if len(fields) < self.nfields:
            fields = fields + self.defaults[len(fields):]
        if not self.identity:
            fields = tuple(fields[k] for k in self.inv)
        payload = self.struct.pack(*fields)
        # MAVLink 2: trailing zero bytes are not sent (at least one byte is)
        stripped = payload.rstrip(b"\0")
        return Packed(self.msgid, self.crc_extra, stripped if stripped else payload[:1])


def _wire_types(cls: type) -> list[str]:
    """Field types in wire order (pymavlink lists them in declaration order)."""
    by_name = dict(zip(cls.fieldnames, cls.fieldtypes))
    return [by_name[n] for n in cls.ordered_fieldnames]


_PACKERS: dict[int, _Packer] = {}


def packer(cls: type) -> Callable[..., Packed]:
    """The fast packer of pymavlink message class ``cls`` (arguments as ``*_encode`` takes them,
    every field given, extensions included)."""
    p = _PACKERS.get(cls.id)
    if p is None:
        p = _PACKERS[cls.id] = _Packer(cls)
    return p


def frame(mav: mavlink.MAVLink, msg: Packed) -> bytes:
    """The MAVLink 2 frame of ``msg`` from ``mav``'s system/component, with its next sequence
    number (advanced, as ``mav.send`` does)."""
    payload = msg.payload
    head = _HEADER.pack(MAGIC_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                        msg.msgid & 0xFFFF, msg.msgid >> 16)
    body = head[1:] + payload
    crc = x25crc(body + bytes((msg.crc_extra,)))
    mav.seq = (mav.seq + 1) % 256
    return head[:1] + body + struct.pack("<H", crc)


# ------------------------------------------------------------------ receiving
class _FastMessageBase:
    """Accessors of pymavlink's messages that the simulator's handlers use."""

    __slots__ = ()
    _msgname = ""
    _msgid = -1

    def get_type(self) -> str:
        return self._msgname

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self._msgid

    def get_srcSystem(self) -> int:  # noqa: N802
        return self.src_system_

    def get_srcComponent(self) -> int:  # noqa: N802
        return self.src_component_

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self._fields[:-2]}
        d["mavpackettype"] = self._msgname
        return d


class _Decoder:
    """Decodes one message type into a light tuple with pymavlink's field names."""

    def __init__(self, cls: type) -> None:
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.rev_extra = bytes((_REV8[cls.crc_extra],))
        self.struct = struct.Struct(cls.unpacker.format)
        self.size = self.struct.size
        base = namedtuple(cls.msgname, [*cls.ordered_fieldnames, "src_system_", "src_component_"])
        self.type = type(cls.msgname, (_FastMessageBase, base),
                         {"__slots__": (), "_msgname": cls.msgname, "_msgid": cls.id})

    def decode(self, buf: bytearray, start: int, length: int, src: int, comp: int) -> object:
        if length >= self.size:
            values = self.struct.unpack_from(buf, start)
        else:   # MAVLink 2 truncation: the missing trailing bytes are zeros
            values = self.struct.unpack(bytes(buf[start:start + length]) + bytes(self.size - length))
        return self.type._make(values + (src, comp))


#: Messages decoded here; everything else goes to pymavlink.
FAST_IN = {c.id: _Decoder(c) for c in (mavlink.MAVLink_set_position_target_local_ned_message,
                                      mavlink.MAVLink_heartbeat_message)}


class FrameReader:
    """Splits received bytes into MAVLink frames; returns the messages (ours or pymavlink's).

    ``fallback``: the pymavlink decoder (``robust_parsing``) that every frame not decoded here
    (MAVLink 1, signed, other message ids, bad CRC) is given whole. ``wanted``: message ids
    the caller acts on; frames of other ids are dropped undecoded (None: keep all).
    """

    def __init__(self, fallback: mavlink.MAVLink, wanted: set[int] | frozenset[int] | None = None) -> None:
        self.fallback = fallback
        self.wanted = wanted
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[object]:
        buf = self.buf
        buf += data
        out: list[object] = []
        pos = 0
        n = len(buf)
        while pos < n:
            magic = buf[pos]
            if magic == MAGIC_V2:
                if n - pos < 10:
                    break
                length, incompat = buf[pos + 1], buf[pos + 2]
                total = 12 + length + (13 if incompat & IFLAG_SIGNED else 0)
                if n - pos < total:
                    break
                msgid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
                if self.wanted is not None and msgid not in self.wanted:
                    pos += total
                    continue
                dec = FAST_IN.get(msgid)
                if dec is not None and not incompat:
                    end = pos + 10 + length
                    c = crc_hqx(dec.rev_extra, crc_hqx(buf[pos + 1:end].translate(_REV8), 0xFFFF))
                    if buf[end] == _REV8[c >> 8] and buf[end + 1] == _REV8[c & 0xFF]:
                        out.append(dec.decode(buf, pos + 10, length, buf[pos + 5], buf[pos + 6]))
                        pos += total
                        continue
                out += self._fallback(buf[pos:pos + total])
                pos += total
            elif magic == MAGIC_V1:
                if n - pos < 2:
                    break
                total = 8 + buf[pos + 1]
                if n - pos < total:
                    break
                if self.wanted is None or buf[pos + 5] in self.wanted:
                    out += self._fallback(buf[pos:pos + total])
                pos += total
            else:   # not a frame start: skip to the next magic byte (as a robust parser does)
                nxt = [k for k in (buf.find(MAGIC_V2, pos + 1), buf.find(MAGIC_V1, pos + 1)) if k >= 0]
                pos = min(nxt) if nxt else n
        del buf[:pos]
        return out

    def _fallback(self, data: bytes | bytearray) -> list[object]:
        try:
            return self.fallback.parse_buffer(bytes(data)) or []
        except mavlink.MAVError:
            return []
