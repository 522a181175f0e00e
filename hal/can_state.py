"""CAN controller state from error frames: error-active, warning, error-passive, bus-off.

SocketCAN delivers the controller's state changes as *error frames* (python-can:
`Message.is_error_frame`), laid out by linux/can/error.h: the arbitration id holds the
error classes (CAN_ERR_BUSOFF 0x40, CAN_ERR_CRTL 0x04 with the controller status in
data[1], CAN_ERR_RESTARTED 0x100, ...), data[6] / data[7] the transmit / receive error
counters. slcan adapters have no error frames; `hal.slcan_status` turns their status
reports into the same frames, so everything downstream reads one format.

Contract:
- `decode_error_frame(msg)` -> `BusEvent` (never raises for any error frame);
- `error_frame(state, ...)` builds such a frame (the simulated bus injects them);
- `recovery_hint(interface, channel, bitrate)` is the text a user needs to get the bus back.
A bus-off or error-passive event is a fault (`BusEvent.is_fault`): the robot stops.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

# linux/can/error.h: error classes (in the arbitration id of an error frame)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1] for CAN_ERR_CRTL
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_CLASS_NAMES = ((CAN_ERR_TX_TIMEOUT, "tx timeout"), (CAN_ERR_LOSTARB, "lost arbitration"),
                (CAN_ERR_CRTL, "controller"), (CAN_ERR_PROT, "protocol violation"),
                (CAN_ERR_TRX, "transceiver"), (CAN_ERR_ACK, "no ACK"),
                (CAN_ERR_BUSOFF, "bus-off"), (CAN_ERR_BUSERROR, "bus error"),
                (CAN_ERR_RESTARTED, "restarted"))


class BusState(enum.Enum):
    """The CAN controller's fault confinement state (ISO 11898-1)."""

    ACTIVE = "error-active"
    WARNING = "error-warning"
    PASSIVE = "error-passive"
    BUS_OFF = "bus-off"


@dataclass(frozen=True)
class BusEvent:
    """One decoded error frame.

    state: the controller state it reports, or None if it reports none (a protocol
    error, a lost arbitration ...). classes: the error class names. tx_errors /
    rx_errors: error counters if the frame carries them, else None.
    """

    state: BusState | None
    classes: tuple[str, ...]
    tx_errors: int | None = None
    rx_errors: int | None = None

    @property
    def is_fault(self) -> bool:
        """Bus-off or error-passive: the bus cannot be trusted with a torque loop."""
        return self.state in (BusState.BUS_OFF, BusState.PASSIVE)

    def describe(self) -> str:
        what = self.state.value if self.state else "error"
        extra = [c for c in self.classes if c not in ("controller", what)]
        cnt = (f", error counters tx {self.tx_errors} rx {self.rx_errors}"
               if self.tx_errors is not None else "")
        return f"{what}{' (' + ', '.join(extra) + ')' if extra else ''}{cnt}"


def _state_of(arb: int, data: bytes) -> BusState | None:
    if arb & CAN_ERR_BUSOFF:
        return BusState.BUS_OFF
    ctrl = data[1] if arb & CAN_ERR_CRTL and len(data) > 1 else 0
    if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        return BusState.PASSIVE
    if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
        return BusState.WARNING
    if ctrl & CAN_ERR_CRTL_ACTIVE or arb & CAN_ERR_RESTARTED:
        return BusState.ACTIVE
    return None


def decode_error_frame(msg) -> BusEvent:
    """The BusEvent of a python-can error frame (linux/can/error.h layout)."""
    arb = int(msg.arbitration_id)
    data = bytes(msg.data or b"")
    classes = tuple(name for bit, name in _CLASS_NAMES if arb & bit)
    tx = rx = None
    if len(data) >= 8 and (arb & CAN_ERR_CNT or arb & CAN_ERR_CRTL):
        tx, rx = data[6], data[7]
    return BusEvent(_state_of(arb, data), classes, tx, rx)


def error_frame(state: BusState, tx_errors: int = 0, rx_errors: int = 0, extra_classes: int = 0):
    """A SocketCAN-style error frame reporting `state` (for the simulated bus)."""
    import can
    ctrl = {BusState.ACTIVE: CAN_ERR_CRTL_ACTIVE, BusState.WARNING: CAN_ERR_CRTL_TX_WARNING,
            BusState.PASSIVE: CAN_ERR_CRTL_TX_PASSIVE, BusState.BUS_OFF: 0}[state]
    arb = CAN_ERR_CNT | extra_classes
    arb |= CAN_ERR_BUSOFF if state is BusState.BUS_OFF else CAN_ERR_CRTL
    data = bytes([0, ctrl, 0, 0, 0, 0, min(tx_errors, 255), min(rx_errors, 255)])
    return can.Message(arbitration_id=arb, is_error_frame=True, is_extended_id=False,
                       dlc=8, data=data)


def recovery_hint(interface: str, channel: str, bitrate: int) -> str:
    """What the user does to get a faulted bus back (and to find the cause)."""
    dev = channel if interface == "socketcan" else "can0"
    cause = ("check the wiring, 120 ohm termination at both ends, that the drive is powered "
             f"and set to the same bitrate ({bitrate} bit/s)")
    ip = (f"`ip link set {dev} type can restart-ms 100` (automatic restart), or "
          f"`ip link set {dev} down && ip link set {dev} up type can bitrate {bitrate}`")
    if interface == "slcan":
        return (f"{cause}; then re-plug or re-open the slcan adapter (bfly opens it afresh "
                f"on the next run; with slcand/SocketCAN: {ip})")
    if interface == "socketcan":
        return f"{cause}; then {ip}"
    return f"{cause}; on a SocketCAN interface recover with {ip}"
