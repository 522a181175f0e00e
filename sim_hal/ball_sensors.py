"""Ball sensors of the simulated robot that are not cameras.

- `PlantBallSensor`: the ideal ball channel (`sim_hal.sensor_models.BallChannel`: the
  plant's varphi at each exposure from its history, late by a latency, optional Gaussian
  noise, dropouts) on the loop's clock - the reference against which the rendered-image
  pipeline is compared.
- `UdpBallSender` / `UdpBallSensor`: for hardware-in-the-loop across processes, the
  simulated robot sends its ball samples over a loopback UDP socket to the controller
  process (both stamp with the host's monotonic clock, which the processes share). The
  datagram layout is `BALL_FORMAT` (magic, version, seq, exposure time, varphi, quality);
  malformed or non-finite datagrams are dropped and counted. The sensor takes datagrams
  only from its configured sender address (the sender binds its socket to it; `bfly run
  --ball-from`, `bfly sim-robot --ball-source`, by default on both the port after the
  ball port: 127.0.0.1:47002 for 127.0.0.1:47001, `default_ball_source`) and
  refuses samples stamped in the future (exposure time more than `future_tolerance_s`
  after its clock's now): one datagram with an exposure time of 1e300 used to become the
  newest sample for good, and every valid sample after it was skipped (bug 16.10).
"""
from __future__ import annotations

import math
import socket
import struct

from hal.interfaces import BallSample, BallSensor, Clock, MonotonicClock
from sim_hal.sensor_models import BALL_NOISE_RAD, VELOCITY_NOISE_RAD_S, BallChannel

__all__ = ["BALL_NOISE_RAD", "VELOCITY_NOISE_RAD_S", "PlantBallSensor", "UdpBallSender",
           "UdpBallSensor", "decode_ball", "default_ball_source", "parse_endpoint"]

BALL_MAGIC = b"BFB1"
BALL_FORMAT = "<4sIddd"          # magic, seq (u32), t_exposure_s, varphi_rad, quality
BALL_SIZE = struct.calcsize(BALL_FORMAT)


def _loopback(host: str) -> str:
    if host not in ("127.0.0.1", "localhost"):
        raise ValueError(f"ball UDP endpoints are loopback only (127.0.0.1), got {host!r}")
    return "127.0.0.1"


def default_ball_source(ball_endpoint: str) -> str:
    """The default sender address for a ball port: the same host, the next port."""
    host, port = parse_endpoint(ball_endpoint)
    if not 0 < port < 65535:
        raise ValueError(f"no default sender for {ball_endpoint!r}: give the sender address")
    return f"{host}:{port + 1}"


def parse_endpoint(text: str) -> tuple[str, int]:
    """'127.0.0.1:PORT' -> (host, port), loopback only."""
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"endpoint {text!r} is not HOST:PORT") from None
    if not 0 <= p < 65536:
        raise ValueError(f"port out of range in {text!r}")
    return _loopback(host), p


class PlantBallSensor(BallSensor):
    """The plant's ball angle through a `BallChannel`: exposures k / fps_hz on the clock,
    varphi from the plant's history (`plant.state_at`, plant time = clock time; an exposure
    is taken once the plant has reached it), visible latency_s later."""

    def __init__(self, plant, clock: Clock, fps_hz: float = 60.0, latency_s: float = 0.015,
                 noise_rad: float = 0.0, dropout_intervals_s=(), seed: int = 0):
        if fps_hz <= 0 or latency_s < 0:
            raise ValueError("fps_hz must be > 0 and latency_s >= 0")
        self.plant, self.clock = plant, clock
        self.channel = BallChannel(fps_hz, latency_s, noise_rad, seed, dropout_intervals_s)

    def _varphi_at(self, t: float) -> float:
        return self.plant.state_at(t)[1]

    def latest(self) -> BallSample | None:
        now = self.clock.now()
        ch = self.channel
        ch.sample_from(min(now, self.plant.t_s), self._varphi_at)   # exposures the plant has reached
        return ch.latest(now)


class UdpBallSender:
    """Sends ball samples (exposure time, varphi) to a loopback UDP endpoint.

    source: the loopback HOST:PORT its socket is bound to (the address the controller's
    sensor accepts; port 0 = any free port). OSError if it cannot be bound (in use)."""

    def __init__(self, endpoint: str, source: str = "127.0.0.1:0"):
        self.addr = parse_endpoint(endpoint)
        src = parse_endpoint(source)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(src)
        except OSError:
            self.sock.close()
            raise
        self.seq = 0

    def send(self, t_exposure: float, varphi: float, quality: float = 1.0) -> None:
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        try:
            self.sock.sendto(struct.pack(BALL_FORMAT, BALL_MAGIC, self.seq, t_exposure, varphi, quality),
                             self.addr)
        except OSError:
            pass          # nobody listening (yet): a camera frame lost

    def close(self) -> None:
        self.sock.close()


def decode_ball(data: bytes) -> BallSample:
    """One datagram -> BallSample; ValueError for anything malformed."""
    if len(data) != BALL_SIZE:
        raise ValueError(f"ball datagram of {len(data)} bytes, expected {BALL_SIZE}")
    magic, _seq, t, ph, q = struct.unpack(BALL_FORMAT, data)
    if magic != BALL_MAGIC:
        raise ValueError("ball datagram with a wrong magic")
    if not (math.isfinite(t) and math.isfinite(ph) and math.isfinite(q)) or not 0 <= q <= 1:
        raise ValueError("ball datagram with non-finite or out-of-range values")
    return BallSample(t, math.nan, math.nan, q, ph)


class UdpBallSensor(BallSensor):
    """Receives ball samples on a loopback UDP port (non-blocking, newest wins).

    endpoint: the loopback HOST:PORT to listen on. sender: the only source address
    accepted ("HOST:PORT"; None or "any": every local process may send - no protection
    against another process on the host). clock: the loop's clock (default monotonic),
    against which exposure times more than future_tolerance_s ahead are refused.
    Counters: received (accepted samples), rejected (malformed), rejected_sender (other
    source), rejected_future (from the future).
    """

    def __init__(self, endpoint: str, sender: str | None = None, clock: Clock | None = None,
                 future_tolerance_s: float = 0.05):
        self.addr = parse_endpoint(endpoint)
        self.sender = None if sender in (None, "", "any") else parse_endpoint(sender)
        if not (math.isfinite(future_tolerance_s) and 0 <= future_tolerance_s <= 1.0):
            raise ValueError(f"future_tolerance_s must be 0..1 s, got {future_tolerance_s!r}")
        self.clock = clock if clock is not None else MonotonicClock()
        self.future_tolerance_s = future_tolerance_s
        self.sock = None
        self._latest = None
        self.rejected = 0
        self.rejected_sender = 0
        self.rejected_future = 0
        self.received = 0

    def open(self) -> None:
        if self.sock is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(self.addr)
            s.setblocking(False)
            self.sock = s

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def latest(self) -> BallSample | None:
        if self.sock is None:
            return None
        horizon = None
        while True:
            try:
                data, src = self.sock.recvfrom(256)
            except OSError:                     # nothing waiting (BlockingIOError) or gone
                break
            if self.sender is not None and src != self.sender:
                self.rejected_sender += 1
                continue
            try:
                b = decode_ball(data)
            except ValueError:
                self.rejected += 1
                continue
            if horizon is None:
                horizon = self.clock.now() + self.future_tolerance_s
            if b.t > horizon:
                self.rejected_future += 1
                continue
            self.received += 1
            if self._latest is None or b.t > self._latest.t:
                self._latest = b
        return self._latest

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
