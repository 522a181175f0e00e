"""ODrive CAN Simple frames <-> (node id, message name, signals), from the DBC file.

The frame layouts live in `hal/odrive_cansimple.dbc` (cantools); this module adds the
CAN Simple addressing (arbitration id = node_id << 5 | cmd_id, 11-bit ids) and strict
validation on both sides. No bus I/O here: the codec is tested byte by byte without one.

Contract:
- `encode(node_id, name, signals)` -> `(arbitration_id, data: bytes)`; the signals must be
  exactly the DBC's signals of that message, finite and in range, else `CanEncodeError`.
- `decode(arbitration_id, data, ...)` -> `DecodedFrame`; anything that is not a well
  formed frame of the DBC (extended id, unknown command, wrong length, non-finite float)
  raises `CanDecodeError`. Decoding never returns NaN or inf.
- A Get_* message with the RTR bit set, or with an empty payload (ODrive accepts both),
  decodes as a *request* (`is_request=True`, no signals).

`python-can` is imported only by the `*_message` helpers that build `can.Message`s.
"""
from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping


from hal.interfaces import HalError

#: the DBC shipped with bfly (package data, see pyproject `hal = ["*.dbc"]`)
DEFAULT_DBC = Path(__file__).with_name("odrive_cansimple.dbc")

NODE_ID_BITS = 6           # CAN Simple: 6-bit node id ...
CMD_ID_BITS = 5            # ... and 5-bit command id make the 11-bit arbitration id
MAX_NODE_ID = (1 << NODE_ID_BITS) - 1
MAX_STANDARD_ID = (1 << (NODE_ID_BITS + CMD_ID_BITS)) - 1
FLOAT32_MAX = 3.4028234663852886e38
CLASSIC_CAN_MAX_DLC = 8


class CanCodecError(HalError, ValueError):
    """Base of codec errors (a ValueError: the input was wrong, nothing was sent)."""


class CanDecodeError(CanCodecError):
    """A received frame is not a well formed CAN Simple frame of the DBC."""


class CanEncodeError(CanCodecError):
    """A frame cannot be built from the given node id / name / signals."""


class AxisState(enum.IntEnum):
    """ODrive axis states (Heartbeat.Axis_State, Set_Axis_State)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(enum.IntEnum):
    """Set_Controller_Mode.Control_Mode."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """Set_Controller_Mode.Input_Mode."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class AxisError(enum.IntFlag):
    """ODrive 0.6 error bits (Heartbeat.Axis_Error, Get_Error.Active_Errors)."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class AxisError05(enum.IntFlag):
    """ODrive 0.5.x axis error bits (Heartbeat.Axis_Error of that firmware line)."""

    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


#: firmware line -> its axis error table ("0.6" also covers later firmware)
ERROR_TABLES = {"0.5": AxisError05, "0.6": AxisError}


def firmware_line(major: int, minor: int) -> str:
    """The error-table key of firmware major.minor ("0.5" for 0.5.x and older)."""
    return "0.5" if (major, minor) < (0, 6) else "0.6"


def error_names(code: int, table: str = "0.6") -> str:
    """'DRV_FAULT|ESTOP_REQUESTED' for the set bits of `code` in the error table of
    firmware line `table` ("0.5" or "0.6"); 'NONE' for 0; unknown bits as hex."""
    if code == 0:
        return "NONE"
    names, rest = [], int(code)
    for flag in ERROR_TABLES[table]:
        if flag.value and code & flag.value:
            names.append(flag.name)
            rest &= ~flag.value
    if rest:
        names.append(f"0x{rest:x}")
    return "|".join(names)


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One received CAN Simple frame.

    node_id: 0..63; name: DBC message name; cmd_id: 0..31;
    signals: name -> int or finite float (empty for a request);
    is_request: a Get_* request (RTR, or empty payload) rather than data.
    """

    node_id: int
    name: str
    cmd_id: int
    signals: Mapping[str, float | int] = field(default_factory=dict)
    is_request: bool = False


def _check_node_id(node_id: int) -> None:
    if isinstance(node_id, bool) or not isinstance(node_id, int) or not 0 <= node_id <= MAX_NODE_ID:
        raise CanEncodeError(f"node_id must be an integer 0..{MAX_NODE_ID}, got {node_id!r}")


class CanSimpleCodec:
    """Encoder/decoder for the messages of one DBC file (the bfly CAN Simple subset)."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        import cantools               # here: importing the codec's types stays cheap
        self.dbc_path = Path(dbc_path)
        self._db = cantools.database.load_file(str(self.dbc_path), database_format="dbc",
                                               strict=True)
        self._by_cmd = {m.frame_id: m for m in self._db.messages}
        self._by_name = {m.name: m for m in self._db.messages}
        bad = [m.name for m in self._db.messages if m.frame_id > (1 << CMD_ID_BITS) - 1]
        if bad:
            raise ValueError(f"{self.dbc_path}: command ids must be < 32, not for {bad}")

    # -- introspection ---------------------------------------------------------------
    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def cmd_id(self, name: str) -> int:
        """The 5-bit command id of message `name` (CanEncodeError if unknown)."""
        return self._message(name).frame_id

    def arbitration_id(self, node_id: int, name: str) -> int:
        """node_id << 5 | cmd_id (11-bit standard id)."""
        _check_node_id(node_id)
        return (node_id << CMD_ID_BITS) | self.cmd_id(name)

    def length(self, name: str) -> int:
        """Payload length in bytes the DBC defines for `name`."""
        return self._message(name).length

    def signal_names(self, name: str) -> tuple[str, ...]:
        return tuple(s.name for s in self._message(name).signals)

    def choices(self, name: str, signal: str) -> dict[int, str]:
        """The DBC value table of a signal (value -> label); {} if none."""
        sig = self._message(name).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    def _message(self, name: str):
        try:
            return self._by_name[name]
        except KeyError:
            raise CanEncodeError(f"unknown CAN Simple message {name!r}; "
                                 f"known: {', '.join(sorted(self._by_name))}") from None

    # -- encode ----------------------------------------------------------------------
    def encode(self, node_id: int, name: str,
               signals: Mapping[str, float | int] | None = None) -> tuple[int, bytes]:
        """(arbitration_id, payload) for message `name` to/from node `node_id`.

        Raises CanEncodeError for an unknown name, a bad node id, missing or unknown
        signals, non-finite or out-of-range values.
        """
        arb = self.arbitration_id(node_id, name)
        msg = self._message(name)
        signals = dict(signals or {})
        self._check_signal_set(msg, signals)
        for sig in msg.signals:
            signals[sig.name] = self._checked_value(name, sig, signals[sig.name])
        try:
            data = msg.encode(signals, scaling=True, padding=False, strict=True)
        except Exception as exc:  # cantools EncodeError, struct.error, OverflowError
            raise CanEncodeError(f"{name}: cannot encode {signals!r}: {exc}") from exc
        return arb, bytes(data)

    @staticmethod
    def _check_signal_set(msg, signals: Mapping) -> None:
        expected = {s.name for s in msg.signals}
        missing, unknown = expected - set(signals), set(signals) - expected
        if missing or unknown:
            raise CanEncodeError(
                f"{msg.name}: signals must be exactly {sorted(expected)}; "
                f"missing {sorted(missing)}, unknown {sorted(unknown)}")

    @staticmethod
    def _checked_value(name: str, sig, value):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CanEncodeError(f"{name}.{sig.name}: expected a number, got {value!r}")
        if sig.is_float:
            v = float(value)
            if not math.isfinite(v) or abs(v) > FLOAT32_MAX:
                raise CanEncodeError(f"{name}.{sig.name}: {v!r} is not a finite float32")
            return v
        if isinstance(value, float):
            if not value.is_integer():
                raise CanEncodeError(f"{name}.{sig.name}: expected an integer, got {value!r}")
            value = int(value)
        lo, hi = ((-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed
                  else (0, (1 << sig.length) - 1))
        if not lo <= value <= hi:
            raise CanEncodeError(f"{name}.{sig.name}: {value} outside {lo}..{hi}")
        return int(value)

    def encode_message(self, node_id: int, name: str,
                       signals: Mapping[str, float | int] | None = None):
        """A `can.Message` (standard id, data frame) for `encode(...)`."""
        import can
        arb, data = self.encode(node_id, name, signals)
        return can.Message(arbitration_id=arb, data=data, is_extended_id=False)

    def encode_request(self, node_id: int, name: str):
        """A `can.Message` RTR request for a Get_* message (DLC = its DBC length)."""
        import can
        arb = self.arbitration_id(node_id, name)
        return can.Message(arbitration_id=arb, is_extended_id=False, is_remote_frame=True,
                           dlc=self.length(name))

    # -- decode ----------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: bytes | bytearray = b"",
               is_remote: bool = False, is_extended: bool = False) -> DecodedFrame:
        """Decode one frame; CanDecodeError for anything malformed (see module doc)."""
        if is_extended:
            raise CanDecodeError(f"extended id 0x{arbitration_id:x}: CAN Simple uses 11-bit ids")
        if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= MAX_STANDARD_ID:
            raise CanDecodeError(f"arbitration id {arbitration_id!r} is not an 11-bit id")
        node_id, cmd = arbitration_id >> CMD_ID_BITS, arbitration_id & ((1 << CMD_ID_BITS) - 1)
        msg = self._by_cmd.get(cmd)
        if msg is None:
            raise CanDecodeError(f"unknown command id 0x{cmd:02x} (arbitration id "
                                 f"0x{arbitration_id:03x}, node {node_id})")
        data = bytes(data)
        if is_remote or (not data and msg.length and msg.name.startswith("Get_")):
            return DecodedFrame(node_id, msg.name, cmd, MappingProxyType({}), True)
        if len(data) != msg.length:
            raise CanDecodeError(f"{msg.name} from node {node_id}: {len(data)} data bytes, "
                                 f"expected {msg.length}")
        return DecodedFrame(node_id, msg.name, cmd, self._decode_signals(msg, node_id, data))

    @staticmethod
    def _decode_signals(msg, node_id: int, data: bytes) -> Mapping[str, float | int]:
        try:
            values = msg.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools DecodeError and friends
            raise CanDecodeError(f"{msg.name} from node {node_id}: {exc}") from exc
        for key, v in values.items():
            if isinstance(v, float) and not math.isfinite(v):
                raise CanDecodeError(f"{msg.name} from node {node_id}: {key} is {v!r}")
        return MappingProxyType(dict(values))

    def decode_message(self, msg) -> DecodedFrame:
        """Decode a `can.Message` (error frames and CAN FD frames are refused)."""
        if getattr(msg, "is_error_frame", False):
            raise CanDecodeError("CAN error frame")
        if getattr(msg, "is_fd", False):
            raise CanDecodeError(f"CAN FD frame 0x{msg.arbitration_id:x}: CAN Simple is classic CAN")
        if msg.is_remote_frame:
            return self.decode(msg.arbitration_id, b"", True, msg.is_extended_id)
        return self.decode(msg.arbitration_id, bytes(msg.data), False, msg.is_extended_id)


@functools.lru_cache(maxsize=None)
def default_codec() -> CanSimpleCodec:
    """The shared codec for the shipped DBC (loaded once)."""
    return CanSimpleCodec(DEFAULT_DBC)
