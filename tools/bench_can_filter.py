"""What a busy bus costs the loop, and what the kernel-side node filter saves (`bfly bench
control`).

The median of `CanMotorDriver.read()` (drain, decode, bookkeeping) per 1 kHz tick with only
its own drive's encoder frame waiting, and with `OTHER_FRAMES` frames of other nodes beside
it (three more drives at 1 kHz and their heartbeats: a busy shared bus):
- over python-can `virtual` (no filter: every frame reaches Python and is decoded, then
  dropped as another node's), always;
- over SocketCAN `vcan0` with the driver's kernel filter (`CanBusConfig.node_filter`,
  CAN_RAW_FILTER) where the kernel has vcan; else unavailable, with the reason.
"""
from __future__ import annotations

import os
import time

from tools.bench_common import BenchContext, Figure, pct, unavailable

__all__ = ["can_filter_figures", "OTHER_FRAMES"]

#: other nodes' frames per tick on the busy bus
OTHER_FRAMES = 3


def _read_times(interface: str, channel: str, busy: bool, ticks: int) -> list[float]:
    """read() wall times (s) of a driver for node 0 while a peer sends node 0's encoder
    frame (+ OTHER_FRAMES of nodes 1..3 when busy) before each tick."""
    import can

    from hal.can_bus import CanBusConfig
    from hal.can_codec import default_codec
    from hal.can_motor import CanMotorConfig, CanMotorDriver
    from hal.interfaces import SimClock
    codec = default_codec()
    clock = SimClock(0.0)
    mine = codec.encode_message(0, "Get_Encoder_Estimates", {"Pos_Estimate": 0.1, "Vel_Estimate": 0.0})
    others = [codec.encode_message(1 + k % 3, "Get_Encoder_Estimates", {"Pos_Estimate": 1.0, "Vel_Estimate": 2.0})
              for k in range(OTHER_FRAMES)]
    peer = can.Bus(interface=interface, channel=channel)
    drv = CanMotorDriver(CanMotorConfig(measure_period_s=0.0, rtt_probe_period_s=0.0,
                                        heartbeat_timeout_s=1e9, encoder_stale_s=1e9),
                         CanBusConfig(interface=interface, channel=channel), clock)
    out = []
    try:
        with drv:
            for _ in range(ticks):
                for m in (others if busy else []):
                    peer.send(m)
                peer.send(mine)
                if interface == "socketcan":
                    time.sleep(0.0002)           # the kernel delivers asynchronously
                clock.advance(0.001)
                t0 = time.perf_counter()
                drv.read()
                out.append(time.perf_counter() - t0)
            st = drv.stats
    finally:
        peer.shutdown()
    if st["encoder_frames"] < ticks // 2:
        raise RuntimeError(f"the driver saw {st['encoder_frames']} of {ticks} encoder frames")
    return out


def _pair(interface: str, channel: str, ticks: int) -> tuple[float, float, str]:
    quiet = _read_times(interface, channel, False, ticks)
    busy = _read_times(interface, channel, True, ticks)
    q, b = pct(quiet, 50) * 1e6, pct(busy, 50) * 1e6
    note = (f"{ticks} ticks each; read() median {q:.1f} us with only the drive's frame, {b:.1f} us with "
            f"{OTHER_FRAMES} other nodes' frames per tick (p99 {pct(quiet, 99) * 1e6:.1f} / "
            f"{pct(busy, 99) * 1e6:.1f} us); the figure: the medians' difference")
    return q, b, note


def can_filter_figures(ctx: BenchContext) -> list[Figure]:
    ticks = ctx.pick(2000, 10000)
    ctx.say(f"control: a busy bus's cost to the driver's read(), {ticks} ticks, virtual / vcan0")
    q, b, note = _pair("virtual", f"bfly-bench-filter-{os.getpid()}", ticks)
    figs = [Figure("busy_bus_read_cost_virtual_unfiltered_us", b - q, "us",
                   note="python-can virtual, no filter (every frame decoded in Python); " + note)]
    name = "busy_bus_read_cost_vcan_kernel_filter_us"
    if not os.path.exists("/sys/class/net/vcan0"):
        return figs + [unavailable(name, "us", "SocketCAN vcan0 absent (this kernel has no CAN: "
                                   "scripts/vcan_up.sh where it has); the kernel-side filter is "
                                   "not measured here")]
    try:
        q, b, note = _pair("socketcan", "vcan0", ticks)
    except Exception as exc:  # noqa: BLE001 - reported as unavailable
        return figs + [unavailable(name, "us", f"vcan0: {type(exc).__name__}: {exc}")]
    return figs + [Figure(name, b - q, "us", note="SocketCAN vcan0 with the node filter; " + note)]
