"""Per-tick telemetry records: a crash-safe CSV a person can open.

File format (UTF-8/ASCII text):

    # {"format": "bfly-telemetry", "version": 1, ...metadata JSON...}
    tick,state,t_deadline_s,...            <- header: column names
    0,1,1234.5678,...                      <- one line per row
    ...
    # {"trailer": {...}}                   <- optional, written by close(trailer=...)

Lines starting with '#' are comments holding JSON (the first is the metadata, a last one
the trailer); spreadsheet tools can be told to skip them. Missing values are `nan`.

Crash safety: rows are kept in memory and handed to the OS in whole lines, one
`os.write` per `flush_every_rows` rows (and on close); `close()` also `os.fsync`s.
- SIGINT / SIGTERM / an exception: the loop closes the writer -> nothing is lost.
- SIGKILL (or a hard crash of the interpreter): the rows since the last flush are lost,
  i.e. at most `flush_every_rows - 1` rows (default 49, < 0.1 s at 500 Hz); everything
  flushed before is in the kernel's page cache and survives the process.
- Power loss: only what was fsync'ed (on close) is guaranteed.
A reader tolerates a truncated last line (`read_telemetry`).

Cost: `write` formats one row with a precompiled %-format string and appends it to a
list (a few microseconds for ~30 columns); it never blocks on the disk except on the
flush every N rows (one write syscall).
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

FORMAT_NAME = "bfly-telemetry"
FORMAT_VERSION = 1
DEFAULT_FORMAT = "%.10g"


class TelemetryError(OSError):
    """A telemetry file cannot be written or read."""


def _json_default(o: Any):
    if isinstance(o, float) and not math.isfinite(o):
        return repr(o)
    if hasattr(o, "item"):
        return o.item()
    return str(o)


def _dumps(obj: Any) -> str:
    text = json.dumps(obj, default=_json_default, allow_nan=True, separators=(",", ":"))
    return text.replace("\n", " ")


class TelemetryWriter:
    """Append-only per-tick CSV writer.

    path: file to create (parent directories are created; an existing file is replaced).
    columns: column names (unique, no commas/whitespace/'#').
    formats: one %-format per column (default "%.10g"; use "%d" only for columns that are
      always integers, "%.15g" for monotonic timestamps to keep microseconds).
    metadata: JSON-able dict written in the first line (config, provenance, ...).
    flush_every_rows: rows buffered before one write to the OS (>= 1).

    `write(values)` takes a tuple in column order. A context manager; `close` is idempotent.
    Runs in the control loop: `write` never blocks except on the periodic flush.
    """

    def __init__(self, path: str | os.PathLike, columns: Sequence[str],
                 formats: Sequence[str] | None = None, metadata: dict | None = None,
                 flush_every_rows: int = 50) -> None:
        cols = tuple(str(c) for c in columns)
        if not cols:
            raise ValueError("telemetry needs at least one column")
        if len(set(cols)) != len(cols):
            dup = sorted({c for c in cols if cols.count(c) > 1})
            raise ValueError(f"duplicate telemetry columns: {dup}")
        for c in cols:
            if not c or any(ch in c for ch in ",#\n\r\t ") or c != c.strip():
                raise ValueError(f"bad telemetry column name {c!r}")
        fmts = tuple(formats) if formats is not None else (DEFAULT_FORMAT,) * len(cols)
        if len(fmts) != len(cols):
            raise ValueError(f"{len(fmts)} formats for {len(cols)} columns")
        if int(flush_every_rows) < 1:
            raise ValueError("flush_every_rows must be >= 1")
        self.path = Path(path)
        self.columns = cols
        self.formats = fmts
        self.flush_every_rows = int(flush_every_rows)
        self._fmt = ",".join(fmts) + "\n"
        # the format must accept exactly one value per column (fails here, not at run time)
        try:
            self._fmt % tuple(0 for _ in cols)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bad telemetry formats {fmts!r}: {exc}") from exc
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                "created_unix_s": time.time(), "flush_every_rows": self.flush_every_rows}
        meta.update(metadata or {})
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise TelemetryError(f"cannot create telemetry file {self.path}: {exc}") from exc
        self._buf: list[str] = []
        self.rows_written = 0
        self._write_text("# " + _dumps(meta) + "\n" + ",".join(cols) + "\n")

    # hot path -------------------------------------------------------------------------
    def write(self, values: tuple) -> None:
        """Append one row (a tuple in column order). Raises TypeError on a wrong count."""
        if self._fd is None:
            raise TelemetryError(f"telemetry file {self.path} is closed")
        buf = self._buf
        buf.append(self._fmt % values)
        self.rows_written += 1
        if len(buf) >= self.flush_every_rows:
            self.flush()

    # ----------------------------------------------------------------------------------
    def flush(self) -> None:
        """Hand the buffered rows to the OS (whole lines, one write)."""
        if self._buf:
            text = "".join(self._buf)
            self._buf.clear()
            self._write_text(text)

    def _write_text(self, text: str) -> None:
        if self._fd is None:
            raise TelemetryError(f"telemetry file {self.path} is closed")
        data = memoryview(text.encode("ascii", "replace"))
        while data:
            n = os.write(self._fd, data)
            data = data[n:]

    def close(self, trailer: dict | None = None) -> None:
        """Flush, append the trailer comment line (if given), fsync and close. Idempotent."""
        if self._fd is None:
            return
        try:
            self.flush()
            if trailer is not None:
                self._write_text("# " + _dumps({"trailer": trailer}) + "\n")
            os.fsync(self._fd)
        finally:
            fd, self._fd = self._fd, None
            os.close(fd)

    @property
    def closed(self) -> bool:
        return self._fd is None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _parse_value(s: str) -> float:
    try:
        return float(s)
    except ValueError:
        return math.nan


def _split_file(path: str | os.PathLike) -> tuple[list[str], list[str], list[str]]:
    """(comment lines, [header], data lines) of a telemetry file; drops a truncated tail."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise TelemetryError(f"cannot read telemetry file {p}: {exc}") from exc
    lines = text.split("\n")
    # the last element is "" for a complete file, or a partial line cut by a crash
    lines = lines[:-1]
    comments, header, data = [], [], []
    for line in lines:
        if line.startswith("#"):
            comments.append(line)
        elif not header:
            header.append(line)
        elif line:
            data.append(line)
    if not header:
        raise TelemetryError(f"{p}: no header line (not a telemetry file or empty)")
    return comments, header, data


def read_telemetry(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a telemetry CSV into {column: float64 array of shape (n_rows,)}.

    Tolerant of a crash: a truncated last line (no newline) is dropped, as is any row
    with the wrong number of fields. Unparseable values become NaN.
    Raises TelemetryError if the file is missing or has no header.
    """
    _, header, data = _split_file(path)
    cols = header[0].split(",")
    n = len(cols)
    rows = []
    for line in data:
        parts = line.split(",")
        if len(parts) == n:
            rows.append([_parse_value(x) for x in parts])
    arr = np.array(rows, dtype=float).reshape(len(rows), n)
    return {c: arr[:, i].copy() for i, c in enumerate(cols)}


def read_columns(path: str | os.PathLike, names) -> dict[str, np.ndarray]:
    """Stream only the named columns of a telemetry CSV into float64 arrays.

    For long runs: memory is 8 bytes per value kept (read_telemetry holds every column of
    every row as Python objects first: ~0.8 GB per 10 minutes at 500 Hz). Same tolerance:
    a truncated last line or a row with the wrong field count is skipped. Raises
    TelemetryError for a missing file, a missing header or an unknown column.
    """
    from array import array
    p = Path(path)
    try:
        fh = p.open("r", encoding="ascii", errors="replace")
    except OSError as exc:
        raise TelemetryError(f"cannot read telemetry file {p}: {exc}") from exc
    with fh:
        cols = None
        for line in fh:
            if line.startswith("#"):
                continue
            cols = line.rstrip("\n").split(",")
            break
        if cols is None:
            raise TelemetryError(f"{p}: no header line (not a telemetry file or empty)")
        missing = [n for n in names if n not in cols]
        if missing:
            raise TelemetryError(f"{p}: no column(s) {missing}")
        idx = [cols.index(n) for n in names]
        out = [array("d") for _ in names]
        n = len(cols)
        for line in fh:
            if not line.endswith("\n") or line.startswith("#"):
                continue
            parts = line[:-1].split(",")
            if len(parts) != n:
                continue
            for a, i in zip(out, idx):
                a.append(_parse_value(parts[i]))
    return {name: np.frombuffer(a, dtype=float).copy() for name, a in zip(names, out)}


def read_telemetry_metadata(path: str | os.PathLike) -> dict:
    """{"header": metadata dict, "trailer": trailer dict or None} of a telemetry file."""
    comments, _, _ = _split_file(path)
    header_meta, trailer = {}, None
    for i, line in enumerate(comments):
        try:
            obj = json.loads(line[1:].strip())
        except (ValueError, RecursionError):          # not JSON, or nested too deep to read
            continue
        if isinstance(obj, dict) and "trailer" in obj:
            trailer = obj["trailer"]
        elif i == 0 and isinstance(obj, dict):
            header_meta = obj
    return {"header": header_meta, "trailer": trailer}
