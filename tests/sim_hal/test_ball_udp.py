"""The ball samples over loopback UDP (`sim_hal.ball_sensors.UdpBallSender` ->
`UdpBallSensor`, the hardware-in-the-loop ball channel of `bfly sim-robot` / `bfly run
--backend can --ball udp`), with real sockets on 127.0.0.1 and a simulated clock.

Bug 16.10: one datagram with an exposure time of 1e300 became the sensor's newest sample
for good; every valid sample after it was skipped, and the robot stopped 0.3 s later on
"ball lost" although 60 Hz of good samples kept coming. Samples from the future are now
refused and counted, and only the configured sender is heard."""
from __future__ import annotations

import socket
import struct
import time

import pytest

from hal.interfaces import SimClock
from sim_hal.ball_sensors import BALL_FORMAT, BALL_MAGIC, UdpBallSender, UdpBallSensor


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _drain(sensor, want_received: int, timeout_s: float = 2.0):
    """latest() until `want_received` samples were accepted (datagrams are asynchronous)."""
    deadline = time.monotonic() + timeout_s
    b = sensor.latest()
    while sensor.received + sensor.rejected_future + sensor.rejected_sender < want_received \
            and time.monotonic() < deadline:
        time.sleep(0.002)
        b = sensor.latest()
    return b


@pytest.fixture
def link():
    clock = SimClock()
    clock.advance(100.0)
    src = f"127.0.0.1:{_free_udp_port()}"
    sensor = UdpBallSensor("127.0.0.1:0", sender=src, clock=clock)
    sensor.open()
    sender = UdpBallSender(f"127.0.0.1:{sensor.port}", src)
    yield clock, sensor, sender
    sender.close()
    sensor.close()


def test_a_sample_from_the_future_is_refused_and_good_samples_go_on(link):
    clock, sensor, sender = link
    sender.send(clock.now() - 0.015, 0.5)
    assert _drain(sensor, 1).t == pytest.approx(clock.now() - 0.015)
    sender.send(1e300, 0.7)                                  # the hostile datagram
    sender.send(clock.now() + 0.049, 0.6)                    # within the 50 ms tolerance
    _drain(sensor, 3)
    assert sensor.rejected_future == 1
    assert sensor.latest().varphi_rad == 0.6
    # 0.5 s of 60 Hz samples: each one is the newest at once (nothing stuck ahead of them)
    clock.advance(0.05)
    for k in range(30):
        clock.advance(1 / 60)
        sender.send(clock.now() - 0.015, 0.01 * k)
        b = _drain(sensor, 4 + k)
        assert b.t == pytest.approx(clock.now() - 0.015) and b.varphi_rad == pytest.approx(0.01 * k)
    assert sensor.received == 32 and sensor.rejected_future == 1


def test_only_the_configured_sender_is_heard(link):
    clock, sensor, sender = link
    sender.send(clock.now() - 0.015, 0.5)
    _drain(sensor, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as intruder:
        intruder.bind(("127.0.0.1", 0))
        # a well-formed, plausible sample, newer than the genuine one
        intruder.sendto(struct.pack(BALL_FORMAT, BALL_MAGIC, 9, clock.now(), 2.0, 1.0),
                        ("127.0.0.1", sensor.port))
        b = _drain(sensor, 2)
    assert sensor.rejected_sender == 1 and b.varphi_rad == 0.5


def test_any_sender_when_asked_and_the_sender_binding_is_checked():
    clock = SimClock()
    sensor = UdpBallSensor("127.0.0.1:0", sender="any", clock=clock)
    sensor.open()
    try:
        with UdpBallSenderCtx(f"127.0.0.1:{sensor.port}") as s:
            s.send(clock.now(), 0.25)
            assert _drain(sensor, 1).varphi_rad == 0.25
    finally:
        sensor.close()
    with pytest.raises(ValueError, match="loopback only"):
        UdpBallSensor("127.0.0.1:0", sender="10.0.0.1:5")
    with pytest.raises(ValueError, match="future_tolerance_s"):
        UdpBallSensor("127.0.0.1:0", future_tolerance_s=float("nan"))


class UdpBallSenderCtx(UdpBallSender):
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def test_the_default_sender_is_the_port_after_the_ball_port():
    from sim_hal.ball_sensors import default_ball_source
    assert default_ball_source("127.0.0.1:47001") == "127.0.0.1:47002"
    with pytest.raises(ValueError, match="give the sender"):
        default_ball_source("127.0.0.1:65535")
