"""The simulated robot's camera as the paper's ball tracker: `hal.tracker_codec` on
127.0.0.1:PORT.

    tracker = SimTracker(port=0); port = tracker.start()
    tracker.send(t_exposure, varphi, vartheta)     # from the camera thread, never blocks
    tracker.close()

A client connects and sends `{ts, cmd: "start"}`; from then on it gets one frame
`{ts: int64, good: int32, x: double, y: double}` per camera sample, exactly these types
(the lab's reader refuses others): ts the exposure in epoch us (the monotonic exposure
time moved to the wall clock), good 1, x, y the ball centre in the plane from the pivot
(`vision.geometry.ball_centre_plane` on the rim's centre path), so that
theta + atan2(x, y) = varphi. Up to `MAX_CLIENTS` at once (the controller and a lab
program side by side).

A serving thread accepts and reads the clients (select, at most `tcp_peer.READ_BYTES` per client
and wake, so that a wake - which holds the lock `send` takes - stays short); a client
whose packet breaks the format, whose first packet is not `start`, that closes, or that
leaves more than `MAX_BACKLOG_BYTES` of frames unread is dropped (told to on_event).
`send` only queues and tries a non-blocking send.
"""
from __future__ import annotations

import math
import select
import socket
import threading
import time

from hal.tracker_codec import BALL_FIELDS, TrackerDecodeError, TrackerStream, encode_packet, text
from sim_hal.tcp_peer import configure_client, receive

MAX_CLIENTS = 4
MAX_BACKLOG_BYTES = 16384
_WAKE_S = 0.005


class _Client:
    def __init__(self, sock, addr) -> None:
        self.sock, self.addr = sock, addr
        self.stream = TrackerStream()
        self.out = bytearray()
        self.started = False


class SimTracker:
    """The tracker server (see module doc). path: the ball's centre path
    (`gains.models.centre_path.CentrePath`, default the shipped one)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, path=None, on_event=None) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated tracker serves loopback only, got {host!r}")
        from vision.geometry import ball_centre_plane     # imported here, not in the first send
        if path is None:
            from gains.models.centre_path import CentrePath
            path = CentrePath.default()
        self.path = path
        self._centre = ball_centre_plane
        self.on_event = on_event
        self._srv = socket.create_server(("127.0.0.1", port))
        self._srv.setblocking(False)
        self.port = self._srv.getsockname()[1]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = dict.fromkeys(("frames", "frames_tx", "clients", "clients_refused",
                                    "clients_dropped"), 0)
        self.stats["max_wake_cpu_s"] = 0.0      # the most CPU one wake of the serving thread took
        self.stats["slow_wakes"] = 0            # wakes that took more than 1.1 ms of it

    def start(self) -> int:
        self._thread = threading.Thread(target=self.run, daemon=True, name="SimTracker")
        self._thread.start()
        return self.port

    # -- frames (the camera thread) --------------------------------------------------
    def frame(self, t_exposure: float, varphi: float, vartheta: float) -> bytes:
        """The frame packet of one sample (t_exposure: monotonic s)."""
        x, y = (float(v) for v in self._centre(self.path, vartheta, varphi))
        ts = round((t_exposure + time.time() - time.monotonic()) * 1e6)
        return encode_packet([(n, t, v) for (n, t), v in zip(BALL_FIELDS, (ts, 1, x, y))])

    def send(self, t_exposure: float, varphi: float, vartheta: float) -> None:
        """Queue one sample's frame for every started client (never blocks)."""
        if not (math.isfinite(varphi) and math.isfinite(vartheta)):
            return
        packet = self.frame(t_exposure, varphi, vartheta)
        self.stats["frames"] += 1
        with self._lock:
            for c in list(self._clients):
                if c.started:
                    c.out += packet
                    self._flush(c)

    # -- serving ---------------------------------------------------------------------
    def run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                socks = [self._srv] + [c.sock for c in self._clients]
            try:
                readable, _, _ = select.select(socks, [], [], _WAKE_S)
            except (OSError, ValueError):
                continue                      # a client closed meanwhile
            cpu = time.thread_time()
            with self._lock:
                if self._srv in readable:
                    self._accept()
                for c in list(self._clients):
                    if c.sock in readable:
                        self._read(c)
                    if c.out and c in self._clients:
                        self._flush(c)
            cpu = time.thread_time() - cpu
            self.stats["max_wake_cpu_s"] = max(self.stats["max_wake_cpu_s"], cpu)
            self.stats["slow_wakes"] += cpu > 0.0011

    def _accept(self) -> None:
        try:
            sock, addr = self._srv.accept()
        except OSError:
            return
        if len(self._clients) >= MAX_CLIENTS:
            self.stats["clients_refused"] += 1
            sock.close()
            return
        configure_client(sock)
        self._clients.append(_Client(sock, addr))
        self.stats["clients"] += 1

    def _read(self, c: _Client) -> None:
        data, why = receive(c.sock)
        if why:
            self._drop(c, why)
            return
        if not data:
            return
        try:
            packets = c.stream.feed(data)
        except TrackerDecodeError as exc:
            self._drop(c, f"sent a corrupted packet ({exc})")
            return
        for fields in packets:
            if text(fields, "cmd") == "start":
                c.started = True
            elif not c.started:
                self._drop(c, "did not start with {cmd: \"start\"}")
                return

    def _flush(self, c: _Client) -> None:
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._drop(c, f"failed: {exc}")
            return
        del c.out[:n]
        self.stats["frames_tx"] += 1 if n else 0
        if len(c.out) > MAX_BACKLOG_BYTES:
            self._drop(c, f"stopped reading ({len(c.out)} bytes of frames waiting)")

    def _drop(self, c: _Client, why: str) -> None:
        if c in self._clients:
            self._clients.remove(c)
            self.stats["clients_dropped"] += 1
        try:
            c.sock.close()
        except OSError:
            pass
        if self.on_event is not None:
            self.on_event(f"tracker client {c.addr[0]}:{c.addr[1]} {why}: dropped")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            for c in self._clients:
                c.sock.close()
            self._clients = []
        self._srv.close()


__all__ = ["MAX_CLIENTS", "SimTracker"]
