"""Bug 16.1, in real time: a hostile peer on the slcan TCP link injects garbage between the
control loop (the `bfly run --backend can` loop: `ControlLoop` + the real `CanMotorDriver`
over python-can's slcan client on socket://127.0.0.1:PORT) and the simulated drive (an
`SlcanServer` bridging to a `SimulatedDrive` in real time). The hostile peer is a TCP
proxy between the two that forwards everything and adds its own bytes towards the
controller. Before the fix 8 KB stalled the loop 593 ms ("no heartbeat for 633 ms") and
16 KB before arming made `bfly run` ignore its arm timeout and SIGTERM for ~100 s.

The encoder limit is relaxed as in tests/system/test_faults_slcan.py (this shared VM stalls a
process for tens of ms), and so is the heartbeat timeout (1 s); the loop's lateness is
asserted directly.
"""
from __future__ import annotations

import os
import random
import signal
import socket
import threading
import time
import uuid

import can
import pytest

from firmware_py.lifecycle import ExitCode
from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig
from hal.can_bus import CanBusConfig
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.interfaces import MonotonicClock
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from sim_hal.plant_protocol import RigidFramePlant
from sim_hal.slcan_server import SlcanServer

RATE_HZ = 500.0
STALE_PERIODS = 100.0
#: heartbeat watchdog (and arm confirmation) relaxed as in test_faults_slcan.py: a loaded
#: host can keep the in-process drive from confirming the arming within 0.3 s; that the
#: loop kept its deadlines is asserted directly (lateness)
HEARTBEAT_S = 1.0
MB = 1 << 20


class HostileProxy:
    """TCP proxy 127.0.0.1:port -> the slcan server that can inject bytes to the client."""

    def __init__(self, server_port: int) -> None:
        self.server_port = server_port
        self.listen = socket.socket()
        self.listen.bind(("127.0.0.1", 0))
        self.listen.listen(1)
        self.port = self.listen.getsockname()[1]
        self.client: socket.socket | None = None
        self.upstream: socket.socket | None = None
        self.lock = threading.Lock()
        self.connected = threading.Event()
        self.stop = threading.Event()
        self.injected = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        try:
            self.client, _ = self.listen.accept()
        except OSError:
            return
        self.upstream = socket.create_connection(("127.0.0.1", self.server_port))
        for s in (self.client, self.upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connected.set()
        threading.Thread(target=self._pump, args=(self.client, self.upstream, False),
                         daemon=True).start()
        self._pump(self.upstream, self.client, True)

    def _pump(self, src: socket.socket, dst: socket.socket, to_client: bool) -> None:
        while not self.stop.is_set():
            try:
                data = src.recv(65536)
            except OSError:
                return
            if not data:
                return
            try:
                if to_client:
                    with self.lock:
                        dst.sendall(data)
                else:
                    dst.sendall(data)
            except OSError:
                return

    def inject(self, data: bytes) -> None:
        """Send `data` to the controller between two forwarded segments."""
        if not self.connected.wait(5.0):
            raise OSError("no client")
        with self.lock:
            self.client.sendall(data)
        self.injected += len(data)

    def close(self) -> None:
        self.stop.set()
        for s in (self.client, self.upstream, self.listen):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass


def garbage(n: int, seed: int) -> list[bytes]:
    """n bytes of garbage in 64 KB pieces: alternately without any line terminator and
    random bytes (which contain CR and BEL, so many short bad lines)."""
    rng = random.Random(seed)
    out = []
    for k in range(n // 65536):
        if k % 2 == 0:
            out.append(bytes(rng.choice(b"0123456789ABCDEFtT") for _ in range(65536)))
        else:
            out.append(rng.randbytes(65536))
    return out


class _Torque:
    """A small constant torque once active; `ready` after `ready_after_s` (inf: never)."""

    telemetry_fields = ()

    def __init__(self, ready_after_s: float = 0.0) -> None:
        self.ready_after_s, self.t0 = ready_after_s, None

    def ready(self, t, enc, ball):
        self.t0 = t if self.t0 is None else self.t0
        return t - self.t0 >= self.ready_after_s, "waiting for the test"

    def step(self, t, enc, ball):
        return ControlOutput(0.002)


@pytest.fixture
def hil():
    channel = f"bfly-slcan-garbage-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    server_bus = can.Bus(interface="virtual", channel=channel)
    server = SlcanServer(server_bus).start()
    drive = SimulatedDrive(SimDriveConfig(), RigidFramePlant(), drive_bus)
    proxy = HostileProxy(server.port)
    clock = MonotonicClock()
    drv = CanMotorDriver(CanMotorConfig(encoder_stale_s=STALE_PERIODS / RATE_HZ,
                                        heartbeat_timeout_s=HEARTBEAT_S, torque_limit_nm=0.1),
                         CanBusConfig(interface="slcan", channel=f"socket://127.0.0.1:{proxy.port}"),
                         clock)
    drive.start_realtime()
    try:
        yield drv, proxy, clock
    finally:
        proxy.close()
        server.close()
        drive.close()
        server_bus.shutdown()
        drive_bus.shutdown()


def _inject_from(proxy: HostileProxy, t_start: float, pieces: list[bytes], spacing_s: float):
    def run():
        while time.monotonic() < t_start:
            time.sleep(0.005)
        for p in pieces:
            try:
                proxy.inject(p)
            except OSError:
                return
            time.sleep(spacing_s)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.timeout(60)
def test_a_megabyte_of_garbage_during_a_run_does_not_stall_the_loop(hil):
    drv, proxy, clock = hil
    cfg = LoopConfig(rate_hz=RATE_HZ, duration_s=3.0, encoder_stale_periods=STALE_PERIODS)
    # from 1 s after the start, 1 MB in 16 pieces of 64 KB, 30 ms apart
    inj = _inject_from(proxy, time.monotonic() + 1.0, garbage(MB, 1), 0.03)
    with drv:
        res = ControlLoop(drv, None, clock, _Torque(), cfg).run(install_signal_handlers=False)
        link = drv.stats["link"]
    inj.join(timeout=5)
    tm = res.timing
    print(f"\n[slcan garbage] injected {proxy.injected} B during the run: {res.stop_reason}, "
          f"lateness p99 {tm.lateness_p99_s * 1e3:.1f} ms max {tm.lateness_max_s * 1e3:.1f} ms, "
          f"{tm.overruns} overruns, {link['rx_garbage_lines']} garbage lines dropped")
    assert proxy.injected == MB
    assert res.exit_code == ExitCode.OK, res.stop_reason           # no heartbeat lost
    assert link["rx_garbage_lines"] > 1000 and link["rx_errors"] == 0
    # the loop kept its deadlines (a VM stall of up to ~50 ms is this host's normal)
    assert tm.lateness_max_s < 0.15


@pytest.mark.timeout(60)
@pytest.mark.parametrize("stop", ["arm_timeout", "sigterm"])
def test_garbage_before_arming_leaves_arm_timeout_and_sigterm_prompt(hil, stop):
    """Garbage from the first byte on (1 MB over the first 0.5 s, then 64 KB every 0.1 s)
    while the controller is never ready: the arm timeout (1 s) ends the run on time; or a
    SIGTERM at 0.6 s ends it at the next tick."""
    drv, proxy, clock = hil
    arm_timeout = 1.0 if stop == "arm_timeout" else 30.0
    cfg = LoopConfig(rate_hz=RATE_HZ, duration_s=30.0, arm_timeout_s=arm_timeout,
                     encoder_stale_periods=STALE_PERIODS)
    pieces = garbage(MB, 2)
    inj = _inject_from(proxy, 0.0, pieces + pieces[:2] * 20, 0.03)
    t_sig = None
    timer = None
    running = threading.Event()
    if stop == "sigterm":
        def kill():
            nonlocal t_sig
            if running.is_set():              # never at the test process itself
                t_sig = time.monotonic()
                os.kill(os.getpid(), signal.SIGTERM)
        timer = threading.Timer(0.6, kill)
    # a SIGTERM outside the loop's own handler must not end the test run
    previous = signal.signal(signal.SIGTERM, lambda *_: None)
    t0 = time.monotonic()
    try:
        with drv:
            if timer is not None:
                timer.start()
            running.set()
            res = ControlLoop(drv, None, clock, _Torque(ready_after_s=float("inf")), cfg).run()
            running.clear()
            link = drv.stats["link"]
    finally:
        running.clear()
        if timer is not None:
            timer.cancel()
        signal.signal(signal.SIGTERM, previous)
    elapsed = time.monotonic() - t0
    proxy.stop.set()
    inj.join(timeout=10)
    print(f"\n[slcan garbage] before arming, {stop}: ended after {elapsed:.2f} s "
          f"({res.stop_reason}), {link['rx_garbage_lines']} garbage lines")
    assert link["rx_garbage_lines"] > 1000
    if stop == "arm_timeout":
        assert res.exit_code == ExitCode.ARM_TIMEOUT, res.stop_reason
        assert elapsed < arm_timeout + 1.0
    else:
        assert res.exit_code == ExitCode.TERMINATED, res.stop_reason
        assert res.t_stop_s - t_sig < 0.2
