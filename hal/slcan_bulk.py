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

Parsing is linear and bounded (a hostile or broken peer must not hold the interpreter:
the old per-read regex over the whole buffer was quadratic in a line without terminator,
16 KB took 3 s under the GIL). Each chunk is scanned once by C-level regex / split; only
these lines are passed on: well-formed classic frames (``tIIIL..``, ``TIIIIIIIIL..``,
``rIIIL``, ``RIIIIIIIIL``; data length = 2 x DLC hex digits, an optional 4-digit
timestamp) and the adapter's replies and reports (``V1013``, ``v1013``, ``NA1B2``, status
flags ``F00``, error reports ``E00000000``: `hal.slcan_status`). Everything else is
garbage, dropped and counted in `garbage_lines`: a malformed frame (which python-can's own parser would raise
on, killing the reader), any
line longer than `MAX_LINE` bytes (longer than any slcan frame: its bytes are discarded as
they arrive, never buffered), non-ASCII lines. Empty lines (the adapter's OK, a bare CR or
BEL) carry nothing and are dropped uncounted. `garbage_bytes` counts the bytes dropped.
"""
from __future__ import annotations

import re
import select
import socket
import time

import serial

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

#: longest line passed on: 'T' + 8 id + 1 dlc + 16 data + 4 timestamp = 30 characters
MAX_LINE = 30
_RECV_SIZE = 1 << 16
_TO_CR = bytes.maketrans(b"\x07", b"\r")
#: lines to pass on, each after a terminator and ended by one (not consumed): classic
#: frames, and the replies python-can reads (version V/v, serial number N), the status
#: flags F and the error reports E (`hal.slcan_status`)
_FRAME = re.compile(rb"\r([tTrR][0-9A-Fa-f]{4,29})(?=\r)")
_REPLY = re.compile(rb"\r([Vv][0-9A-Fa-f]{4}|N[0-9A-Za-z]{4}|F[0-9A-Fa-f]{2}|E[0-9A-Fa-f]{8})(?=\r)")
_REPLY_STARTS = (b"\rV", b"\rv", b"\rN", b"\rF", b"\rE")
_ACK_STARTS = (b"\rz\r", b"\rZ\r")
#: byte masks for counting the acknowledgement lines with integer bit operations
_CR_MASK = bytes(1 if i == 13 else 0 for i in range(256))
_ACK_MASK = bytes(1 if i in b"zZ" else 0 for i in range(256))
_ID_DIGITS = {"t": 3, "r": 3, "T": 8, "R": 8}


def well_formed(text: str) -> bool:
    """True if `text` (one line, no terminator) is a classic slcan frame python-can parses
    without error: id of 3 / 8 hex digits (<= 0x7FF / 0x1FFFFFFF), DLC 0..8, exactly 2 x
    DLC data hex digits (none for r/R), optionally 4 timestamp hex digits; or a reply
    (V/v/N/F/E: not a frame)."""
    kind = text[0]
    n = _ID_DIGITS.get(kind)
    if n is None:
        return True
    if len(text) < 2 + n or not "0" <= text[1 + n] <= "8":
        return False
    if int(text[1:1 + n], 16) > (0x7FF if n == 3 else 0x1FFFFFFF):
        return False
    data = 0 if kind in "rR" else 2 * int(text[1 + n])
    return len(text) - 2 - n in (data, data + 4)


class BulkSlcanBus(slcanBus):
    """`slcanBus` whose receive side reads all waiting bytes per call (see module doc).

    idle_wait_s: how long one blocking read waits for a first byte while nothing is
    pending (python-can's serial timeout is 1 ms; arrivals wake the select at once, so
    this only sets how often an idle reader wakes, and by how much `_read` may overrun a
    shorter `timeout`).
    """

    def __init__(self, *args, idle_wait_s: float = 0.01, **kwargs) -> None:
        self._filter = LineFilter()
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
        self._filter.take(chunk, self._queue.put_nowait)

    @property
    def garbage_lines(self) -> int:
        """Lines dropped as garbage so far (see the module doc)."""
        return self._filter.garbage_lines

    @property
    def garbage_bytes(self) -> int:
        return self._filter.garbage_bytes

    def _split(self) -> str | None:
        """The next complete message parsed so far (later ones stay queued), or None."""
        q = self._queue
        return q.get_nowait() if q.qsize() else None


class LineFilter:
    """The linear, bounded slcan line splitter and filter (see the module doc).

    take(chunk, put): feed received bytes; put(line) gets each good line in order.
    garbage_lines / garbage_bytes: what was dropped. Holds at most MAX_LINE bytes of a
    partial line.
    """

    def __init__(self) -> None:
        self._partial = bytearray()
        self._discarding = False         # inside a line longer than MAX_LINE
        self.garbage_lines = 0
        self.garbage_bytes = 0

    def take(self, chunk: bytes, put) -> None:
        """Parse `chunk` (with the partial line kept from before) in one linear pass:
        each well-formed line (a str, CR-terminated) goes to put(line), garbage is
        dropped and counted."""
        if not chunk:
            return
        if self._discarding:                 # inside an overlong line: skip to its end
            cut = _first_terminator(chunk)
            if cut < 0:
                self.garbage_bytes += len(chunk)
                return
            self.garbage_bytes += cut
            self.garbage_lines += 1
            self._discarding = False
            chunk = chunk[cut + 1:]
        data = bytes(self._partial) + chunk
        self._partial.clear()
        last = max(data.rfind(b"\r"), data.rfind(b"\x07"))
        rest = data[last + 1:]
        if len(rest) > MAX_LINE:
            self._discarding = True
            self.garbage_bytes += len(rest)
        else:
            self._partial.extend(rest)
        if last >= 0:
            self._lines(data[:last + 1], put)

    def _lines(self, complete: bytes, put) -> None:
        """Pass on the good lines of `complete` (it ends with a terminator); count the rest.

        C-level passes only (translate, replace, regex scans, counts) plus Python work per
        good line: BEL is read as CR (python-can ignores the terminator of a frame);
        empty lines and the transmit acknowledgements z / Z are dropped uncounted."""
        t = b"\r" + complete.translate(_TO_CR)
        while b"\r\r" in t:                  # drop empty lines (halves every run of CRs)
            t = t.replace(b"\r\r", b"\r")
        found = [(m.start(), m.group(1)) for m in _FRAME.finditer(t)]
        if any(r in t for r in _REPLY_STARTS):
            found = sorted(found + [(m.start(), m.group(1)) for m in _REPLY.finditer(t)])
        good = good_bytes = 0
        for _, raw in found:
            text = raw.decode("ascii")
            if well_formed(text):
                put(text + "\r")
                good += 1
                good_bytes += len(text)
        acks = _count_acks(t) if any(a in t for a in _ACK_STARTS) else 0
        lines = t.count(b"\r") - 1                 # every line in t is non-empty
        self.garbage_lines += lines - good - acks
        self.garbage_bytes += len(t) - lines - 1 - good_bytes - acks


def _count_acks(t: bytes) -> int:
    """How many lines of `t` (no empty lines; starts and ends with CR) are exactly z or Z:
    positions i with CR, z/Z, CR at i, i+1, i+2 (overlapping), by bit operations on the
    big-endian integers of byte masks (byte i at bit 8 * (len - 1 - i))."""
    cr = int.from_bytes(t.translate(_CR_MASK), "big")
    ack = int.from_bytes(t.translate(_ACK_MASK), "big")
    return (cr & (ack << 8) & (cr << 16)).bit_count()


def _first_terminator(data: bytes) -> int:
    """Index of the first CR or BEL in `data`, -1 if none."""
    hits = [i for i in (data.find(b"\r"), data.find(b"\x07")) if i >= 0]
    return min(hits) if hits else -1
