"""The tracker's self-describing packets byte by byte, against packets built here by hand
from the protocol's facts: b"MGic" | uint32 total size | fields; numeric field = uint8
type id (1 int8 .. 8 double) | uint32 FNV-1a(name) | value; string = 9 | hash | uint32
length | bytes. The hash is computed here by its own definition (offset basis 2166136261,
prime 16777619), checked against the FNV reference vectors. Fuzzed: truncated, oversized,
wrong magic, unknown type ids, a hash collision, a size of 2**32 - 1."""
from __future__ import annotations

import random
import struct

import pytest

from hal.tracker_codec import (MAX_PACKET, TrackerDecodeError, TrackerStream, decode_packet,
                               encode_packet, fnv1a_32, number, text)


def fnv(name: bytes) -> int:
    h = 2166136261
    for c in name:
        h = ((h ^ c) * 16777619) % 2 ** 32
    return h


def field(tid: int, name: bytes, value: bytes) -> bytes:
    return bytes([tid]) + fnv(name).to_bytes(4, "little") + value


def packet(*fields: bytes, magic: bytes = b"MGic", size: int | None = None) -> bytes:
    body = b"".join(fields)
    n = 8 + len(body) if size is None else size
    return magic + n.to_bytes(4, "little") + body


def ball_frame(ts: int, good: int, x: float, y: float) -> bytes:
    return packet(field(5, b"ts", ts.to_bytes(8, "little", signed=True)),
                  field(3, b"good", good.to_bytes(4, "little", signed=True)),
                  field(8, b"x", struct.pack("<d", x)), field(8, b"y", struct.pack("<d", y)))


def start_packet(ts: int) -> bytes:
    return packet(field(5, b"ts", ts.to_bytes(8, "little", signed=True)),
                  field(9, b"cmd", (5).to_bytes(4, "little") + b"start"))


def test_fnv1a_reference_vectors():
    # the FNV reference vectors (32-bit FNV-1a)
    assert fnv(b"") == 0x811C9DC5 and fnv(b"a") == 0xE40C292C and fnv(b"foobar") == 0xBF9CF968
    for name in ("", "a", "foobar", "ts", "good", "x", "y", "cmd"):
        assert fnv1a_32(name) == fnv(name.encode())


def test_ball_frame_both_ways_byte_by_byte():
    raw = ball_frame(1_735_000_000_000_001, 1, 0.0625, -0.125)
    assert len(raw) == 56 and raw[4:8] == (56).to_bytes(4, "little")
    enc = encode_packet([("ts", "int64", 1_735_000_000_000_001), ("good", "int32", 1),
                         ("x", "double", 0.0625), ("y", "double", -0.125)])
    assert enc == raw
    f = decode_packet(raw)
    assert number(f, "ts") == 1_735_000_000_000_001 and number(f, "good") == 1
    assert (number(f, "x"), number(f, "y")) == (0.0625, -0.125)


def test_start_packet_both_ways_byte_by_byte():
    raw = start_packet(99)
    assert encode_packet([("ts", "int64", 99), ("cmd", "string", "start")]) == raw
    f = decode_packet(raw)
    assert text(f, "cmd") == "start" and number(f, "ts") == 99


@pytest.mark.parametrize("tid,fmt", [(1, "<b"), (2, "<B"), (3, "<i"), (4, "<I"), (5, "<q"),
                                     (6, "<Q"), (7, "<f"), (8, "<d")])
def test_every_numeric_type_is_read_as_a_number(tid, fmt):
    raw = packet(field(tid, b"x", struct.pack(fmt, 3)))
    assert number(decode_packet(raw), "x") == 3


def test_a_string_where_a_number_belongs_and_a_missing_field_are_errors():
    f = decode_packet(packet(field(9, b"x", (2).to_bytes(4, "little") + b"ab")))
    with pytest.raises(TrackerDecodeError, match="string"):
        number(f, "x")
    with pytest.raises(TrackerDecodeError, match="without the field 'y'"):
        number(f, "y")


def test_malformed_packets_are_errors():
    good = ball_frame(1, 1, 0.1, 0.2)
    with pytest.raises(TrackerDecodeError, match="magic"):
        decode_packet(b"MGIC" + good[4:])
    for n in range(len(good)):                         # truncated anywhere
        with pytest.raises(TrackerDecodeError):
            decode_packet(good[:n])
    with pytest.raises(TrackerDecodeError, match="size field"):   # oversized: bytes beyond the size
        decode_packet(good + b"\0")
    with pytest.raises(TrackerDecodeError, match="runs past"):    # size cuts a field in two
        decode_packet(packet(field(8, b"x", b"\0" * 8), size=15)[:15])
    for tid in (0, 10, 255):                           # unknown type ids
        with pytest.raises(TrackerDecodeError, match="unknown field type"):
            decode_packet(packet(field(tid, b"x", b"\0" * 8)))
    with pytest.raises(TrackerDecodeError, match="runs past"):    # a string longer than the packet
        decode_packet(packet(field(9, b"cmd", (2 ** 32 - 1).to_bytes(4, "little") + b"start")))
    with pytest.raises(TrackerDecodeError, match="outside"):
        decode_packet(packet(size=MAX_PACKET + 1) + b"\0" * (MAX_PACKET - 7))


def test_a_hash_collision_is_refused():
    assert fnv(b"glbvs") == fnv(b"yacxa")             # two names, one FNV-1a hash
    raw = packet(field(8, b"glbvs", struct.pack("<d", 1.0)), field(8, b"yacxa", struct.pack("<d", 2.0)))
    with pytest.raises(TrackerDecodeError, match="hash collision"):
        decode_packet(raw)
    with pytest.raises(ValueError, match="collides"):
        encode_packet([("glbvs", "double", 1.0), ("yacxa", "double", 2.0)])


def test_stream_refuses_a_size_of_2_32_minus_1_from_the_header_alone():
    st = TrackerStream()
    with pytest.raises(TrackerDecodeError, match="4294967295"):
        st.feed(b"MGic" + (2 ** 32 - 1).to_bytes(4, "little"))
    with pytest.raises(TrackerDecodeError, match="magic"):
        TrackerStream().feed(b"\x00" * 8)


def test_stream_cuts_packets_across_any_split():
    frames = [ball_frame(k, k % 2, 0.01 * k, 0.1) for k in range(6)]
    data = b"".join(frames)
    rng = random.Random(5)
    for _ in range(50):
        st = TrackerStream()
        cuts = sorted(rng.sample(range(1, len(data)), 8))
        got = []
        for a, b in zip([0] + cuts, cuts + [len(data)]):
            got += st.feed(data[a:b])
        assert [number(f, "ts") for f in got] == list(range(6)) and st.pending == 0


def test_fuzzed_packets_raise_only_decode_errors():
    rng = random.Random(17)
    base = ball_frame(123, 1, 0.05, -0.07)
    for _ in range(3000):
        b = bytearray(base)
        for _ in range(rng.randint(1, 5)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        b = bytes(b[:rng.randint(0, len(b) + 4)]) if rng.random() < 0.3 else bytes(b)
        try:
            TrackerStream().feed(b)
            decode_packet(b)
        except TrackerDecodeError:
            pass
