"""Convert between telemetry CSVs and MCAP recordings (for `bfly log convert` and --record).

`csv_to_mcap(sources, out)`: finished telemetry CSVs -> one MCAP (channels per robot, as
`tools.recording` lays them out); `mcap_to_csv(path, out)`: a recording's tick channel ->
a telemetry CSV `firmware_py.telemetry.read_telemetry` reads (the columns of its schema in
order, the loop's formats, the robot's CSV header as metadata and its trailer when the
recording has one). CSV -> MCAP -> CSV gives the same rows with the same values.
"""
from __future__ import annotations

import math

from tools.recording import RecordingWriter, column_formats
from tools.recording_live import CsvFollower
from tools.recording_read import RecordingReadError, read_recording

__all__ = ["csv_to_mcap", "mcap_to_csv"]


def csv_to_mcap(sources, out, metadata: dict | None = None, chunk_s: float = 0.5,
                chunk_messages: int | None = None) -> dict:
    """Convert finished telemetry CSVs to one MCAP file.

    sources: iterable of (csv path, fleet name, robot id). Returns {"rows": {"/bfly/<fleet>/
    <robot>": n}, "messages": n, "path": str, "cut": [...]}. A CSV without a trailer (a
    killed run) is recorded up to its last complete line with a "recording cut" log message.
    """
    rows, cut = {}, []
    with RecordingWriter(out, metadata, chunk_s=chunk_s, chunk_messages=chunk_messages) as w:
        for path, fleet, robot in sources:
            f = CsvFollower(path, w, fleet, robot)
            try:
                f.poll(final=True)
                if f.rows == 0 and not f.done and not f.path.exists():
                    raise RecordingReadError(f"{path}: no such telemetry file")
                if not f.done:
                    f.rec_cut(f"{path} has no trailer (the run did not end cleanly)")
                    cut.append(str(path))
            finally:
                f.close()
            rows[f"/bfly/{fleet}/{robot}"] = f.rows
        n = w.messages
    return {"rows": rows, "messages": n, "path": str(out), "cut": cut}


def _fmt(fmt: str, v) -> str:
    if v is None:
        return "nan"
    if fmt == "%d":
        return "%d" % v if not isinstance(v, float) or math.isfinite(v) else "nan"
    return fmt % v


def mcap_to_csv(path, out, topic: str | None = None) -> dict:
    """Write the tick channel `topic` (default the first /tick) of a recording as a
    telemetry CSV at `out`. Returns {"rows", "topic", "cut" (the read's cut or None)}."""
    from firmware_py.telemetry import TelemetryWriter
    rec = read_recording(path)
    ticks = [t for t in rec.topics if t.endswith("/tick")]
    if topic is None and ticks:
        topic = ticks[0]
    if topic not in rec.topics:
        raise RecordingReadError(f"{path}: no channel {topic!r} (tick channels: {ticks})")
    ch = rec.topics[topic]
    cols = list((ch["schema"] or {}).get("properties", {}))
    if not cols:
        raise RecordingReadError(f"{path}: {topic} has no JSON schema with its fields")
    prefix = topic[: -len("/tick")]
    header = dict(rec.metadata.get(prefix[1:], {}))
    for k in ("format", "version", "created_unix_s", "flush_every_rows"):
        header.pop(k, None)
    header["converted_from"] = str(path)
    fmts = column_formats(cols)
    w = TelemetryWriter(out, cols, formats=["%s"] * len(cols), metadata=header, flush_every_rows=1000)
    try:
        for _, m in ch["messages"]:
            w.write(tuple(_fmt(f, m.get(c)) for f, c in zip(fmts, cols)))
    finally:
        w.close(trailer=rec.metadata.get(prefix[1:] + "/trailer"))
    return {"rows": len(ch["messages"]), "topic": topic, "cut": rec.report.cut}
