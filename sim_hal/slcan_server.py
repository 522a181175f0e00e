"""An slcan (Lawicel ASCII) server on 127.0.0.1:PORT bridging one TCP client to a bus.

python-can's `slcan` interface with channel `socket://127.0.0.1:PORT` (a pyserial URL)
talks to it as to a USB-serial CAN adapter. Commands are '\\r'-terminated; the server
answers '\\r' (ok) or '\\a' (bell, error):

  O / L / C       open / open listen-only / close the CAN channel
  S0..S9, sXXYY   bit rate (only while closed; recorded, the in-process bus ignores it)
  tIIILDD..       standard data frame  -> answered 'z\\r'   (only while open, not L)
  TIIIIIIIILDD..  extended data frame  -> answered 'Z\\r'
  rIIIL / RIIIIIIIIL  remote frames    -> 'z\\r' / 'Z\\r'
  V, v, N         version, serial number
  F               status flags (Lawicel: bit 2 error warning, 5 error passive, 7 bus error)
  Z0, M.., m.., X.., W..  accepted (no-ops); Z1 (timestamps) is refused
Frames on the bus are written to the client as t/T/r/R lines while the channel is open;
an error frame on the bus (the simulated drive injects bus-off / error-passive) is written
as a CANable-2.5-style error report `Exxxxxxxx` (bus status, last error, flags, tx / rx
error counters; `hal.slcan_status` reads it) and sets the F flags. With `drive_bitrate`
set, a client that opened the channel at another bit rate gets no frames either way (as on
a real bus) but an error-passive report: the adapter sees only errors.

One client at a time (a second is refused with a bell and closed); a client that
disconnects closes the channel and the server waits for the next one. `close()` stops
both threads and closes every socket. Run as `python -m sim_hal.slcan_server` to serve a
simulated drive (see `main`).
"""
from __future__ import annotations

import argparse
import select
import signal
import socket
import sys
import threading
import uuid

OK, BELL = b"\r", b"\a"
MAX_LINE = 64                     # longest valid command is 'T' + 8 + 1 + 16 = 26 chars
POLL_S = 0.05
SEND_TIMEOUT_S = 1.0
BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
            "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300}
_LOOPBACK = ("127.0.0.1", "localhost", "::1")


class SlcanProtocolError(ValueError):
    """A malformed slcan line (answered with a bell)."""


def parse_frame(line: str):
    """A `can.Message` from a t/T/r/R line (SlcanProtocolError if malformed)."""
    import can
    kind = line[:1]
    id_len = 3 if kind in "tr" else 8
    if kind not in ("t", "T", "r", "R") or len(line) < 1 + id_len + 1:
        raise SlcanProtocolError(f"not a frame: {line!r}")
    try:
        arb = int(line[1:1 + id_len], 16)
        dlc = int(line[1 + id_len], 16)
    except ValueError:
        raise SlcanProtocolError(f"bad id or length in {line!r}") from None
    if arb > (0x7FF if id_len == 3 else 0x1FFFFFFF) or dlc > 8:
        raise SlcanProtocolError(f"id or length out of range in {line!r}")
    payload = line[2 + id_len:]
    remote = kind in "rR"
    if remote:
        if payload:
            raise SlcanProtocolError(f"remote frame with data: {line!r}")
        data = b""
    else:
        if len(payload) != 2 * dlc:
            raise SlcanProtocolError(f"{dlc} bytes announced, {len(payload) / 2:g} given: {line!r}")
        try:
            data = bytes.fromhex(payload)
        except ValueError:
            raise SlcanProtocolError(f"bad hex data in {line!r}") from None
    return can.Message(arbitration_id=arb, is_extended_id=id_len == 8, is_remote_frame=remote,
                       dlc=dlc, data=data)


def format_frame(msg) -> bytes | None:
    """The slcan line of a classic CAN frame (None for error / FD frames)."""
    if msg.is_error_frame or msg.is_fd or msg.dlc > 8:
        return None
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + data).encode("ascii") + OK


class SlcanServer:
    """Serve the slcan protocol on host:port for one client, bridged to `bus`.

    bus: a python-can bus (e.g. `virtual` on the channel the simulated drive uses).
    host: loopback only. port: 0 picks a free port (see `.port` after `start`).
    owns_bus: shut the bus down on `close()`.
    """

    def __init__(self, bus, host: str = "127.0.0.1", port: int = 0, *,
                 owns_bus: bool = False, drive_bitrate: int | None = None) -> None:
        if host not in _LOOPBACK:
            raise ValueError(f"SlcanServer serves loopback only, not {host!r}")
        self._bus = bus
        self._owns_bus = owns_bus
        self._host, self._req_port = host, port
        self._listen: socket.socket | None = None
        self._client: socket.socket | None = None
        self._client_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._open = False
        self._listen_only = False
        self.bitrate: int | None = None
        self.drive_bitrate = drive_bitrate
        self.flags = 0
        self.stats = dict.fromkeys(("clients", "refused_clients", "disconnects", "commands",
                                    "bad_commands", "frames_to_bus", "frames_from_bus",
                                    "frames_to_client", "frames_discarded", "bus_errors"), 0)

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> "SlcanServer":
        fam = socket.AF_INET6 if self._host == "::1" else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self._host, self._req_port))
            sock.listen(1)
        except OSError:
            sock.close()
            raise
        self._listen = sock
        for target, name in ((self._serve_loop, "slcan serve"), (self._bus_loop, "slcan bus")):
            th = threading.Thread(target=target, name=f"{name} :{self.port}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    @property
    def port(self) -> int:
        return self._listen.getsockname()[1]

    @property
    def url(self) -> str:
        """The python-can slcan channel for this server."""
        return f"socket://127.0.0.1:{self.port}"

    @property
    def client_connected(self) -> bool:
        return self._client is not None

    @property
    def channel_open(self) -> bool:
        """A client is connected and has opened the channel (`O`/`L`): frames from the bus
        are forwarded to it only from then on (before, they are counted as discarded)."""
        return self._open and self._client is not None

    def close(self) -> None:
        """Stop serving; close the client, the listening socket, the bus if owned."""
        if self._stop.is_set():
            return
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._drop_client(count=False)
        if self._listen is not None:
            self._listen.close()
        if self._owns_bus:
            self._bus.shutdown()

    def __enter__(self) -> "SlcanServer":
        return self if self._listen is not None else self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- client side -----------------------------------------------------------------
    def _serve_loop(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            socks = [self._listen] + ([self._client] if self._client else [])
            try:
                ready, _, _ = select.select(socks, [], [], POLL_S)
            except (OSError, ValueError):
                return
            if self._listen in ready:
                self._accept()
            if self._client is not None and self._client in ready:
                try:
                    chunk = self._client.recv(4096)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop_client()
                    buf.clear()
                    continue
                buf.extend(chunk)
                self._handle_buffer(buf)

    def _accept(self) -> None:
        try:
            conn, _ = self._listen.accept()
        except OSError:
            return
        if self._client is not None:
            self.stats["refused_clients"] += 1
            try:
                conn.sendall(BELL)
            except OSError:
                pass
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(SEND_TIMEOUT_S)
        with self._client_lock:
            self._client = conn
            self._open, self._listen_only = False, False
        self.stats["clients"] += 1

    def _drop_client(self, count: bool = True) -> None:
        with self._client_lock:
            conn, self._client = self._client, None
            self._open = False
        if conn is not None:
            if count:
                self.stats["disconnects"] += 1
            try:
                conn.close()
            except OSError:
                pass

    def _handle_buffer(self, buf: bytearray) -> None:
        while True:
            idx = buf.find(b"\r")
            if idx < 0:
                if len(buf) > MAX_LINE:          # garbage without terminator
                    buf.clear()
                    self.stats["bad_commands"] += 1
                    self._reply(BELL)
                return
            line = bytes(buf[:idx]).strip(b"\n ")
            del buf[:idx + 1]
            self._reply(self._command(line))

    def _reply(self, data: bytes) -> None:
        with self._client_lock:
            conn = self._client
            if conn is None:
                return
            try:
                conn.sendall(data)
            except OSError:   # dead or not reading: end it, the serve loop sees EOF
                try:
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def _command(self, raw: bytes) -> bytes:
        self.stats["commands"] += 1
        try:
            line = raw.decode("ascii")
            return self._dispatch(line)
        except (UnicodeDecodeError, SlcanProtocolError):
            self.stats["bad_commands"] += 1
            return BELL

    def _dispatch(self, line: str) -> bytes:
        if line == "":
            return OK
        c = line[0]
        if c in "tTrR":
            return self._frame_to_bus(line)
        if line in ("O", "L"):
            self._open, self._listen_only = True, line == "L"
            if self._bitrate_mismatch:
                self.flags |= 0x20 | 0x80
                return OK + b"E21000080\r"     # error passive, bit stuffing errors, rx 128
            return OK
        if line == "C":
            self._open = False
            return OK
        if line in BITRATES or (c == "s" and len(line) == 5):
            if self._open:
                raise SlcanProtocolError("bit rate change while open")
            self.bitrate = BITRATES.get(line, self.bitrate)
            return OK
        answers = {"V": b"V1013\r", "v": b"v1013\r", "N": b"NBFLY\r",
                   "F": f"F{self.flags:02X}\r".encode(), "Z0": OK}
        if line in answers:
            return answers[line]
        if c in "MmXW" and len(line) > 1:
            return OK
        raise SlcanProtocolError(f"unknown command {line!r}")

    @property
    def _bitrate_mismatch(self) -> bool:
        return bool(self.drive_bitrate and self.bitrate and self.bitrate != self.drive_bitrate)

    def _frame_to_bus(self, line: str) -> bytes:
        if not self._open or self._listen_only:
            raise SlcanProtocolError("channel not open for sending")
        msg = parse_frame(line)
        if self._bitrate_mismatch:          # nobody on the bus can ACK it
            self.stats["frames_discarded"] += 1
            return b"z\r"
        try:
            self._bus.send(msg)
        except Exception:  # noqa: BLE001 - report as a bell, keep serving
            self.stats["bus_errors"] += 1
            return BELL
        self.stats["frames_to_bus"] += 1
        return b"Z\r" if msg.is_extended_id else b"z\r"

    # -- bus side --------------------------------------------------------------------
    def _bus_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=POLL_S)
            except Exception:  # noqa: BLE001
                self.stats["bus_errors"] += 1
                return
            if msg is None:
                continue
            line = self._error_report(msg) if msg.is_error_frame else format_frame(msg)
            if self._bitrate_mismatch:
                line = None
            if line is None or not (self._open and self._client is not None):
                self.stats["frames_discarded"] += 1
            else:
                self._reply(line)
                self.stats["frames_to_client"] += 1
            # counted last: every frame in frames_from_bus has been forwarded or discarded
            self.stats["frames_from_bus"] += 1


    def _error_report(self, msg) -> bytes:
        """The `E` report of an error frame (and the F flags it sets)."""
        from hal.can_state import BusState, decode_error_frame
        ev = decode_error_frame(msg)
        digit = {BusState.ACTIVE: 0, BusState.WARNING: 1, BusState.PASSIVE: 2,
                 BusState.BUS_OFF: 3}.get(ev.state, 0)
        self.flags |= {1: 0x04, 2: 0x20, 3: 0xA0}.get(digit, 0)
        return (f"E{digit}{3 if 'no ACK' in ev.classes else 0}00{ev.tx_errors or 0:02X}"
                f"{ev.rx_errors or 0:02X}\r").encode()


# -- a simulated drive served over slcan (hardware-in-the-loop) --------------------------
def _parse_overrides(items: list[str]) -> dict:
    import tomllib
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--drive expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value.strip()
    return out


def serve_simulated_drive(drive_config, plant, port: int = 0, on_ready=None,
                          stop_event: threading.Event | None = None) -> None:
    """Serve a real-time SimulatedDrive over slcan on 127.0.0.1:port until stop_event.

    on_ready(port) is called once the server listens. Blocking.
    """
    import can
    from sim_hal.can_drive import SimulatedDrive
    channel = f"bfly-slcan-{uuid.uuid4().hex}"
    stop_event = stop_event or threading.Event()
    server_bus = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with SlcanServer(server_bus, port=port,
                         drive_bitrate=getattr(drive_config, "bitrate_bit_s", None)) as server, \
                SimulatedDrive(drive_config, plant, drive_bus) as drive:
            drive.start_realtime()
            if on_ready is not None:
                on_ready(server.port)
            while not stop_event.wait(0.2):
                pass
    finally:
        drive_bus.shutdown()
        server_bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_hal.slcan_server`: a simulated drive + rigid frame over slcan TCP.

    Prints 'SLCAN_PORT=<port>' on stdout once listening; runs until SIGINT/SIGTERM.
    """
    from gains.config_validation import ConfigError, from_dict
    from sim_hal.can_drive_config import SimDriveConfig
    from sim_hal.plant_protocol import RigidFramePlant
    ap = argparse.ArgumentParser(prog="python -m sim_hal.slcan_server", description=main.__doc__)
    ap.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0: any free)")
    ap.add_argument("--inertia-kgm2", type=float, default=1.581e-3)
    ap.add_argument("--viscous-nms", type=float, default=0.0)
    ap.add_argument("--drive", action="append", default=[], metavar="KEY=VALUE",
                    help="SimDriveConfig field, e.g. --drive encoder_rate_hz=500")
    args = ap.parse_args(argv)
    try:
        cfg = from_dict(SimDriveConfig, _parse_overrides(args.drive), "drive")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def ready(port: int) -> None:
        print(f"SLCAN_PORT={port}", flush=True)

    serve_simulated_drive(cfg, RigidFramePlant(args.inertia_kgm2, args.viscous_nms),
                          args.port, ready, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
