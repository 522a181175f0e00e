"""MCAP recordings of runs: the telemetry's rows as JSON messages Foxglove and PlotJuggler open.

A recording is one MCAP file (the `mcap` library; chunks compressed with zstd) holding, per
robot, the channels

    /bfly/<fleet>/<robot>/tick    every telemetry row: state, timing, encoder, ball, torque
                                   requested / commanded / measured, the controller's fields
                                   (estimate, theta, nu, tau, h, s, xi, ...)
    /bfly/<fleet>/<robot>/drive   the drive's own measurements (torque estimate, Iq, bus
                                   voltage and current, FET and motor temperature) and
                                   status, one message per new measurement
    /bfly/<fleet>/<robot>/fleet   a fleet robot's self-time tau, lateness h, its status and
                                   the reference tau* (at most `FLEET_RATE_HZ` of loop time)
    /bfly/<fleet>/<robot>/log     lifecycle changes and the stop reason (`foxglove.Log`)

Message encoding "json", one JSON Schema per channel (schema encoding "jsonschema"), so
the tools show named fields. A value the CSV writes as nan/inf is null. The tick
message's numbers are the CSV's text itself (the same rows, the same values). Times: a
message's log_time is its tick's t_start_s mapped to Unix time in ns (metadata
`unix_minus_loop_s` of the run's CSV header, else its creation time minus the first tick).
Metadata records: "bfly" (the command, its options and the run's spec) and
"bfly/<fleet>/<robot>" (that robot's CSV header: loop config, [motor]/[can]/... config).

The rows come from the run's telemetry CSV (`RobotRecorder.add_line` takes its lines):
the recorder never runs in the control loop (`tools.recording_live` follows the CSV from a
separate process while the robot runs; `tools.recording_convert` converts a finished one).
Crash safety: the writer ends a chunk every `chunk_s` of wall time and hands it to the OS;
a writer killed mid-run leaves a file readable up to its last complete chunk
(`tools.recording_read` reads it and reports the cut).
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

from firmware_py.lifecycle import LifecycleState
from firmware_py.loop_telemetry import BASE_COLUMNS

__all__ = ["RecordingWriter", "RobotRecorder", "topic", "tick_schema",
           "DRIVE_COLUMNS", "FLEET_COLUMNS", "LOG_SCHEMA", "FLEET_RATE_HZ", "column_formats"]

#: the drive channel's columns (present in the CSV of a run whose drive measures them)
DRIVE_COLUMNS = ("drv_t_s", "enc_status", "drv_torque_target_nm", "drv_torque_nm",
                 "drv_iq_setpoint_a", "drv_iq_a", "drv_bus_voltage_v", "drv_bus_current_a",
                 "drv_fet_temp_c", "drv_motor_temp_c")
#: the fleet channel's columns (a fleet robot's FleetController fields and the loop's tau, h)
FLEET_COLUMNS = ("tau", "h", "t_ref", "fleet_status", "fleet_sources", "fleet_tau_star")
FLEET_RATE_HZ = 50.0
_INT_COLUMNS = frozenset(n for n, f in BASE_COLUMNS if f == "%d")
_UNITS = {"_s": "s", "_rad": "rad", "_rad_s": "rad/s", "_nm": "N*m", "_m": "m", "_a": "A",
          "_v": "V", "_c": "degC"}

#: foxglove.Log (JSON): the tools show these in their log panels
LOG_SCHEMA = {
    "title": "foxglove.Log", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer"}}}
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4


def topic(fleet: str, robot, name: str) -> str:
    """The channel name /bfly/<fleet>/<robot>/<name>."""
    return f"/bfly/{fleet}/{robot}/{name}"


def column_formats(columns) -> tuple[str, ...]:
    """The %-format of each column: the loop's own (`BASE_COLUMNS`), else "%.15g" (enough
    for any value the CSV holds: its text comes back as written)."""
    base = dict(BASE_COLUMNS)
    return tuple(base.get(c, "%.15g") for c in columns)


def _unit(name: str) -> str:
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if name.endswith(suffix):
            return _UNITS[suffix]
    return ""


def tick_schema(columns, title: str = "bfly.Tick") -> dict:
    """A JSON Schema of an object with one property per column (in order): integers for
    the loop's integer columns, else a number or null (NaN), described with its unit."""
    props = {}
    for c in columns:
        p = {"type": "integer"} if c in _INT_COLUMNS else {"type": ["number", "null"]}
        u = _unit(c)
        if u:
            p["description"] = u
        props[c] = p
    return {"title": title, "type": "object", "properties": props, "required": list(columns)}


def _null(v: str) -> str:
    """CSV text -> JSON number text: nan / inf / -inf (and an empty field) become null."""
    return "null" if not v or v[-1] in "nfNF" else v


class RecordingWriter:
    """One MCAP file being written (see module doc). path: created (parents too), replaced.
    metadata: {name: JSON-able dict}, each a metadata record (values JSON text).
    chunk_s: longest wall time a message waits in an unfinished chunk (crash safety);
    chunk_messages: instead, end a chunk every this many messages (a conversion that
    lays chunks out as the live recorder would at a known rate: `bfly bench`).
    A context manager; `close` writes the summary and fsyncs (idempotent)."""

    def __init__(self, path, metadata: dict | None = None, chunk_s: float = 0.5,
                 chunk_messages: int | None = None) -> None:
        from mcap.writer import CompressionType, Writer
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=8 << 20, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="bfly")
        self._schemas: dict[str, int] = {}
        self.chunk_s = float(chunk_s)
        self.chunk_messages = chunk_messages
        self._m_flush = 0
        self._t_flush = time.monotonic()
        self.messages = 0
        self.closed = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    def add_metadata(self, name: str, data: dict) -> None:
        """A metadata record: each value as JSON text (strings as they are)."""
        self._w.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v, default=str)
                                    for k, v in data.items()})

    def channel(self, name: str, schema: dict) -> int:
        """Register a JSON channel with its JSON Schema; returns its id."""
        text = json.dumps(schema)
        sid = self._schemas.get(text)
        if sid is None:
            sid = self._schemas[text] = self._w.register_schema(
                name=schema.get("title", name), encoding="jsonschema", data=text.encode())
        return self._w.register_channel(topic=name, message_encoding="json", schema_id=sid)

    def write(self, channel_id: int, t_ns: int, text: str) -> None:
        self._w.add_message(channel_id, log_time=t_ns, data=text.encode(), publish_time=t_ns,
                            sequence=self.messages)
        self.messages += 1

    def maybe_flush(self, now: float | None = None) -> None:
        """End the chunk and hand it to the OS if it is older than chunk_s."""
        if self.chunk_messages is not None:
            if self.messages - self._m_flush >= self.chunk_messages:
                self._w.flush()
                self._m_flush = self.messages
            return
        now = time.monotonic() if now is None else now
        if now - self._t_flush >= self.chunk_s:
            self._w.flush()
            self._t_flush = now

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()

    def robot(self, fleet: str, robot, header: dict | None = None) -> "RobotRecorder":
        return RobotRecorder(self, fleet, robot, header or {})

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


class RobotRecorder:
    """One robot's channels in a `RecordingWriter`, fed its telemetry CSV's lines.

    header: the CSV's metadata (its first line's JSON), recorded as metadata
    "bfly/<fleet>/<robot>". `columns(names)` with the header line's names first, then
    `add_line(text)` per data line (no newline), then `trailer(dict)` once if the CSV has
    one; `cut(reason)` when the run ended without one.
    """

    def __init__(self, writer: RecordingWriter, fleet: str, robot, header: dict) -> None:
        self.w, self.fleet, self.robot = writer, str(fleet), robot
        self.header = header
        self.rows = 0
        self._cols: tuple[str, ...] | None = None
        self._offset: float | None = header.get("unix_minus_loop_s")
        self._state = None
        self._last_t = math.nan
        self._drv_t = None
        self._next_fleet_t = -math.inf
        if header:
            writer.add_metadata(f"bfly/{fleet}/{robot}", header)
        self._log = writer.channel(topic(fleet, robot, "log"), LOG_SCHEMA)

    def columns(self, names) -> None:
        cols = self._cols = tuple(names)
        self._keys = tuple(f'"{c}":' for c in cols)
        self._i_t = cols.index("t_start_s")
        self._i_state = cols.index("state")
        self._tick = self.w.channel(topic(self.fleet, self.robot, "tick"), tick_schema(cols))
        self._drive = self._sub(DRIVE_COLUMNS, "drive", "bfly.Drive", need="drv_t_s")
        self._i_drv = cols.index("drv_t_s") if self._drive is not None else -1
        self._fleet = self._sub(FLEET_COLUMNS, "fleet", "bfly.Fleet", need="fleet_status")

    def _sub(self, names, name, title, need):
        idx = [self._cols.index(c) for c in names if c in self._cols]
        if need not in self._cols:
            return None
        sub = [self._cols[i] for i in idx]
        ch = self.w.channel(topic(self.fleet, self.robot, name), tick_schema(("t_s",) + tuple(sub), title))
        return ch, idx, tuple(f'"{c}":' for c in sub)

    def _sub_text(self, t_text: str, sub, fields) -> str:
        _, idx, keys = sub
        return '{"t_s":' + t_text + "".join("," + k + _null(fields[i]) for k, i in zip(keys, idx)) + "}"

    def add_line(self, line: str) -> bool:
        """One CSV data line; False (skipped) if it has the wrong number of fields."""
        fields = line.split(",")
        cols = self._cols
        if cols is None or len(fields) != len(cols):
            return False
        try:
            t = float(fields[self._i_t])
            state = int(fields[self._i_state])
        except ValueError:
            return False
        if self._offset is None:
            self._offset = float(self.header.get("created_unix_s", time.time())) - t
        t_ns = _ns(t + self._offset)
        self._last_t = t
        self.w.write(self._tick, t_ns, "{" + ",".join(k + _null(v) for k, v in zip(self._keys, fields)) + "}")
        self.rows += 1
        if self._drive is not None:
            d = fields[self._i_drv]
            if d != self._drv_t and _null(d) != "null":
                self._drv_t = d
                self.w.write(self._drive[0], _ns(float(d) + self._offset), self._sub_text(d, self._drive, fields))
        if self._fleet is not None and t >= self._next_fleet_t:
            self._next_fleet_t = t + 1.0 / FLEET_RATE_HZ
            self.w.write(self._fleet[0], t_ns, self._sub_text(fields[self._i_t], self._fleet, fields))
        if state != self._state:
            self._state_changed(t, state)
        return True

    def _state_changed(self, t: float, state: int) -> None:
        try:
            name = LifecycleState(state).name
        except ValueError:
            name = str(state)
        if self._state is not None or name != "ARMED":
            self.log(t, LOG_INFO, f"state {name}")
        self._state = state

    def log(self, t: float, level: int, message: str) -> None:
        """A foxglove.Log message at loop time t (s)."""
        if math.isnan(t):
            t = self._last_t
        ns = _ns(time.time()) if math.isnan(t) or self._offset is None else _ns(t + self._offset)
        text = json.dumps({"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "level": int(level),
                           "message": message, "name": f"bfly/{self.fleet}/{self.robot}",
                           "file": "", "line": 0})
        self.w.write(self._log, ns, text)

    def trailer(self, trailer: dict) -> None:
        """The CSV's trailer: the stop reason (error level unless the exit code is 0)."""
        code = trailer.get("exit_code")
        t = trailer.get("t_stop_s")
        t = float(t) if isinstance(t, (int, float)) else math.nan
        level = LOG_INFO if code in (0, None) else LOG_ERROR
        self.log(t, level, f"stopped: {trailer.get('stop_reason', '?')} (exit code {code})")
        self.w.add_metadata(f"bfly/{self.fleet}/{self.robot}/trailer", trailer)

    def cut(self, reason: str) -> None:
        self.log(math.nan, LOG_ERROR, f"recording cut: {reason}")
