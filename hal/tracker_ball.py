"""The paper's rig's ball tracker (a separate process on TCP) as a `BallSensor`.

On `open` the sensor connects, sends `{ts: int64 us, cmd: "start"}` and from then on takes
the tracker's frames `{ts, good, x, y}` (`hal.tracker_codec`) without blocking, polled
from the loop's thread by `latest()`. A frame's ts is its exposure on the tracker's wall
clock (epoch us); the sample carries it on the loop's clock (`Clock.wall_offset`: the
tracker runs on the same host, or on one whose clock is synchronized). x, y are the ball
centre from the pivot in the plane, m, such that atan2(x, y) is the ball's polar angle
(the lab's controller: varphi = theta + atan2(x, y)); the estimator takes it from there.

A frame with good = 0 (no ball seen), non-finite x / y, or an exposure time in the future
(more than future_tolerance_s past now) is no sample (counted); the latest sample stays
what it was and ages (the loop's ball watchdog judges it). A lost connection or a packet
that breaks the format (`TrackerDecodeError`, a missing field, a string where a number
belongs) raises `HalError` with one line naming the tracker: the loop stops on it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from gains.config_validation import require_positive
from hal.interfaces import BallSample, BallSensor, Clock, HalError, MonotonicClock
from hal.servo_motor import epoch_us
from hal.tcp_link import TcpLink, TcpLinkError, parse_tcp_endpoint
from hal.tracker_codec import (START_FIELDS, TrackerDecodeError, TrackerStream, encode_packet,
                               number)


#: bytes read per `latest()` (36 frames, ~0.1 ms to decode: a tracker that floods cannot
#: hold the loop; a 200 Hz tracker sends one frame per 5 ms)
READ_BYTES = 2048


@dataclass(frozen=True)
class TrackerConfig:
    """endpoint: "HOST:PORT" of the tracker (the lab's: 127.0.0.1:11005).
    connect_timeout_s: how long to try to connect. future_tolerance_s: an exposure time
    this far past now is refused (clock trouble, not a measurement)."""

    endpoint: str = "127.0.0.1:11005"
    connect_timeout_s: float = 2.0
    future_tolerance_s: float = 0.05

    def __post_init__(self) -> None:
        parse_tcp_endpoint(self.endpoint)
        require_positive("connect_timeout_s", self.connect_timeout_s)
        require_positive("future_tolerance_s", self.future_tolerance_s, allow_zero=True)


class TrackerBallSensor(BallSensor):
    """The tracker's frames as BallSamples (see module doc). Counters in `stats`."""

    def __init__(self, config: TrackerConfig | None = None, clock: Clock | None = None) -> None:
        self.config = config or TrackerConfig()
        self.clock = clock or MonotonicClock()
        self._link: TcpLink | None = None
        self._stream = TrackerStream()
        self._latest: BallSample | None = None
        self.last_arrival: float | None = None     # loop-clock time the newest frame was read
        self._stats = dict.fromkeys(("frames", "samples", "no_ball", "rejected_values",
                                     "rejected_future"), 0)

    def open(self) -> None:
        if self._link is not None:
            return
        link = TcpLink("tracker", self.config.endpoint, self.config.connect_timeout_s,
                       max_read_bytes=READ_BYTES, max_queued_bytes=4096)
        try:
            link.connect()
            link.send(encode_packet([(n, t, v) for (n, t), v in
                                     zip(START_FIELDS, (epoch_us(), "start"))]))
        except TcpLinkError as exc:
            link.close()
            raise HalError(str(exc)) from None
        self._link, self._stream, self._latest = link, TrackerStream(), None

    def latest(self) -> BallSample | None:
        link = self._link
        if link is None:
            return None
        try:
            data = link.receive()
            if data:
                now = self.clock.now()
                off = self.clock.wall_offset()
                for fields in self._stream.feed(data):
                    self._on_frame(fields, now, off)
        except TcpLinkError as exc:
            raise HalError(str(exc)) from None
        except TrackerDecodeError as exc:
            link.failed = link.failed or f"corrupted packet from the tracker at {link.endpoint}: {exc}"
            raise HalError(link.failed) from None
        return self._latest

    def _on_frame(self, fields: dict, now: float, wall_offset: float | None) -> None:
        st = self._stats
        st["frames"] += 1
        self.last_arrival = now
        good = number(fields, "good")
        ts_us, x, y = number(fields, "ts"), number(fields, "x"), number(fields, "y")
        if not good:
            st["no_ball"] += 1
            return
        x, y = float(x), float(y)
        if not (math.isfinite(x) and math.isfinite(y)) or (x == 0.0 and y == 0.0):
            st["rejected_values"] += 1
            return
        t = ts_us * 1e-6 + (wall_offset if wall_offset is not None else now - ts_us * 1e-6)
        if t > now + self.config.future_tolerance_s:
            st["rejected_future"] += 1
            return
        st["samples"] += 1
        if self._latest is None or t > self._latest.t:
            self._latest = BallSample(t, x, y)

    def close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()

    @property
    def stats(self) -> dict:
        return dict(self._stats)


__all__ = ["TrackerBallSensor", "TrackerConfig"]
