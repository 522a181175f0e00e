"""Read a bfly MCAP recording, also one cut short (a killed recorder), and say where it ends.

`read_recording(path)` -> `Recording` (every channel's schema and decoded messages, the
metadata records, and a `ReadReport`); `read_tick_columns(path, names)` streams only some
tick fields into arrays (for long runs: `bfly monitor --file`). Both read the file from
its start record by record (the `mcap` library's `StreamReader`, CRCs checked), so they
need neither the summary nor the footer: a file whose writer was killed is read up to its
last complete chunk, and `ReadReport.cut` says so (byte offset, what was lost). A file that
is not MCAP at all is a `RecordingReadError`.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ReadReport", "Recording", "RecordingReadError", "iter_messages", "read_recording",
           "read_tick_columns", "is_mcap"]

MAGIC = b"\x89MCAP0\r\n"


class RecordingReadError(OSError):
    """The file cannot be read as an MCAP recording at all."""


def is_mcap(path) -> bool:
    """True if the file starts with the MCAP magic."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


@dataclass
class ReadReport:
    """How far a read got. complete: the footer was read (the writer finished the file);
    cut: None, or one line saying where the file ends and why it could not go on."""

    path: str
    size_bytes: int = 0
    bytes_read: int = 0
    messages: int = 0
    complete: bool = False
    cut: str | None = None
    last_log_time_ns: int | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Recording:
    """topics: {topic: {"schema_name", "schema" (dict), "encoding", "messages": [(log_time
    ns, decoded dict)]}}; metadata: {name: {key: JSON-decoded value}}; report."""

    topics: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    report: ReadReport | None = None

    def series(self, topic: str, name: str) -> np.ndarray:
        """One field of a channel as float64 (null -> NaN)."""
        msgs = self.topics[topic]["messages"]
        return np.array([np.nan if m.get(name) is None else m[name] for _, m in msgs], dtype=float)


def _open(path):
    p = Path(path)
    if not is_mcap(p):
        if not p.exists():
            raise RecordingReadError(f"{p}: no such file")
        raise RecordingReadError(f"{p}: not an MCAP file (no MCAP magic at its start)")
    return p


def iter_records(path, report: ReadReport):
    """Yield the records (mcap.records.*) of the file in order; on a cut, fill report.cut
    and stop (never raises for a cut file)."""
    from mcap.records import Footer, Message
    from mcap.stream_reader import StreamReader
    p = _open(path)
    report.size_bytes = p.stat().st_size
    with open(p, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 31)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as exc:   # a truncated or damaged record: the cut
                report.cut = _cut_text(report, exc)
                return
            report.bytes_read = reader._stream.count
            if isinstance(rec, Message):
                report.messages += 1
                report.last_log_time_ns = rec.log_time
            if isinstance(rec, Footer):
                report.complete = True
            yield rec
    if not report.complete and report.cut is None:
        report.cut = _cut_text(report, None)


def _cut_text(report: ReadReport, exc) -> str:
    lost = report.size_bytes - report.bytes_read
    why = f"{type(exc).__name__}: {exc}" if exc is not None and str(exc) else \
        (type(exc).__name__ if exc is not None else "no footer")
    return (f"{report.path}: cut at byte {report.bytes_read} of {report.size_bytes} (no footer: "
            f"the recorder did not finish the file); {report.messages} messages read up to the "
            f"last complete chunk, {lost} bytes after it unreadable ({why})")


def iter_messages(path, report: ReadReport, topics=None):
    """Yield (topic, schema dict or None, log_time ns, raw data bytes) in file order."""
    from mcap.records import Channel, Message, Schema
    schemas, channels = {}, {}
    for rec in iter_records(path, report):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or (topics is not None and ch.topic not in topics):
                continue
            yield ch, schemas.get(ch.schema_id), rec.log_time, rec.data


def read_recording(path) -> Recording:
    """The whole recording decoded (see `Recording`); tolerant of a cut (see module doc)."""
    from mcap.records import Channel, Message, Metadata, Schema
    report = ReadReport(str(path))
    out = Recording(report=report)
    schemas, channels = {}, {}
    for rec in iter_records(path, report):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
            s = schemas.get(rec.schema_id)
            out.topics.setdefault(rec.topic, {
                "schema_name": s.name if s else None, "encoding": rec.message_encoding,
                "schema_encoding": s.encoding if s else None,
                "schema": json.loads(s.data) if s is not None and s.data else None, "messages": []})
        elif isinstance(rec, Message):
            ch = channels[rec.channel_id]
            out.topics[ch.topic]["messages"].append((rec.log_time, json.loads(rec.data)))
        elif isinstance(rec, Metadata):
            out.metadata[rec.name] = {k: _json_or_text(v) for k, v in rec.metadata.items()}
    return out


def _json_or_text(v: str):
    try:
        return json.loads(v)
    except ValueError:
        return v


def tick_topics(path) -> list[str]:
    """The /bfly/<fleet>/<robot>/tick channels of a recording, in file order."""
    from mcap.records import Channel
    rep = ReadReport(str(path))
    out = []
    for rec in iter_records(path, rep):
        if isinstance(rec, Channel) and rec.topic.endswith("/tick") and rec.topic not in out:
            out.append(rec.topic)
    return out


def read_tick_columns(path, names, topic: str | None = None, metadata: dict | None = None,
                      strict: bool = True) -> tuple[dict, ReadReport]:
    """({name: float64 array}, report) of the tick channel `topic` (default: the first
    robot's); a field a message lacks or holds null is NaN. metadata: a dict filled with
    the metadata records met ({name: {key: value}}). Raises RecordingReadError when there
    is no tick channel or (strict) a name is not one of its fields (else it is all NaN)."""
    from array import array
    from mcap.records import Channel, Message, Metadata, Schema
    report = ReadReport(str(path))
    arrays = [array("d") for _ in names]
    nan = float("nan")
    schemas, chan = {}, None
    for rec in iter_records(path, report):
        if isinstance(rec, Message):
            if chan is None or rec.channel_id != chan:
                continue
            m = json.loads(rec.data)
            for a, n in zip(arrays, names):
                v = m.get(n)
                a.append(nan if v is None else v)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel) and chan is None and rec.topic.endswith("/tick") \
                and (topic is None or rec.topic == topic):
            chan, topic = rec.id, rec.topic
            s = schemas.get(rec.schema_id)
            props = json.loads(s.data).get("properties", {}) if s is not None else {}
            missing = [n for n in names if n not in props]
            if missing and strict:
                raise RecordingReadError(f"{path}: {topic} has no field(s) {missing}")
        elif isinstance(rec, Metadata) and metadata is not None:
            metadata[rec.name] = {k: _json_or_text(v) for k, v in rec.metadata.items()}
    if chan is None:
        raise RecordingReadError(f"{path}: no /bfly/<fleet>/<robot>/tick channel"
                                 + (f" ({report.cut})" if report.cut else ""))
    return {n: np.frombuffer(a, dtype=float).copy() for n, a in zip(names, arrays)}, report


def file_size(path) -> int:
    return os.stat(path).st_size
