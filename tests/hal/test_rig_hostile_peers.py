"""Hostile peers on bfly's side of the paper's rig: a servo box or a tracker that sends
1 MB of noise, floods valid packets, or stops reading. No call the loop makes (the
driver's read / write / check, the sensor's latest) takes more than one box period
(1.1 ms) of this thread's CPU time (thread CPU time: the VM's stalls of the process are
not the call's; a VM that takes the CPU from a running thread bills it the stolen time, so
`SLOW_ALLOWED` calls may exceed it), and each fault is one line. Real loopback sockets."""
from __future__ import annotations

import os
import socket
import struct
import threading
import time

import pytest

from hal.interfaces import DriveFault, HalError
from hal.servo_motor import ServoMotorConfig, ServoMotorDriver
from hal.tracker_ball import TrackerBallSensor, TrackerConfig

PERIOD_S = 0.0011
SLOW_ALLOWED = 2


def fnv(name: bytes) -> int:
    h = 2166136261
    for c in name:
        h = ((h ^ c) * 16777619) % 2 ** 32
    return h


def hand_state(t_us: int) -> bytes:
    return b"servopkt" + t_us.to_bytes(8, "little", signed=True) + struct.pack("<dd", 0.1, 0.0)


def hand_frame(ts_us: int) -> bytes:
    body = (bytes([5]) + fnv(b"ts").to_bytes(4, "little") + ts_us.to_bytes(8, "little")
            + bytes([3]) + fnv(b"good").to_bytes(4, "little") + (1).to_bytes(4, "little")
            + bytes([8]) + fnv(b"x").to_bytes(4, "little") + struct.pack("<d", 0.1)
            + bytes([8]) + fnv(b"y").to_bytes(4, "little") + struct.pack("<d", 0.1))
    return b"MGic" + (8 + len(body)).to_bytes(4, "little") + body


class Peer:
    """A listening socket; `serve(data)` accepts the client and sends it `data` from a
    thread (the client reads at its own pace)."""

    def __init__(self, rcvbuf: int | None = None) -> None:
        self.srv = socket.socket()
        if rcvbuf:
            self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.conn = None
        self._th = None

    def serve(self, data: bytes = b"") -> None:
        def run():
            self.srv.settimeout(3.0)
            self.conn, _ = self.srv.accept()
            try:
                self.conn.sendall(data)
            except OSError:
                pass                         # the client hung up on it: as intended
        self._th = threading.Thread(target=run, daemon=True)
        self._th.start()

    def close(self) -> None:
        if self._th is not None:
            self._th.join(timeout=5)
        if self.conn is not None:
            self.conn.close()
        self.srv.close()


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


def _cpu(fn):
    t = time.thread_time()
    try:
        fn()
    finally:
        dt = time.thread_time() - t
    return dt


def _driver(port: int) -> ServoMotorDriver:
    return ServoMotorDriver(ServoMotorConfig(f"127.0.0.1:{port}", state_stale_s=10.0,
                                             first_state_timeout_s=10.0))


def _poll_until_raises(fn, exc_type, seconds: float = 3.0):
    """Call fn until it raises exc_type: (the exception, the calls over a period of CPU)."""
    slow, t_end = 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        t = time.thread_time()
        try:
            fn()
        except exc_type as exc:
            return exc, slow + (time.thread_time() - t >= PERIOD_S)
        slow += time.thread_time() - t >= PERIOD_S
        time.sleep(0.0002)
    raise AssertionError(f"no {exc_type.__name__} within {seconds} s")


def test_a_box_sending_1mb_of_noise_stops_the_driver_in_one_short_read(peer):
    peer.serve(os.urandom(1 << 20))
    drv = _driver(peer.port)
    drv.open()
    exc, slow = _poll_until_raises(drv.read, DriveFault)
    assert "corrupted packet from the servo box" in str(exc) and "\n" not in str(exc)
    assert slow <= SLOW_ALLOWED, slow
    drv.close()


def test_a_box_flooding_valid_states_never_holds_a_read(peer):
    peer.serve(b"".join(hand_state(k) for k in range((1 << 20) // 32)))
    drv = _driver(peer.port)
    drv.open()
    slow = 0
    t_end = time.monotonic() + 2.0
    while drv.states_rx < (1 << 20) // 32 and time.monotonic() < t_end:
        slow += _cpu(drv.read) >= PERIOD_S
    assert drv.states_rx > 1000 and slow <= SLOW_ALLOWED, (drv.states_rx, slow)
    drv.close()


def test_a_box_that_stops_reading_faults_without_blocking_a_write():
    p = Peer(rcvbuf=4096)
    try:
        p.serve(hand_state(1))
        drv = _driver(p.port)
        drv.open()
        drv.arm()
        exc, slow = _poll_until_raises(lambda: drv.write(0.0), DriveFault, seconds=10.0)
        assert "does not read what is sent to it" in str(exc), exc
        assert slow <= SLOW_ALLOWED, slow
        drv.close()
    finally:
        p.close()


def test_a_tracker_sending_1mb_of_noise_or_a_flood_never_holds_latest(peer):
    p2 = Peer()
    try:
        peer.serve(os.urandom(1 << 20))
        s1 = TrackerBallSensor(TrackerConfig(f"127.0.0.1:{peer.port}"))
        s1.open()
        exc, slow = _poll_until_raises(s1.latest, HalError)
        assert "corrupted packet from the tracker" in str(exc) and slow <= SLOW_ALLOWED, (exc, slow)
        s1.close()
        ts = time.time_ns() // 1000
        p2.serve(b"".join(hand_frame(ts + k) for k in range((1 << 20) // 56)))
        s2 = TrackerBallSensor(TrackerConfig(f"127.0.0.1:{p2.port}"))
        s2.open()
        slow = 0
        t_end = time.monotonic() + 2.0
        while s2.stats["frames"] < (1 << 20) // 56 and time.monotonic() < t_end:
            slow += _cpu(s2.latest) >= PERIOD_S
        assert s2.stats["frames"] > 1000 and slow <= SLOW_ALLOWED, (s2.stats, slow)
        s2.close()
    finally:
        p2.close()
