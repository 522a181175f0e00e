"""Opening a python-can bus from typed config, with non-blocking drain and recording.

`CanLink` wraps one `can.BusABC` for a single user thread (the control loop):

- `send(msg)` transmits (and records); a failing bus raises `CanLinkError`.
- `drain()` returns every frame that has arrived, without blocking.
- error frames (SocketCAN's, or an slcan adapter's status reports, see `hal.can_state`)
  are taken out of the traffic: counted (`stats["error_frames"]`), the controller state
  kept in `bus_state`, and a bus-off or error-passive state reported in `bus_fault` with
  the recovery hint (ENOBUFS on send, SocketCAN's "No buffer space available", too);
- optional recording of all traffic (rx and tx) with python-can's `can.Logger`
  (`.blf`, `.asc`, `.log`, `.csv`, `.trc`), flushed on `close()`; frames are recorded
  without their channel name, and a failing recorder never breaks the traffic.

Most interfaces (virtual, socketcan) answer `recv(timeout=0)` with a whole frame at
once; python-can's `slcan` reads its serial line one byte per call with a zero timeout,
so for it a small reader thread fills a queue instead (`rx_thread="auto"`), and the bus is
`hal.slcan_bulk.BulkSlcanBus`, python-can's slcan bus reading all waiting bytes per call. For slcan
over TCP the channel is a pyserial URL, `socket://127.0.0.1:PORT` (loopback only).

python-can is imported when a bus is opened, not when this module is imported.
"""
from __future__ import annotations

import collections
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Literal

from gains.config_validation import require_positive
from hal.can_state import BusEvent, BusState, decode_error_frame, recovery_hint
from hal.interfaces import BackendUnavailable, HalError

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
RECORD_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".trc")
#: interfaces whose recv() reads partial frames with a zero timeout
_THREADED_BY_DEFAULT = ("slcan",)


class CanLinkError(HalError):
    """The bus could not be opened, or failed while sending / receiving."""


@dataclass(frozen=True)
class CanBusConfig:
    """Which python-can bus to open.

    interface: python-can interface name ("virtual", "socketcan", "slcan", ...).
    channel: interface channel: virtual channel name, "vcan0"/"can0", or for slcan a
      serial port or `socket://127.0.0.1:PORT`.
    bitrate: nominal bit rate, bit/s (ignored by virtual; socketcan takes it from
      `ip link`).
    record_path: if not empty, record all traffic to this file (.blf/.asc/.log/.csv/.trc).
    rx_thread: "auto" (a reader thread for slcan only), "on" or "off".
    slcan_sleep_after_open_s: python-can waits this long after opening an slcan serial
      port (USB adapters that reset on open need ~2 s; a TCP socket needs 0).
    slcan_reader: "bulk" (`hal.slcan_bulk`: all waiting bytes per read) or "python-can"
      (python-can's own byte-per-call reader, kept for comparison in `bfly bench`).
    node_filter: a CAN Simple node id (0..63) whose frames alone the bus delivers: on
      SocketCAN a kernel-side filter (python-can `can_filters`, CAN_RAW_FILTER; error
      frames still pass), so other nodes' traffic never wakes the loop's process; other
      interfaces are not filtered (python-can would filter in Python, after the read, and
      drop an slcan adapter's status reports); None: everything.
    """

    interface: str = "virtual"
    channel: str = "bfly"
    bitrate: int = 1_000_000
    record_path: str = ""
    rx_thread: Literal["auto", "on", "off"] = "auto"
    slcan_sleep_after_open_s: float = 0.0
    slcan_reader: Literal["bulk", "python-can"] = "bulk"
    node_filter: int | None = None

    def __post_init__(self) -> None:
        if not self.interface:
            raise ValueError("interface must not be empty")
        if not self.channel:
            raise ValueError("channel must not be empty")
        if isinstance(self.bitrate, bool) or self.bitrate <= 0:
            raise ValueError(f"bitrate must be > 0 bit/s, got {self.bitrate!r}")
        if self.rx_thread not in ("auto", "on", "off"):
            raise ValueError(f"rx_thread must be auto/on/off, got {self.rx_thread!r}")
        if self.slcan_reader not in ("bulk", "python-can"):
            raise ValueError(f"slcan_reader must be bulk/python-can, got {self.slcan_reader!r}")
        require_positive("slcan_sleep_after_open_s", self.slcan_sleep_after_open_s,
                         allow_zero=True)
        if self.record_path and not self.record_path.lower().endswith(RECORD_SUFFIXES):
            raise ValueError(f"record_path {self.record_path!r}: suffix must be one of "
                             f"{', '.join(RECORD_SUFFIXES)}")
        check_loopback_url(self.channel)
        if self.node_filter is not None and not (
                isinstance(self.node_filter, int) and 0 <= self.node_filter <= 63):
            raise ValueError(f"node_filter must be a node id 0..63 or None, got {self.node_filter!r}")

    def can_filters(self) -> list[dict] | None:
        """python-can's can_filters for node_filter on SocketCAN (node id = bits 10..5 of the
        11-bit id), else None."""
        if self.node_filter is None or self.interface != "socketcan":
            return None
        return [{"can_id": self.node_filter << 5, "can_mask": 0x7E0, "extended": False}]

    @property
    def uses_rx_thread(self) -> bool:
        if self.rx_thread == "auto":
            return self.interface in _THREADED_BY_DEFAULT
        return self.rx_thread == "on"


def check_loopback_url(channel: str) -> None:
    """Refuse a `socket://HOST:PORT` channel whose host is not loopback (ValueError)."""
    if not channel.startswith("socket://"):
        return
    parts = urllib.parse.urlsplit(channel)
    if parts.hostname not in LOOPBACK_HOSTS:
        raise ValueError(f"channel {channel!r}: only loopback hosts "
                         f"({', '.join(LOOPBACK_HOSTS)}) are allowed")
    if parts.port is None:
        raise ValueError(f"channel {channel!r}: expected socket://127.0.0.1:PORT")


def _import_can():
    try:
        import can
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BackendUnavailable("the CAN backend needs python-can: pip install python-can") from exc
    return can


def open_python_can_bus(cfg: CanBusConfig):
    """A raw `can.BusABC` for `cfg` (CanLinkError if it cannot be opened)."""
    can = _import_can()
    kwargs: dict = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface == "slcan":
        kwargs.update(bitrate=cfg.bitrate, sleep_after_open=cfg.slcan_sleep_after_open_s)
    elif cfg.interface not in ("virtual", "socketcan"):
        kwargs["bitrate"] = cfg.bitrate
    if cfg.can_filters() is not None:
        kwargs["can_filters"] = cfg.can_filters()
    try:
        if cfg.interface == "slcan" and cfg.slcan_reader == "bulk":
            from hal.slcan_status import StatusSlcanBus
            del kwargs["interface"]
            bus = StatusSlcanBus(**kwargs)
        else:
            bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise CanLinkError(f"cannot open CAN bus {cfg.interface}:{cfg.channel}: "
                           f"{_open_failure(cfg, exc)}") from exc
    _no_delay(bus)
    return bus


def _open_failure(cfg: CanBusConfig, exc: Exception) -> str:
    """Why opening failed, in words: an slcan TCP peer that hangs up at once (python-can
    says "Could not write to serial device") is a server refusing a second client."""
    if cfg.interface == "slcan" and cfg.channel.startswith("socket://") \
            and "Could not write" in str(exc):
        return (f"the slcan server closed the connection at once ({exc}); a simulated "
                f"robot (`bfly sim-robot`) serves one controller at a time - is another "
                f"controller connected to it?")
    return str(exc)


def _no_delay(bus) -> None:
    """slcan over socket://: switch off Nagle's algorithm on pyserial's TCP socket.

    Without TCP_NODELAY every small write (a torque command) waits for the peer's ACK of
    the previous one - with delayed ACKs up to ~40 ms of extra command latency, which the
    unstable plant does not survive. pyserial's socket handler does not set it.
    """
    import socket
    sock = getattr(getattr(bus, "serialPortOrig", None), "_socket", None)
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass


def _no_buffer_space(exc: BaseException) -> bool:
    """ENOBUFS anywhere in the exception chain (SocketCAN's bus-off / no-ACK symptom)."""
    import errno
    while exc is not None:
        if getattr(exc, "errno", None) == errno.ENOBUFS or "No buffer space" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _shutdown_bus(bus) -> None:
    """bus.shutdown(), also releasing slcan's serial port if its goodbye ('C') fails."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - a dead peer must not leak the port
        port = getattr(bus, "serialPortOrig", None)
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001
                pass


class CanLink:
    """One python-can bus for one user thread: send, non-blocking drain, recording.

    bus: an open `can.BusABC`. owns_bus: shut it down on `close()`.
    rx_thread: read in a background thread (needed for slcan, see module doc).
    record_path: record every received and sent frame with `can.Logger`.
    send_timeout_s: the `timeout` passed to `bus.send` (None: the interface's blocking
      default; used for slcan, whose pyserial write timeout fires spuriously when the
      thread is descheduled, even after every byte was written).
    """

    RX_QUEUE_MAX = 100_000
    RX_THREAD_POLL_S = 0.05
    #: default longest wait for a full transmit queue (then it is a link failure)
    SEND_TIMEOUT_S = 0.01

    def __init__(self, bus, *, owns_bus: bool = False, rx_thread: bool = False,
                 record_path: str = "", description: str = "",
                 send_timeout_s: float | None = SEND_TIMEOUT_S,
                 hint: str = "") -> None:
        self._bus = bus
        self._hint = hint or recovery_hint("", "can0", 1_000_000)
        self.bus_state: BusState | None = None
        self.bus_fault: str | None = None
        self.last_bus_event: BusEvent | None = None
        self._send_timeout_s = send_timeout_s
        self._owns_bus = owns_bus
        self.description = description or str(getattr(bus, "channel_info", "can"))
        self._failed: str | None = None
        self._closed = False
        self._stats = collections.Counter()
        self._logger = _import_can().Logger(record_path) if record_path else None
        self._queue: collections.deque | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if rx_thread:
            self._queue = collections.deque()
            # the receive thread must get the interpreter within a control period: Python's
            # default 5 ms switch interval would let a busy loop thread starve it (a dead
            # link then shows up ticks late); 0.2 ms costs nothing measurable
            if sys.getswitchinterval() > 2e-4:
                sys.setswitchinterval(2e-4)
            self._thread = threading.Thread(target=self._rx_loop, daemon=True,
                                            name=f"CanLink rx {self.description}")
            self._thread.start()

    @classmethod
    def open(cls, cfg: CanBusConfig) -> "CanLink":
        """Open the bus `cfg` names (CanLinkError / BackendUnavailable on failure)."""
        bus = open_python_can_bus(cfg)
        try:
            return cls(bus, owns_bus=True, rx_thread=cfg.uses_rx_thread,
                       record_path=cfg.record_path,
                       description=f"{cfg.interface}:{cfg.channel}",
                       send_timeout_s=None if cfg.interface == "slcan" else cls.SEND_TIMEOUT_S,
                       hint=recovery_hint(cfg.interface, cfg.channel, cfg.bitrate))
        except Exception:
            _shutdown_bus(bus)
            raise

    # -- traffic -----------------------------------------------------------------------
    @property
    def bus(self):
        return self._bus

    def io_threads(self) -> list[tuple[str, int]]:
        """[(name, native thread id)] of the receive thread while it runs, else []."""
        th = self._thread
        return [(th.name, th.native_id)] if th is not None and th.is_alive() else []

    @property
    def failed(self) -> str | None:
        """Why the bus stopped working (send or receive error), or None."""
        return self._failed

    def send(self, msg) -> None:
        """Transmit `msg` (CanLinkError if the link is closed, the bus fails or its
        transmit queue stays full for send_timeout_s)."""
        if self._closed:
            raise CanLinkError(f"CAN link {self.description} is closed")
        try:
            self._bus.send(msg, timeout=self._send_timeout_s)
        except Exception as exc:  # can.CanError, serial errors, OSError
            self._stats["tx_errors"] += 1
            why = f"send failed on {self.description}: {exc}"
            if _no_buffer_space(exc):
                why += (" - the CAN controller is bus-off or no node acknowledges its frames "
                        f"(transmit queue full). Recover: {self._hint}")
            self._failed = self._failed or why
            raise CanLinkError(self._failed) from exc
        self._stats["tx"] += 1
        if self._logger is not None:
            msg.timestamp = time.time()
            self._record(msg)

    def drain(self, max_frames: int = 10_000) -> list:
        """All frames received since the last call (at most max_frames); never blocks.

        A receive failure is recorded in `failed` (and the frames so far returned).
        """
        if self._closed:
            return []
        out = self._drain_queue(max_frames) if self._queue is not None else self._poll(max_frames)
        if self._logger is not None:
            for msg in out:
                self._record(msg)
        if any(m.is_error_frame for m in out):
            out = [m for m in out if not (m.is_error_frame and self._on_error_frame(m))]
        self._stats["rx"] += len(out)
        return out

    def _on_error_frame(self, msg) -> bool:
        """Count an error frame and take the state it reports (always True: consumed)."""
        ev = decode_error_frame(msg)
        self._stats["error_frames"] += 1
        self.last_bus_event = ev
        if ev.state is not None:
            self.bus_state = ev.state
        if ev.is_fault and self.bus_fault is None:
            self.bus_fault = (f"CAN {ev.state.value} on {self.description}: {ev.describe()}. "
                              f"The robot was stopped. Recover: {self._hint}")
        return True

    def request_status(self) -> bool:
        """Ask an slcan adapter for its status flags (answer: an error frame in drain);
        False if the bus cannot be asked (SocketCAN reports changes by itself)."""
        ask = getattr(self._bus, "request_status", None)
        if ask is None or self._closed:
            return False
        try:
            ask()
        except Exception:  # noqa: BLE001 - a status query must not break the link
            return False
        return True

    def _record(self, msg) -> None:
        """Log one frame; a failing recorder is counted, never breaks the traffic."""
        if isinstance(msg.channel, str):
            # python-can's BLF writer turns trailing digits of a channel name into a
            # 16-bit channel number (and fails on 'bfly-123456'): record it unnamed
            msg.channel = None
        try:
            self._logger.on_message_received(msg)
        except Exception:  # noqa: BLE001
            self._stats["record_errors"] += 1

    def _drain_queue(self, max_frames: int) -> list:
        out = []
        q = self._queue
        while q and len(out) < max_frames:
            out.append(q.popleft())
        return out

    def _poll(self, max_frames: int) -> list:
        out = []
        while len(out) < max_frames and self._failed is None:
            try:
                msg = self._bus.recv(timeout=0)
            except Exception as exc:  # noqa: BLE001
                self._stats["rx_errors"] += 1
                self._failed = f"receive failed on {self.description}: {exc}"
                break
            if msg is None:
                break
            out.append(msg)
        return out

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=self.RX_THREAD_POLL_S)
            except Exception as exc:  # noqa: BLE001 - the link is dead; report, stop
                if not self._stop.is_set():
                    self._stats["rx_errors"] += 1
                    self._failed = f"receive failed on {self.description}: {exc}"
                return
            if msg is not None:
                if len(self._queue) >= self.RX_QUEUE_MAX:
                    self._queue.popleft()
                    self._stats["rx_overflow"] += 1
                self._queue.append(msg)
                self._stats["rx_received"] += 1

    @property
    def rx_received(self) -> int:
        """Frames taken off the bus so far (by the reader thread, or by drain)."""
        return self._stats["rx_received"] if self._queue is not None else self._stats["rx"]

    @property
    def stats(self) -> dict:
        """Counters: tx, rx (drained, error frames not counted), rx_received, tx_errors,
        rx_errors, rx_overflow, record_errors, error_frames, rx_garbage_lines (slcan lines
        dropped as garbage by `hal.slcan_bulk`; 0 for other buses)."""
        out = {k: 0 for k in ("tx", "rx", "tx_errors", "rx_errors", "rx_overflow",
                              "record_errors", "error_frames")}
        out.update(self._stats)
        out["rx_received"] = self.rx_received
        out["rx_garbage_lines"] = int(getattr(self._bus, "garbage_lines", 0))
        return out

    # -- lifecycle -------------------------------------------------------------------
    def close(self) -> None:
        """Stop the reader, flush the recording, shut the bus down if owned. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        try:
            if self._thread is not None:   # returns within RX_THREAD_POLL_S
                self._thread.join(timeout=2.0)
            if self._owns_bus:
                _shutdown_bus(self._bus)
        finally:
            if self._logger is not None:
                self._logger.stop()

    @property
    def is_closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "CanLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
