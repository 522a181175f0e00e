"""python-can's slcan interface with a receive path that reads what has arrived at once.

`can.interfaces.slcan.slcanBus._read` takes one byte per `serial.read(1)` call - on a
`socket://` URL that is a `select` and a `recv` per byte, ~25 per frame - and wakes every
1 ms (its serial timeout) while the line is idle. At 500 encoder frames per second that
reader thread holds the interpreter often enough to delay the control loop by tens of
milliseconds. `BulkSlcanBus` keeps everything else of python-can's bus (open/close
commands, bit rates, the ASCII frame parsing in `_recv_internal`, `send`) and replaces only
`_read`: one read of everything waiting per wake-up (for `socket://` one `recv` on
pyserial's socket, whose `in_waiting` only says 0 or 1; for a serial port
`read(in_waiting)`), the complete slcan messages split off (terminated by CR, or BEL for an
error), extras queued for the following `recv` calls - the queue python-can's own
`_recv_internal` already reads first. The reader blocks in `select` for up to 10 ms when
nothing is pending instead of polling each 1 ms.

Contract of `_read(timeout)`: the next complete message as a str (terminator included, as
python-can returns it), or None after `timeout` s (None = wait forever) without one.
"""
from __future__ import annotations

import re
import select
import socket
import time

import serial

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

#: one slcan message: anything up to and including CR (OK / end of frame) or BEL (error)
_MESSAGE = re.compile(rb"[^\r\x07]*[\r\x07]")
_RECV_SIZE = 1 << 16
_MAX_BUFFER = 1 << 16                # a line without terminators this long is garbage


class BulkSlcanBus(slcanBus):
    """`slcanBus` whose receive side reads all waiting bytes per call (see module doc).

    idle_wait_s: how long one blocking read waits for a first byte while nothing is
    pending (python-can's serial timeout is 1 ms; arrivals wake the select at once, so
    this only sets how often an idle reader wakes, and by how much `_read` may overrun a
    shorter `timeout`).
    """

    def __init__(self, *args, idle_wait_s: float = 0.01, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.idle_wait_s = idle_wait_s
        self.serialPortOrig.timeout = idle_wait_s

    def _read(self, timeout: float | None) -> str | None:
        """See the module doc; a failing port raises can.CanOperationError (as python-can)."""
        with error_check("Could not read from serial device"):
            return self._read_port(timeout)

    def _read_port(self, timeout: float | None) -> str | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        first = True
        while True:
            got = self._split()
            if got is not None:
                return got
            left = self.idle_wait_s if deadline is None else deadline - time.monotonic()
            if left <= 0 and not first:
                return None
            first = False
            self._take(self._chunk(min(max(left, 0.0), self.idle_wait_s)))

    def _chunk(self, wait_s: float) -> bytes:
        """Whatever has arrived, waiting up to wait_s for a first byte (b"" if none).

        pyserial's `socket://` port reports `in_waiting` as 0/1 (readable or not), so its
        socket is read directly (one recv of all that is there); a real serial port
        reports the byte count."""
        port = self.serialPortOrig
        sock = getattr(port, "_socket", None)
        if isinstance(sock, socket.socket):
            ready, _, _ = select.select([sock], [], [], wait_s)
            if not ready:
                return b""
            data = sock.recv(_RECV_SIZE)
            if not data:
                raise serial.SerialException("socket disconnected")
            return data
        waiting = port.in_waiting
        if waiting:
            return port.read(waiting)
        return port.read(1) if wait_s > 0 else b""     # blocks up to idle_wait_s

    def _take(self, chunk: bytes) -> None:
        self._buffer.extend(chunk)
        if len(self._buffer) > _MAX_BUFFER:
            self._buffer.clear()

    def _split(self) -> str | None:
        """The first complete message in the buffer (later ones queued), or None."""
        buf = self._buffer
        first = None
        end = 0
        for m in _MESSAGE.finditer(buf):
            text = m.group().decode("ascii", errors="replace")
            if first is None:
                first = text
            else:
                self._queue.put_nowait(text)
            end = m.end()
        if end:
            del buf[:end]
        return first
