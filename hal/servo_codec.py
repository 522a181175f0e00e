"""The servo box's packets (the paper's rig: the drive behind a TCP servo box).

Both directions are fixed 32-byte little-endian structs, 8-byte aligned, declared once
here (`STATE`, `COMMAND`):

  state from the box   magic[8] = b"servopkt" | int64 t (us, the box's clock)
                       | double theta (rad, multi-turn) | double dtheta (rad/s)
  command to the box   magic[8] = b"servopkt" | cmd[8] = "start" / "stop" / "torque"
                       (NUL padded) | int64 t (us, the sender's epoch time) | double torque (N*m)

The client sends `start` after connecting, then one `torque` per state packet; `stop`
ends. A packet whose magic differs is an error (the stream lost its alignment or the peer
is not a servo box). The lab's own client copies only the command's letters into an
uninitialised struct, so the bytes after the name may be anything: the box side
(`decode_command`) matches the name as a prefix, as the lab's box does; this side always
writes NUL padding.

`ServoStream` cuts a TCP byte stream into packets of one kind.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

MAGIC = b"servopkt"
#: state: magic, t (us), theta (rad), dtheta (rad/s)
STATE = struct.Struct("<8sqdd")
#: command: magic, cmd name (NUL padded), t (us), torque (N*m)
COMMAND = struct.Struct("<8s8sqd")
PACKET_SIZE = 32
COMMANDS = ("start", "stop", "torque")
assert STATE.size == COMMAND.size == PACKET_SIZE


class ServoDecodeError(ValueError):
    """A packet that is not a valid servo-box packet (wrong magic, size, command, value)."""


@dataclass(frozen=True, slots=True)
class ServoState:
    """One state packet: t_us (the box's time, us), theta_rad, dtheta_rad_s."""

    t_us: int
    theta_rad: float
    dtheta_rad_s: float


@dataclass(frozen=True, slots=True)
class ServoCommand:
    """One command packet: cmd ("start", "stop", "torque"), t_us, torque_nm."""

    cmd: str
    t_us: int
    torque_nm: float = 0.0


def encode_state(t_us: int, theta_rad: float, dtheta_rad_s: float) -> bytes:
    """The 32 bytes of a state packet."""
    return STATE.pack(MAGIC, int(t_us), float(theta_rad), float(dtheta_rad_s))


def decode_state(data: bytes) -> ServoState:
    """32 bytes -> ServoState; ServoDecodeError for a wrong size or magic or a non-finite
    angle or velocity."""
    if len(data) != PACKET_SIZE:
        raise ServoDecodeError(f"state packet of {len(data)} bytes, expected {PACKET_SIZE}")
    magic, t, theta, dtheta = STATE.unpack(data)
    if magic != MAGIC:
        raise ServoDecodeError(f"state packet with a wrong magic {magic!r} (expected {MAGIC!r})")
    if not (math.isfinite(theta) and math.isfinite(dtheta)):
        raise ServoDecodeError(f"state packet with a non-finite theta {theta!r} or dtheta {dtheta!r}")
    return ServoState(t, theta, dtheta)


def encode_command(cmd: str, t_us: int, torque_nm: float = 0.0) -> bytes:
    """The 32 bytes of a command packet (ValueError for an unknown command or a
    non-finite torque)."""
    if cmd not in COMMANDS:
        raise ValueError(f"unknown servo command {cmd!r}; known: {COMMANDS}")
    if not math.isfinite(torque_nm):
        raise ValueError(f"non-finite torque {torque_nm!r}")
    return COMMAND.pack(MAGIC, cmd.encode("ascii"), int(t_us), float(torque_nm))


def decode_command(data: bytes) -> ServoCommand:
    """32 bytes -> ServoCommand (the box's side); ServoDecodeError for a wrong size or
    magic, an unknown command or a non-finite torque."""
    if len(data) != PACKET_SIZE:
        raise ServoDecodeError(f"command packet of {len(data)} bytes, expected {PACKET_SIZE}")
    magic, name, t, torque = COMMAND.unpack(data)
    if magic != MAGIC:
        raise ServoDecodeError(f"command packet with a wrong magic {magic!r} (expected {MAGIC!r})")
    for cmd in COMMANDS:
        if name.startswith(cmd.encode("ascii")):
            break
    else:
        raise ServoDecodeError(f"unknown servo command {name!r}")
    if not math.isfinite(torque):
        raise ServoDecodeError(f"command packet with a non-finite torque {torque!r}")
    return ServoCommand(cmd, t, torque)


class ServoStream:
    """Cuts a byte stream into 32-byte packets and decodes them with `decode`
    (`decode_state` or `decode_command`). `feed(data)` returns the packets completed;
    a bad packet raises ServoDecodeError (the stream cannot be trusted after it)."""

    def __init__(self, decode) -> None:
        self._decode = decode
        self._buf = bytearray()

    def feed(self, data: bytes) -> list:
        buf = self._buf
        buf += data
        n = len(buf) // PACKET_SIZE * PACKET_SIZE
        if n == 0:
            return []
        chunk = bytes(buf[:n])
        del buf[:n]
        return [self._decode(chunk[i:i + PACKET_SIZE]) for i in range(0, n, PACKET_SIZE)]

    @property
    def pending(self) -> int:
        """Bytes of an incomplete packet waiting for the rest."""
        return len(self._buf)


__all__ = ["COMMAND", "COMMANDS", "MAGIC", "PACKET_SIZE", "STATE", "ServoCommand",
           "ServoDecodeError", "ServoState", "ServoStream", "decode_command", "decode_state",
           "encode_command", "encode_state"]
