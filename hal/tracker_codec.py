"""The ball tracker's self-describing packets (the paper's rig: a tracker process on TCP).

A packet (all little-endian):

  b"MGic" | uint32 size (the whole packet, these 8 bytes included) | fields...
  numeric field: uint8 type id | uint32 FNV-1a hash of the name | the value
  string field:  uint8 9       | uint32 hash | uint32 length | the bytes

Type ids and layouts are `NUMERIC` (1 int8, 2 uint8, 3 int32, 4 uint32, 5 int64,
6 uint64, 7 float, 8 double) and `STRING` (9). Names travel only as their 32-bit FNV-1a
hash (`fnv1a_32`: offset basis 2166136261, prime 16777619, xor then multiply per byte).
The client sends `{ts: int64 us, cmd: "start"}`; the tracker then sends `{ts: int64 (the
exposure, epoch us), good: int32 (0 = no ball), x: double, y: double (m, the ball centre
from the pivot)}` per frame (`BALL_FIELDS`). The lab's reader insists on exactly these
types, so `encode_packet` is told each field's type; `decode_packet` accepts any numeric
type for a number.

Errors (`TrackerDecodeError`): a wrong magic, a size below the header or above
`MAX_PACKET` (a size of 2**32 - 1 is refused before anything waits for it), a field
running past the size, bytes left over, an unknown type id (its length is unknown, so
nothing after it can be read), and two fields with one hash (a repeated name or a hash
collision: which one a reader would take is undefined).
"""
from __future__ import annotations

import struct

MAGIC = b"MGic"
HEADER = struct.Struct("<4sI")
FIELD_HEAD = struct.Struct("<BI")
LENGTH = struct.Struct("<I")
#: type id -> (name, struct of the value)
NUMERIC = {1: ("int8", struct.Struct("<b")), 2: ("uint8", struct.Struct("<B")),
           3: ("int32", struct.Struct("<i")), 4: ("uint32", struct.Struct("<I")),
           5: ("int64", struct.Struct("<q")), 6: ("uint64", struct.Struct("<Q")),
           7: ("float", struct.Struct("<f")), 8: ("double", struct.Struct("<d"))}
STRING = 9
TYPE_IDS = {name: tid for tid, (name, _) in NUMERIC.items()} | {"string": STRING}
#: the largest packet accepted, bytes (a frame is 56; the lab's reader buffers 1024)
MAX_PACKET = 4096
#: the frame the tracker sends, as (name, type)
BALL_FIELDS = (("ts", "int64"), ("good", "int32"), ("x", "double"), ("y", "double"))
#: the client's greeting, as (name, type)
START_FIELDS = (("ts", "int64"), ("cmd", "string"))

_OFFSET_BASIS, _PRIME = 2166136261, 16777619


class TrackerDecodeError(ValueError):
    """A packet that does not follow the tracker's format."""


def fnv1a_32(name: str | bytes) -> int:
    """The 32-bit FNV-1a hash of a field name (its UTF-8 bytes)."""
    h = _OFFSET_BASIS
    for b in name.encode() if isinstance(name, str) else name:
        h = ((h ^ b) * _PRIME) & 0xFFFFFFFF
    return h


def encode_packet(fields) -> bytes:
    """fields: iterable of (name, type name, value), type names as in `TYPE_IDS`.
    ValueError for an unknown type, a value out of its type's range or a repeated name."""
    body = bytearray()
    seen = set()
    for name, tname, value in fields:
        tid = TYPE_IDS.get(tname)
        if tid is None:
            raise ValueError(f"unknown field type {tname!r}; known: {sorted(TYPE_IDS)}")
        h = fnv1a_32(name)
        if h in seen:
            raise ValueError(f"field {name!r} given twice (or its hash collides)")
        seen.add(h)
        body += FIELD_HEAD.pack(tid, h)
        if tid == STRING:
            raw = value.encode() if isinstance(value, str) else bytes(value)
            body += LENGTH.pack(len(raw)) + raw
        else:
            try:
                body += NUMERIC[tid][1].pack(value)
            except struct.error as exc:
                raise ValueError(f"field {name!r}: {value!r} is not a {tname}: {exc}") from None
    size = HEADER.size + len(body)
    if size > MAX_PACKET:
        raise ValueError(f"packet of {size} bytes exceeds {MAX_PACKET}")
    return HEADER.pack(MAGIC, size) + bytes(body)


def packet_size(head: bytes) -> int:
    """The size announced by a packet's first 8 bytes (TrackerDecodeError if the magic is
    wrong or the size is below the header or above MAX_PACKET)."""
    magic, size = HEADER.unpack(head[:HEADER.size])
    if magic != MAGIC:
        raise TrackerDecodeError(f"packet with a wrong magic {magic!r} (expected {MAGIC!r})")
    if not HEADER.size <= size <= MAX_PACKET:
        raise TrackerDecodeError(f"packet size field {size} outside {HEADER.size}..{MAX_PACKET}")
    return size


def decode_packet(data: bytes) -> dict[int, tuple[int, object]]:
    """One whole packet -> {name hash: (type id, value)}; strings as bytes."""
    if len(data) < HEADER.size:
        raise TrackerDecodeError(f"packet of {len(data)} bytes, shorter than its header")
    size = packet_size(data)
    if size != len(data):
        raise TrackerDecodeError(f"packet size field {size}, but {len(data)} bytes given")
    out: dict[int, tuple[int, object]] = {}
    pos = HEADER.size
    while pos < size:
        if pos + FIELD_HEAD.size > size:
            raise TrackerDecodeError(f"field header at byte {pos} runs past the packet ({size})")
        tid, h = FIELD_HEAD.unpack_from(data, pos)
        pos += FIELD_HEAD.size
        if tid == STRING:
            if pos + LENGTH.size > size:
                raise TrackerDecodeError(f"string length at byte {pos} runs past the packet")
            (n,) = LENGTH.unpack_from(data, pos)
            pos += LENGTH.size
            if n > size - pos:
                raise TrackerDecodeError(f"string of {n} bytes at byte {pos} runs past the packet")
            value, pos = bytes(data[pos:pos + n]), pos + n
        elif tid in NUMERIC:
            st = NUMERIC[tid][1]
            if pos + st.size > size:
                raise TrackerDecodeError(f"{NUMERIC[tid][0]} at byte {pos} runs past the packet")
            (value,), pos = st.unpack_from(data, pos), pos + st.size
        else:
            raise TrackerDecodeError(f"unknown field type id {tid} at byte {pos - FIELD_HEAD.size}")
        if h in out:
            raise TrackerDecodeError(f"two fields with hash 0x{h:08x} (a repeated name or a hash collision)")
        out[h] = (tid, value)
    return out


def number(fields: dict, name: str):
    """The numeric value of field `name` (any numeric type); TrackerDecodeError if it is
    missing or a string."""
    got = fields.get(fnv1a_32(name))
    if got is None:
        raise TrackerDecodeError(f"packet without the field {name!r}")
    tid, value = got
    if tid not in NUMERIC:
        raise TrackerDecodeError(f"field {name!r} is a string, a number was expected")
    return value


def text(fields: dict, name: str) -> str | None:
    """The string field `name` (decoded, invalid UTF-8 replaced), or None if absent or not
    a string."""
    got = fields.get(fnv1a_32(name))
    if got is None or got[0] != STRING:
        return None
    return got[1].decode("utf-8", "replace")


class TrackerStream:
    """Cuts a TCP byte stream into packets: `feed(data)` -> list of decoded packets
    (`decode_packet`'s dicts). A bad header raises at once, before the rest of a
    (possibly absurd) size is waited for; the stream cannot be trusted after an error."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[dict]:
        buf = self._buf
        buf += data
        out = []
        while len(buf) >= HEADER.size:
            size = packet_size(bytes(buf[:HEADER.size]))
            if len(buf) < size:
                break
            packet = bytes(buf[:size])
            del buf[:size]
            out.append(decode_packet(packet))
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)


__all__ = ["BALL_FIELDS", "HEADER", "MAGIC", "MAX_PACKET", "NUMERIC", "START_FIELDS", "STRING",
           "TYPE_IDS", "TrackerDecodeError", "TrackerStream", "decode_packet", "encode_packet",
           "fnv1a_32", "number", "packet_size", "text"]
