"""The simulated robot's servo box and tracker over real loopback sockets: what they send
(parsed here by hand from the protocol's facts), hostile peers (garbage, a stalled reader,
1 MB of noise) dropped while a good client keeps its stream, and the tracker ball sensor
against the simulated tracker. Real time, each case bounded to about a second."""
from __future__ import annotations

import math
import os
import socket
import struct
import threading
import time

import pytest

from hal.interfaces import HalError
from hal.tracker_ball import TrackerBallSensor, TrackerConfig
from sim_hal.plant_protocol import RigidFramePlant
from sim_hal.servo_box import SimServoBox
from sim_hal.tracker_server import SimTracker


def fnv(name: bytes) -> int:
    h = 2166136261
    for c in name:
        h = ((h ^ c) * 16777619) % 2 ** 32
    return h


def start_cmd() -> bytes:
    return b"servopkt" + b"start\0\0\0" + (0).to_bytes(8, "little") + struct.pack("<d", 0.0)


def tracker_start() -> bytes:
    body = bytes([5]) + fnv(b"ts").to_bytes(4, "little") + (1).to_bytes(8, "little") \
        + bytes([9]) + fnv(b"cmd").to_bytes(4, "little") + (5).to_bytes(4, "little") + b"start"
    return b"MGic" + (8 + len(body)).to_bytes(4, "little") + body


def connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(2.0)
    s.connect(("127.0.0.1", port))
    return s


def read_n(s: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = s.recv(n - len(out))
        if not chunk:
            break
        out += chunk
    return out


def wait_for(cond, timeout: float = 3.0) -> bool:
    t_end = time.monotonic() + timeout
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.01)
    return cond()


def blast(port: int, data: bytes) -> None:
    try:
        with connect(port) as s:
            s.sendall(data)
    except OSError:
        pass                            # the server hung up on the noise: as intended


@pytest.fixture
def box():
    events: list[str] = []
    b = SimServoBox(RigidFramePlant(), on_event=events.append)
    b.events = events
    b.start()
    yield b
    b.close()


def test_box_streams_states_and_takes_torque(box):
    with connect(box.port) as s:
        s.sendall(start_cmd())
        raw = read_n(s, 32 * 20)
        assert len(raw) == 640
        pk = [raw[i:i + 32] for i in range(0, 640, 32)]
        assert all(p[:8] == b"servopkt" for p in pk)
        ts = [int.from_bytes(p[8:16], "little", signed=True) for p in pk]
        assert ts == sorted(ts) and abs(ts[-1] * 1e-6 - time.time()) < 1.0
        s.sendall(b"servopkt" + b"torque\0\0" + (0).to_bytes(8, "little") + struct.pack("<d", 9.0))
        assert wait_for(lambda: box.torque_nm == 0.5)          # clamped to the box's maximum
        s.sendall(b"servopkt" + b"stop\0\0\0\0" + (0).to_bytes(8, "little") + struct.pack("<d", 0.0))
        assert wait_for(lambda: box.torque_nm == 0.0)


def test_box_drops_hostile_clients_and_keeps_its_period(box):
    good = connect(box.port)
    good.sendall(start_cmd())
    read_n(good, 32)
    with connect(box.port) as second:                        # one client at a time
        assert second.recv(1) == b""
    good.close()
    assert wait_for(lambda: box._client is None)
    box.stats["max_period_gap_s"] = box.stats["max_period_cpu_s"] = 0.0
    box.stats["cpu_overruns"] = 0
    with connect(box.port) as g:                             # garbage: a wrong magic
        g.sendall(b"hello, this is not a servo pkt!!")
        assert wait_for(lambda: any("corrupted" in e for e in box.events))
    blast(box.port, os.urandom(1 << 20))                     # 1 MB of noise
    assert wait_for(lambda: sum("corrupted" in e for e in box.events) >= 2)
    stalled = connect(box.port, rcvbuf=4096)                 # starts, then never reads
    stalled.sendall(start_cmd())
    assert wait_for(lambda: any("stopped reading" in e for e in box.events), timeout=6.0)
    stalled.close()
    with connect(box.port) as s:                             # and the next client is served
        s.sendall(start_cmd())
        assert len(read_n(s, 320)) == 320
    # no period's work took more than a period of CPU (a VM that takes the CPU away from a
    # running thread bills it the stolen time: at most twice allowed), and the period never
    # stalled beyond what this VM does to any thread (20-50 ms, more under a heavy load)
    assert box.stats["cpu_overruns"] <= 2, box.stats
    assert box.stats["max_period_gap_s"] < 0.15, box.stats


@pytest.fixture
def tracker():
    events: list[str] = []
    tr = SimTracker(on_event=events.append)
    tr.events = events
    tr.start()
    yield tr
    tr.close()


def _feed(tracker, stop, t_sent, dt_max):
    k = 0
    while not stop.is_set():
        t = time.monotonic() - 0.01
        t0 = time.perf_counter()
        tracker.send(t, 0.3 + 0.001 * (k % 1000), 0.1)
        dt_max[0] = max(dt_max[0], time.perf_counter() - t0)
        t_sent.append(t)
        k += 1
        time.sleep(0.001)           # a 1 kHz camera: a stalled reader's backlog builds fast


def test_tracker_frames_by_hand_and_hostile_clients(tracker):
    stop, t_sent, dt_max = threading.Event(), [], [0.0]
    feeder = threading.Thread(target=_feed, args=(tracker, stop, t_sent, dt_max), daemon=True)
    feeder.start()
    try:
        with connect(tracker.port) as s:
            s.sendall(tracker_start())
            raw = read_n(s, 56)
            assert raw[:4] == b"MGic" and int.from_bytes(raw[4:8], "little") == 56
            layout = [(raw[8], raw[9:13]), (raw[21], raw[22:26]), (raw[30], raw[31:35]),
                      (raw[43], raw[44:48])]
            assert layout == [(5, fnv(b"ts").to_bytes(4, "little")), (3, fnv(b"good").to_bytes(4, "little")),
                              (8, fnv(b"x").to_bytes(4, "little")), (8, fnv(b"y").to_bytes(4, "little"))]
            assert int.from_bytes(raw[26:30], "little", signed=True) == 1
            x, y = struct.unpack("<d", raw[35:43])[0], struct.unpack("<d", raw[48:56])[0]
            assert 0.15 < math.atan2(x, y) < 1.5                # varphi - vartheta = 0.2 + 0.001 (k mod 1000)
            with connect(tracker.port) as g:
                g.sendall(b"\xde\xad\xbe\xef" * 8)
                assert wait_for(lambda: any("corrupted" in e for e in tracker.events))
            blast(tracker.port, os.urandom(1 << 20))
            assert wait_for(lambda: sum("corrupted" in e for e in tracker.events) >= 2)
            with connect(tracker.port) as n:
                n.sendall(b"MGic" + (8).to_bytes(4, "little"))  # a packet, but not "start"
                assert wait_for(lambda: any("did not start" in e for e in tracker.events))
            stalled = connect(tracker.port, rcvbuf=4096)
            stalled.sendall(tracker_start())
            assert wait_for(lambda: any("stopped reading" in e for e in tracker.events), timeout=8.0)
            stalled.close()
            s.settimeout(0.5)
            assert s.recv(4096)                                  # the good client still gets frames
    finally:
        stop.set()
        feeder.join()
    assert dt_max[0] < 0.05, dt_max                              # queuing a frame never blocked
    assert tracker.stats["slow_wakes"] <= 2, tracker.stats          # nor did a wake hold the lock


def test_tracker_ball_sensor_against_the_simulated_tracker(tracker):
    sensor = TrackerBallSensor(TrackerConfig(f"127.0.0.1:{tracker.port}"))
    sensor.open()
    try:
        assert wait_for(lambda: tracker.stats["clients"] == 1 and tracker._clients[0].started)
        t_exp = time.monotonic() - 0.012
        tracker.send(t_exp, 1.0, 0.25)
        assert wait_for(lambda: sensor.latest() is not None)
        b = sensor.latest()
        assert abs(b.t - t_exp) < 0.002                          # the exposure, on the loop clock
        assert math.isclose(0.25 + math.atan2(b.x_m, b.y_m), 1.0, abs_tol=1e-9)
        tracker.send(time.monotonic() + 1.0, 1.1, 0.25)          # from the future: refused
        assert wait_for(lambda: (sensor.latest(), sensor.stats["rejected_future"])[1] == 1)
        assert sensor.latest().t == b.t
    finally:
        sensor.close()


def test_tracker_ball_sensor_no_ball_corrupted_and_closed():
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(2.0)
    port = srv.getsockname()[1]

    def frame(good: int) -> bytes:
        body = (bytes([5]) + fnv(b"ts").to_bytes(4, "little") + (time.time_ns() // 1000).to_bytes(8, "little")
                + bytes([3]) + fnv(b"good").to_bytes(4, "little") + good.to_bytes(4, "little")
                + bytes([8]) + fnv(b"x").to_bytes(4, "little") + struct.pack("<d", 0.1)
                + bytes([8]) + fnv(b"y").to_bytes(4, "little") + struct.pack("<d", 0.1))
        return b"MGic" + (8 + len(body)).to_bytes(4, "little") + body
    for ending, match in ((b"MGix" + b"\0" * 60, "corrupted packet from the tracker at 127.0.0.1:.*magic"),
                          (None, "tracker at 127.0.0.1:\\d+ closed the connection")):
        sensor = TrackerBallSensor(TrackerConfig(f"127.0.0.1:{port}"))
        sensor.open()
        conn, _ = srv.accept()
        assert read_n(conn, 8)[:4] == b"MGic"                    # the start packet
        conn.sendall(frame(0))
        assert wait_for(lambda s=sensor: (s.latest(), s.stats["no_ball"])[1] == 1)
        assert sensor.latest() is None
        if ending is None:
            conn.close()
        else:
            conn.sendall(ending)
        with pytest.raises(HalError, match=match):
            wait_for(lambda s=sensor: s.latest() and False)
        sensor.close()
        if ending is not None:
            conn.close()
    srv.close()
