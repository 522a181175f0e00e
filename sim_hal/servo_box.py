"""The simulated robot as the paper's servo box: `hal.servo_codec` on 127.0.0.1:PORT.

    box = SimServoBox(plant, port=0); port = box.start(); ...; box.close()

A real-time thread on the monotonic clock with absolute deadlines every period_s (1.1 ms,
the lab box's rate): it takes the client's commands, integrates the plant over the time
since the last period with the torque held, and - while the client has sent `start` and
not `stop` - sends one state packet (t: epoch us at the sample, theta, dtheta). `torque`
sets the torque (clamped to max_torque_nm; ignored before `start`), `stop` zeroes it and
ends the stream (told to on_event with the torque it replaced). The box's own watchdog:
no torque command for command_timeout_s while streaming zeroes the torque. One client at
a time (another is closed at once).

Nothing a client does can hold the period: sockets are non-blocking, a period reads at
most `sim_hal.tcp_peer.READ_BYTES` from the client, a client that sends a corrupted packet (wrong magic,
unknown command, non-finite torque) or closes is dropped (torque zero, stream ended), one
that stops reading is dropped once `MAX_BACKLOG_BYTES` of states wait for it. Each drop is
told to on_event(text). A period that ends after the next deadline is counted as an
overrun and the grid skips ahead (`stats`: periods, overruns, max_period_gap_s, and
max_period_cpu_s: the most CPU time one period's work took this thread, cpu_overruns: the
periods whose work took more than a period of it).
"""
from __future__ import annotations

import socket
import threading
import time

from hal.servo_codec import ServoDecodeError, ServoStream, decode_command, encode_state
from hal.servo_motor import epoch_us
from sim_hal.tcp_peer import configure_client, receive

#: the lab's box streams a state about every 1.1 ms
PERIOD_S = 0.0011
MAX_BACKLOG_BYTES = 8192
#: the longest interval integrated in one call (a stall longer than this is integrated in pieces)
_MAX_STEP_S = 0.05


class _Client:
    def __init__(self, sock: socket.socket, addr) -> None:
        self.sock, self.addr = sock, addr
        self.stream = ServoStream(decode_command)
        self.out = bytearray()
        self.streaming = False


class SimServoBox:
    """A simulated servo box on loopback (see module doc). plant: a FramePlant (e.g. a
    `HeldOnOrbit`); host must be loopback."""

    def __init__(self, plant, host: str = "127.0.0.1", port: int = 0, period_s: float = PERIOD_S,
                 max_torque_nm: float = 0.5, command_timeout_s: float = 0.1, on_event=None) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated servo box serves loopback only, got {host!r}")
        if not 0 < period_s <= 0.1:
            raise ValueError(f"period_s must be in (0, 0.1], got {period_s!r}")
        self.plant = plant
        self.period_s = float(period_s)
        self.max_torque_nm = float(max_torque_nm)
        self.command_timeout_s = float(command_timeout_s)
        self.on_event = on_event
        self._srv = socket.create_server(("127.0.0.1", port))
        self._srv.setblocking(False)
        self.port = self._srv.getsockname()[1]
        self._client: _Client | None = None
        self.torque_nm = 0.0
        self._t_cmd = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = dict.fromkeys(("periods", "overruns", "states_tx", "commands_rx", "clients",
                                    "clients_refused", "clients_dropped", "watchdog_zeroed",
                                    "cpu_overruns"), 0)
        self.stats["max_period_gap_s"] = self.stats["max_period_cpu_s"] = 0.0

    # -- running ---------------------------------------------------------------------
    def start(self) -> int:
        """Serve in a daemon thread; returns the port."""
        self._thread = threading.Thread(target=self.run, daemon=True, name="SimServoBox")
        self._thread.start()
        return self.port

    def run(self) -> None:
        """Serve until `close` (blocking)."""
        period = self.period_s
        t0 = t_last = time.monotonic()
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            self.stats["max_period_gap_s"] = max(self.stats["max_period_gap_s"], now - t_last)
            cpu = time.thread_time()
            self._period(now, now - t_last)
            cpu = time.thread_time() - cpu
            self.stats["max_period_cpu_s"] = max(self.stats["max_period_cpu_s"], cpu)
            self.stats["cpu_overruns"] += cpu > period
            t_last = now
            self.stats["periods"] += 1
            k += 1
            end = time.monotonic()
            if end > t0 + k * period:
                self.stats["overruns"] += 1
                k = max(k, int((end - t0) / period) + 1)
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def _period(self, now: float, dt: float) -> None:
        self._accept()
        c = self._client
        if c is not None:
            self._take_commands(c, now)
        if c is not None and c.streaming and now - self._t_cmd > self.command_timeout_s \
                and self.torque_nm != 0.0:
            self.torque_nm = 0.0
            self.stats["watchdog_zeroed"] += 1
        while dt > 0:
            step = min(dt, _MAX_STEP_S)
            self.plant.step(self.torque_nm, step)
            dt -= step
        c = self._client
        if c is not None and c.streaming:
            p = self.plant
            self._send(c, encode_state(epoch_us(), p.frame_angle_rad, p.frame_velocity_rad_s))

    # -- clients ---------------------------------------------------------------------
    def _accept(self) -> None:
        try:
            sock, addr = self._srv.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if self._client is not None:
            self.stats["clients_refused"] += 1
            sock.close()
            self._tell(f"refused a second client {addr[0]}:{addr[1]} (one at a time)")
            return
        configure_client(sock)
        self._client = _Client(sock, addr)
        self.stats["clients"] += 1

    def _take_commands(self, c: _Client, now: float) -> None:
        data, why = receive(c.sock)
        if why:
            self._drop(c, why)
            return
        if not data:
            return
        try:
            cmds = c.stream.feed(data)
        except ServoDecodeError as exc:
            self._drop(c, f"sent a corrupted packet ({exc})")
            return
        for cmd in cmds:
            self.stats["commands_rx"] += 1
            if cmd.cmd == "start":
                c.streaming, self._t_cmd = True, now
            elif cmd.cmd == "stop":
                self._tell(f"servo client {c.addr[0]}:{c.addr[1]} sent stop (torque before it "
                           f"{self.torque_nm:g} N*m)")
                c.streaming, self.torque_nm = False, 0.0
            elif c.streaming:
                self.torque_nm = min(max(cmd.torque_nm, -self.max_torque_nm), self.max_torque_nm)
                self._t_cmd = now

    def _send(self, c: _Client, packet: bytes) -> None:
        c.out += packet
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._drop(c, f"failed: {exc}")
            return
        del c.out[:n]
        self.stats["states_tx"] += 1
        if len(c.out) > MAX_BACKLOG_BYTES:
            self._drop(c, f"stopped reading ({len(c.out)} bytes of states waiting)")

    def _drop(self, c: _Client, why: str) -> None:
        self._client = None
        self.torque_nm = 0.0
        self.stats["clients_dropped"] += 1
        try:
            c.sock.close()
        except OSError:
            pass
        self._tell(f"servo client {c.addr[0]}:{c.addr[1]} {why}: dropped, torque zero")

    def _tell(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    def close(self) -> None:
        """Stop the thread and close every socket (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        c, self._client = self._client, None
        if c is not None:
            c.sock.close()
        self._srv.close()


__all__ = ["PERIOD_S", "SimServoBox"]
