"""The servo box's packets byte by byte, against packets built here by hand from the
protocol's facts (32 bytes, little-endian, 8-byte aligned; magic "servopkt"): state =
magic | int64 t us | double theta | double dtheta; command = magic | cmd[8] NUL padded |
int64 t us | double torque. Never through the codec under test."""
from __future__ import annotations

import math
import random
import struct

import pytest

from hal.servo_codec import (ServoDecodeError, ServoStream, decode_command, decode_state,
                             encode_command, encode_state)


def _i64(v: int) -> bytes:
    return int(v).to_bytes(8, "little", signed=True)


def _f64(v: float) -> bytes:
    return struct.pack("<d", v)


def hand_state(t_us: int, theta: float, dtheta: float, magic: bytes = b"servopkt") -> bytes:
    return magic + _i64(t_us) + _f64(theta) + _f64(dtheta)


def hand_command(name: bytes, t_us: int, torque: float, pad: bytes = b"\0") -> bytes:
    return b"servopkt" + name + pad * (8 - len(name)) + _i64(t_us) + _f64(torque)


def test_state_both_ways_byte_by_byte():
    raw = hand_state(1_735_000_000_123_456, -12.5, 3.25)
    assert len(raw) == 32
    assert encode_state(1_735_000_000_123_456, -12.5, 3.25) == raw
    s = decode_state(raw)
    assert (s.t_us, s.theta_rad, s.dtheta_rad_s) == (1_735_000_000_123_456, -12.5, 3.25)
    # negative time and the field offsets: t at 8, theta at 16, dtheta at 24
    raw = hand_state(-1, 1.0, -2.0)
    assert raw[8:16] == b"\xff" * 8 and decode_state(raw).t_us == -1
    assert raw[16:24] == bytes.fromhex("000000000000f03f")


@pytest.mark.parametrize("name", [b"start", b"stop", b"torque"])
def test_commands_both_ways_byte_by_byte(name):
    raw = hand_command(name, 42, 0.0625 if name == b"torque" else 0.0)
    assert encode_command(name.decode(), 42, 0.0625 if name == b"torque" else 0.0) == raw
    c = decode_command(raw)
    assert c.cmd == name.decode() and c.t_us == 42
    assert raw[8:16] == name + b"\0" * (8 - len(name))        # NUL padded by this side


def test_box_side_matches_the_name_as_a_prefix_like_the_lab_box():
    # the lab's client copies only the letters into an uninitialised struct
    raw = hand_command(b"stop", 7, 0.0, pad=b"\xa5")
    assert decode_command(raw).cmd == "stop"
    raw = hand_command(b"torque", 7, -0.01, pad=b"Z")
    assert decode_command(raw).torque_nm == -0.01


def test_wrong_magic_truncated_oversized_and_bad_values_are_errors():
    with pytest.raises(ServoDecodeError, match="magic"):
        decode_state(hand_state(1, 0.0, 0.0, magic=b"servopkX"))
    with pytest.raises(ServoDecodeError, match="magic"):
        decode_command(b"SERVOPKT" + hand_command(b"stop", 0, 0.0)[8:])
    for n in (0, 8, 31, 33, 64):
        with pytest.raises(ServoDecodeError, match="bytes"):
            decode_state((hand_state(1, 0.0, 0.0) * 3)[:n])
        with pytest.raises(ServoDecodeError, match="bytes"):
            decode_command((hand_command(b"stop", 0, 0.0) * 3)[:n])
    with pytest.raises(ServoDecodeError, match="non-finite"):
        decode_state(hand_state(1, math.nan, 0.0))
    with pytest.raises(ServoDecodeError, match="non-finite"):
        decode_command(hand_command(b"torque", 1, math.inf))
    with pytest.raises(ServoDecodeError, match="unknown"):
        decode_command(hand_command(b"torqux", 1, 0.0))
    with pytest.raises(ValueError):
        encode_command("brake", 0, 0.0)
    with pytest.raises(ValueError):
        encode_command("torque", 0, math.nan)


def test_stream_cuts_packets_across_any_split_and_stops_on_bad_magic():
    raws = [hand_state(k, 0.1 * k, -0.2 * k) for k in range(5)]
    data = b"".join(raws)
    rng = random.Random(3)
    for _ in range(50):
        st = ServoStream(decode_state)
        cuts = sorted(rng.sample(range(1, len(data)), 6))
        got = []
        for a, b in zip([0] + cuts, cuts + [len(data)]):
            got += st.feed(data[a:b])
        assert [s.t_us for s in got] == list(range(5)) and st.pending == 0
    st = ServoStream(decode_state)
    assert st.feed(raws[0][:20]) == [] and st.pending == 20
    with pytest.raises(ServoDecodeError, match="magic"):
        st.feed(raws[0][20:] + b"garbage!" * 4)


def test_fuzzed_bytes_raise_only_decode_errors():
    rng = random.Random(11)
    base = hand_state(5, 1.0, 2.0) + hand_command(b"torque", 5, 0.01)
    for _ in range(2000):
        b = bytearray(base[:32] if rng.random() < 0.5 else base[32:])
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(32)] = rng.randrange(256)
        for decode in (decode_state, decode_command):
            try:
                decode(bytes(b))
            except ServoDecodeError:
                pass
