"""The loop's own timing benchmark (`bfly bench`, section loop): the production `ControlLoop`
in real time with a zero-torque controller on a simulated rigid frame.

Lives in tools/ because it wires a simulated drive (`sim_hal`) to the run-time loop, which
the loop's room may not import.
"""
from __future__ import annotations

import math
import os

from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig, open_loop_telemetry, \
    telemetry_columns

__all__ = ["IdleController", "measure_timing"]

_NAN = math.nan


class IdleController:
    """Zero torque, always ready: measures the loop's own timing."""

    telemetry_fields: tuple[str, ...] = ()

    def ready(self, t, enc, ball):
        return True, "bench"

    def step(self, t, enc, ball):
        return ControlOutput(0.0)


class WideIdleController(IdleController):
    """Zero torque with the production controller's telemetry fields (rows as wide as a
    real run's), their values a smooth function of the encoder: the recording benchmark."""

    def __init__(self) -> None:
        from firmware_py.controller import FIELDS
        self.telemetry_fields = FIELDS

    def step(self, t, enc, ball):
        a = enc.angle_rad if enc is not None else 0.0
        return ControlOutput(0.0, fields={n: a * (i + 1) + 1e-3 * t for i, n in enumerate(self.telemetry_fields)})


def _recorder(record, telemetry_path):
    """The --record recorder following the bench run's CSV (started), or None."""
    if record is None:
        return None
    from tools.recording_live import LiveRecording
    return LiveRecording(record, [(telemetry_path, "bench", 0)], {}).start()


def measure_timing(rate_hz: float = 500.0, duration_s: float = 2.0,
                   telemetry_path: str | None = None, stream=None, realtime=None,
                   record: str | None = None, wide: bool = False) -> dict:
    """Run the loop in real time (MonotonicClock) with a zero-torque controller on a
    `sim_hal.direct_drive.DirectDrive` frame, and return its timing.

    stream: a `firmware_py.stream.StreamConfig` to run the live stream too (its thread
    and Zenoh session), or None. Returns a dict: rate_hz, duration_s, n_ticks,
    lateness_p50_ms / _p99_ms / _max_ms, compute_p50_ms / _p99_ms / _max_ms, overruns,
    skipped_deadlines, exit_code, load_avg_1m (the machine's 1-minute load average at the
    end, for context), lateness_first_ms / lateness_max_rest_ms (tick 0 / the others),
    and with a stream stream_messages / stream_samples. realtime: a
    `firmware_py.realtime.RealtimeConfig` applied to this thread for the run (undone after);
    `realtime` in the result says what was applied and the warnings. record: also record
    the telemetry (telemetry_path required) to this MCAP file as `--record` does (the
    recorder process following the CSV); `recording` in the result is its summary.
    wide: rows as wide as a production run's (`WideIdleController`). Blocks for duration_s.
    """
    from hal.interfaces import MonotonicClock
    from sim_hal.direct_drive import DirectDrive
    from sim_hal.plant_protocol import RigidFramePlant

    clock = MonotonicClock()
    controller = WideIdleController() if wide else IdleController()
    cfg = LoopConfig(rate_hz=rate_hz, duration_s=duration_s)
    tel = open_loop_telemetry(telemetry_path, controller, cfg) if telemetry_path else None
    hub = sink = None
    if stream is not None:
        from firmware_py.stream import StreamHub
        hub = StreamHub(stream)
        sink = hub.robot("bench", 0, telemetry_columns(controller), rate_hz=rate_hz)
        hub.start()
    from firmware_py.realtime import RealtimeConfig, apply_realtime
    rec = _recorder(record, telemetry_path) if tel is not None else None
    try:
        with DirectDrive(RigidFramePlant(), clock, record_max=16) as drive:
            rt = apply_realtime(realtime or RealtimeConfig())
            try:
                res = ControlLoop(drive, None, clock, controller, cfg, tel, sink=sink).run()
            finally:
                rt.restore()
    finally:
        if hub is not None:
            hub.close()
        summary = rec.finish() if rec is not None else None
    out = {"rate_hz": float(rate_hz), "duration_s": float(duration_s)}
    if summary is not None:
        out["recording"] = summary
    out.update(res.timing.as_ms())
    out["realtime"] = rt.as_dict()
    if hub is not None:
        out.update(stream_messages=hub.messages_sent, stream_samples=sink.offered,
                   stream_error=hub.error)
    out["exit_code"] = int(res.exit_code)
    try:
        out["load_avg_1m"] = os.getloadavg()[0]
    except OSError:  # pragma: no cover
        out["load_avg_1m"] = _NAN
    return out
