"""slcan adapters' status reports as SocketCAN-style error frames (see `hal.can_state`).

Two report formats exist (python-can's slcan bus ignores both):
- `Fxx\\r`, the Lawicel answer to the `F` command: status flags, bit 2 error warning,
  bit 3 data overrun, bit 5 error passive, bit 7 bus error;
- `Exxxxxxxx\\r`, the unsolicited error report of CANable 2.5 style firmware: digit 1 the
  bus status (0 active, 1 warning, 2 passive, 3 bus-off), digit 2 the last protocol error
  (3 = no ACK), digits 3-4 firmware flags, 5-6 / 7-8 the tx / rx error counters (hex).
The simulated robot's slcan server (`sim_hal.slcan_server`) sends both.

`StatusSlcanBus` is `hal.slcan_bulk.BulkSlcanBus` whose received status lines come out of
`recv()` as error frames, and which can ask for the flags (`request_status`).
"""
from __future__ import annotations

import collections

from hal.can_state import CAN_ERR_ACK, CAN_ERR_BUSERROR, BusState, error_frame
from hal.slcan_bulk import BulkSlcanBus

F_ERROR_WARNING = 0x04
F_DATA_OVERRUN = 0x08
F_ERROR_PASSIVE = 0x20
F_BUS_ERROR = 0x80
_E_STATES = {"0": BusState.ACTIVE, "1": BusState.WARNING, "2": BusState.PASSIVE,
             "3": BusState.BUS_OFF}


def is_status_line(text: str) -> bool:
    """An `Fxx` or `Exxxxxxxx` report (terminator included or not)."""
    t = text.rstrip("\r\x07")
    return (len(t) == 3 and t[0] == "F") or (len(t) == 9 and t[0] == "E")


def status_frame(text: str):
    """The error frame of a status line, or None if it is not a well formed one."""
    t = text.rstrip("\r\x07")
    try:
        if len(t) == 3 and t[0] == "F":
            flags = int(t[1:], 16)
            state = (BusState.PASSIVE if flags & F_ERROR_PASSIVE else
                     BusState.WARNING if flags & F_ERROR_WARNING else BusState.ACTIVE)
            return error_frame(state, extra_classes=CAN_ERR_BUSERROR if flags & F_BUS_ERROR else 0)
        if len(t) == 9 and t[0] == "E" and t[1] in _E_STATES:
            tec, rec = int(t[5:7], 16), int(t[7:9], 16)
            extra = CAN_ERR_ACK if t[2] == "3" else (CAN_ERR_BUSERROR if t[2] != "0" else 0)
            return error_frame(_E_STATES[t[1]], tec, rec, extra)
    except ValueError:
        return None
    return None


class _StatusQueue:
    """Wraps python-can's line queue: status lines become error frames on the side."""

    def __init__(self, inner, frames: collections.deque) -> None:
        self._inner, self._frames = inner, frames

    def put_nowait(self, text) -> None:
        if isinstance(text, str) and is_status_line(text):
            frame = status_frame(text)
            if frame is not None:
                self._frames.append(frame)
            return
        self._inner.put_nowait(text)

    def __getattr__(self, name):
        return getattr(self._inner, name)


class StatusSlcanBus(BulkSlcanBus):
    """BulkSlcanBus reporting the adapter's status lines as error frames (module doc)."""

    def __init__(self, *args, **kwargs) -> None:
        self._status_frames: collections.deque = collections.deque()
        super().__init__(*args, **kwargs)
        self._queue = _StatusQueue(self._queue, self._status_frames)

    def _read(self, timeout):
        text = super()._read(timeout)
        if text and is_status_line(text):
            frame = status_frame(text)
            if frame is not None:
                self._status_frames.append(frame)
            return ""
        return text

    def _recv_internal(self, timeout):
        if self._status_frames:
            return self._status_frames.popleft(), False
        msg, filtered = super()._recv_internal(timeout)
        if msg is None and self._status_frames:
            return self._status_frames.popleft(), False
        return msg, filtered

    def request_status(self) -> None:
        """Ask the adapter for its status flags (`F`); the answer arrives via recv()."""
        self._write("F")
