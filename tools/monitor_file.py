"""`bfly monitor --file`: a finished run's telemetry CSV as the same page, decimated.

`load_track(path)` reads only the columns the page plots (numpy's C reader), and reduces
them to at most `max_points` samples: each sample is the last row of a bucket of rows,
except that `lateness_max_s` / `compute_max_s` are the bucket's maxima, `clipped` is 1 if
any row of the bucket was clipped and `overruns` counts the ticks that skipped deadlines
up to the bucket's end - the same meaning as in the live stream, so a timing spike or a
clipped tick survives any decimation. A truncated last line (a killed run) is dropped.

`write_synthetic(path, minutes, rate_hz)` writes a file of the loop's layout for the
benchmark (`bfly bench sim`: 10 minutes at 500 Hz).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from firmware_py.lifecycle import LifecycleState
from firmware_py.stream import STREAM_COLUMNS
from firmware_py.telemetry import TelemetryError
from tools.monitor import Track

DEFAULT_MAX_POINTS = 4000
#: the largest file `bfly monitor --file` reads (it holds the file in memory): about 50
#: minutes of the loop's telemetry at 500 Hz
MAX_FILE_BYTES = 1 << 30
#: stream column -> loop telemetry column (loaded as-is, last row of each bucket)
_PLAIN = {"t": "t_start_s", "state": "state", "lateness_s": "lateness_s", "theta": "theta",
          "nu": "nu", "tau": "tau", "h": "h", "s": "s", "xi1": "xi1", "xi2": "xi2",
          "xi3": "xi3", "u_ff": "u_ff", "u_stab": "u_stab", "u_sync": "u_sync",
          "torque_request_nm": "torque_request_nm", "torque_nm": "torque_cmd_nm",
          "ball_quality": "ball_quality", "innovation": "ball_innovation"}
_EXTRA = ("compute_s", "skipped", "clipped")


def _read_lines(data: bytes, path: Path) -> tuple[list[bytes], list[str], list[bytes]]:
    """(comment lines, header column names, data lines) of a telemetry file's bytes."""
    lines = data.split(b"\n")
    if not data.endswith(b"\n"):
        lines = lines[:-1]                        # a line cut by a crash
    i = 0
    while i < len(lines) and lines[i].startswith(b"#"):
        i += 1
    if i >= len(lines):
        raise TelemetryError(f"{path}: no header line (not a telemetry file or empty)")
    header = lines[i].decode("ascii", "replace").split(",")
    body = lines[i + 1:]
    comments = lines[:i]
    while body and (not body[-1] or body[-1].startswith(b"#")):
        if body[-1]:
            comments.append(body[-1])             # the trailer
        body.pop()
    return comments, header, body


def _loadtxt(lines: list[bytes], usecols: list[int], n_cols: int) -> np.ndarray:
    """float64 (len(lines), len(usecols)); rows with a wrong field count are dropped."""
    if not lines:
        return np.zeros((0, len(usecols)))
    try:
        return np.loadtxt(lines, delimiter=",", dtype=float, usecols=usecols, ndmin=2)
    except ValueError:                            # a damaged row somewhere: filter, retry
        good = [ln for ln in lines if ln.count(b",") == n_cols - 1 and not ln.startswith(b"#")]
        if not good:
            return np.zeros((0, len(usecols)))
        try:
            return np.loadtxt(good, delimiter=",", dtype=float, usecols=usecols, ndmin=2)
        except ValueError:                        # a field that is no number: NaN there
            return np.array([[_float(ln.split(b",")[c]) for c in usecols] for ln in good]).reshape(-1, len(usecols))


def _float(b: bytes) -> float:
    try:
        return float(b)
    except ValueError:
        return math.nan


def _bucket(a: np.ndarray, b: int, how: str) -> np.ndarray:
    """Reduce a (n,) array in buckets of b rows: last / max (NaN-aware)."""
    n = a.size
    m = math.ceil(n / b)
    pad = np.full(m * b, np.nan)
    pad[:n] = a
    pad = pad.reshape(m, b)
    if how == "max":
        with np.errstate(all="ignore"):
            out = np.where(np.all(np.isnan(pad), axis=1), np.nan,
                           np.nanmax(np.where(np.isnan(pad), -np.inf, pad), axis=1))
        return out
    last = np.minimum(np.arange(1, m + 1) * b, n) - 1
    return a[last]


def load_track(path, max_points: int = DEFAULT_MAX_POINTS) -> Track:
    """A `Track` (fleet "file", id 0) with at most max_points decimated rows; x = t - (t of
    the first row).

    Reads every row only for the columns reduced by max (lateness, compute time, skipped,
    clipped); the other columns only on each bucket's last row. A regular file (every row
    with the header's field count: what the loop writes) is scanned with numpy on its bytes;
    anything else goes line by line, dropping the damaged rows."""
    path = Path(path)
    data = read_regular(path, MAX_FILE_BYTES)
    from tools.recording_read import MAGIC
    if data.startswith(MAGIC):
        return _load_mcap(path, max_points)
    lay = _layout(data)
    fast = None
    if lay is not None:
        comments, header, b0, b1 = lay
        if "t_start_s" not in header:
            raise TelemetryError(f"{path}: not a loop telemetry file (no column t_start_s)")
        fast = _scan_rows(data, b0, b1, header)
    if fast is not None:
        allrows, lines = fast
    else:
        comments, header, body = _read_lines(data, path)
        if "t_start_s" not in header:
            raise TelemetryError(f"{path}: not a loop telemetry file (no column t_start_s)")
        nh = len(header)
        body = [ln for ln in body if ln.count(b",") == nh - 1 and not ln.startswith(b"#")]
        every = [c for c in _EXTRA + ("lateness_s",) if c in header]
        full = _loadtxt(body, [header.index(c) for c in every], nh)
        allrows = {c: full[:, j] for j, c in enumerate(every)}
        lines = body
    nh = len(header)
    n = len(lines)
    b = max(1, math.ceil(n / max(1, int(max_points))))
    nan = np.full(n, np.nan)
    m = math.ceil(n / b) if n else 0
    picked = [lines[i] for i in (np.minimum(np.arange(1, m + 1) * b, n) - 1)] if m else []
    plain = [c for c in _PLAIN.values() if c in header]
    sub = _loadtxt(picked, [header.index(c) for c in plain], nh)
    subcols = {c: sub[:, j] for j, c in enumerate(plain)}
    out: dict[str, np.ndarray] = {}
    for sc, src in _PLAIN.items():
        out[sc] = subcols.get(src, np.full(m, np.nan))
    get = lambda c: allrows.get(c, nan)                            # noqa: E731
    out["lateness_max_s"] = _bucket(get("lateness_s"), b, "max") if n else nan
    out["compute_max_s"] = _bucket(get("compute_s"), b, "max") if n else nan
    out["clipped"] = _bucket(get("clipped"), b, "max") if n else nan
    over = np.cumsum(np.nan_to_num(get("skipped")) > 0).astype(float)
    out["overruns"] = _bucket(over, b, "last") if n else nan
    t_first = float(_loadtxt([lines[0]], [header.index("t_start_s")], nh)[0, 0]) if n else 0.0
    return _to_track(_metadata(comments), out, n, b, t_first)


def _load_mcap(path: Path, max_points: int) -> Track:
    """load_track of an MCAP recording (`--record`): its first robot's tick channel, the
    same reduction; a cut recording (`tools.recording_read`) says so in the status."""
    from tools.recording_read import RecordingReadError, read_tick_columns
    names = list(dict.fromkeys(list(_PLAIN.values()) + list(_EXTRA)))
    meta: dict = {}
    try:
        cols, report = read_tick_columns(path, names, metadata=meta, strict=False)
    except RecordingReadError as exc:
        raise TelemetryError(str(exc)) from None
    n = len(cols["t_start_s"])
    b = max(1, math.ceil(n / max(1, int(max_points))))
    out = {sc: _bucket(cols[src], b, "last") if n else cols[src] for sc, src in _PLAIN.items()}
    for key, src, how in (("lateness_max_s", "lateness_s", "max"), ("compute_max_s", "compute_s", "max"),
                          ("clipped", "clipped", "max")):
        out[key] = _bucket(cols[src], b, how) if n else cols[src]
    over = np.cumsum(np.nan_to_num(cols["skipped"]) > 0).astype(float)
    out["overruns"] = _bucket(over, b, "last") if n else over
    robot = next((k for k in meta if k.count("/") == 2 and k.startswith("bfly/")), None)
    tr = _to_track({"header": meta.get(robot, {}), "trailer": meta.get(f"{robot}/trailer", {})}, out,
                   n, b, float(cols["t_start_s"][0]) if n else 0.0)
    if report.cut:
        tr.status["recording_cut"] = report.cut
    return tr


def read_regular(path: Path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most max_bytes (TelemetryError otherwise). Opened
    without blocking, so a FIFO is refused at once instead of waiting for a writer, and a
    device (/dev/zero) is refused instead of read until memory runs out."""
    import os
    import stat
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise TelemetryError(f"cannot read telemetry file {path}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        kind = "regular" if stat.S_ISREG(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) \
            else "a directory" if stat.S_ISDIR(st.st_mode) else "a device or socket"
        data = b""
        if kind == "regular" and st.st_size <= max_bytes:
            os.set_blocking(fd, True)
            with os.fdopen(fd, "rb", closefd=False) as fh:
                data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise TelemetryError(f"cannot read telemetry file {path}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if kind != "regular":
        raise TelemetryError(f"telemetry file {path}: is {kind}, not a regular file")
    if st.st_size > max_bytes:
        raise TelemetryError(f"telemetry file {path}: {st.st_size / 2**20:.0f} MiB, more than "
                             f"the {max_bytes / 2**20:.0f} MiB bfly monitor --file reads")
    if len(data) > max_bytes:
        raise TelemetryError(f"telemetry file {path}: grew past {max_bytes / 2**20:.0f} MiB while read")
    return data


class _Lines:
    """Lines of a byte buffer by index, sliced on demand (the fast path keeps no list)."""

    def __init__(self, data: bytes, starts: np.ndarray, ends: np.ndarray) -> None:
        self.data, self.starts, self.ends = data, starts, ends

    def __len__(self) -> int:
        return int(self.starts.size)

    def __getitem__(self, i) -> bytes:
        return self.data[int(self.starts[i]):int(self.ends[i])]


def _layout(data: bytes):
    """(comments, header, body start, body end) of a regular file: comment lines first,
    the header, the rows, comment lines (the trailer) last; a cut last line is left out.
    None when there is no header (a comment line between rows: see `_scan_rows`)."""
    pos, comments = 0, []
    while data.startswith(b"#", pos):
        e = data.find(b"\n", pos)
        if e < 0:
            return None
        comments.append(data[pos:e])
        pos = e + 1
    e = data.find(b"\n", pos)
    if e < 0:
        return None
    header = data[pos:e].decode("ascii", "replace").split(",")
    b0 = e + 1
    end = len(data) if data.endswith(b"\n") else data.rfind(b"\n") + 1
    tail = []
    while end > b0:
        k = data.rfind(b"\n", b0 - 1, end - 1) + 1           # start of the last line
        if not data.startswith(b"#", k):
            break
        tail.insert(0, data[k:end - 1])
        end = k
    return comments + tail, header, b0, max(b0, end)


def _scan_rows(data: bytes, b0: int, b1: int, header: list[str]):
    """({lateness_s, compute_s, skipped, clipped: (n,) float}, _Lines) for the rows in
    data[b0:b1], or None if any row's field count differs from the header's.

    Finds every comma and newline with numpy; the two float columns are gathered into a
    small "lateness,compute,..." text for numpy's C parser; skipped and clipped (integers)
    are read as 'is the field other than "0"'."""
    need = ("lateness_s", "compute_s", "skipped", "clipped")
    if b1 <= b0 or any(c not in header for c in need):
        return None
    idx = [header.index(c) for c in need]
    if idx[1] != idx[0] + 1 or min(idx) == 0:
        return None
    buf = np.frombuffer(data, dtype=np.uint8)[b0:b1]
    nh = len(header)
    is_sep = buf == 44
    is_sep |= buf == 10
    seps = np.flatnonzero(is_sep)                  # every comma and newline, in order
    if seps.size == 0 or seps.size % nh:
        return None
    seps = seps.reshape(-1, nh)                    # a regular row: nh - 1 commas, a newline
    if np.any(buf[seps[:, -1]] != 10) or np.any(buf[seps[:, :-1]] != 44):
        return None
    n = seps.shape[0]
    commas, ends = seps[:, :-1], seps[:, -1]
    starts = np.empty(n, dtype=np.int64)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    if np.any(buf[starts] == ord("#")):
        return None                                 # a comment line between the rows
    field = lambda j: (commas[:, j - 1] + 1, commas[:, j] if j < nh - 1 else ends)  # noqa: E731
    fb, _ = field(idx[0])
    _, fe = field(idx[1])
    pair = np.fromstring(_gather(buf, fb, fe), dtype=float, sep=",")
    if pair.size != 2 * n:
        return None
    pair = pair.reshape(n, 2)
    out = {"lateness_s": pair[:, 0], "compute_s": pair[:, 1]}
    for name, j in (("skipped", idx[2]), ("clipped", idx[3])):
        fb, fe = field(j)
        out[name] = (~((fe - fb == 1) & (buf[fb] == ord("0")))).astype(float)
    return out, _Lines(data, starts + b0, ends + b0)


def _gather(buf: np.ndarray, begin: np.ndarray, end: np.ndarray) -> bytes:
    """The byte ranges [begin, end) of buf joined by commas, as one bytes."""
    lens = end - begin + 1
    offs = np.cumsum(lens) - lens
    total = int(lens.sum())
    src = np.arange(total, dtype=np.int64) - np.repeat(offs - begin, lens)
    out = buf[np.minimum(src, buf.size - 1)].copy()
    out[offs + lens - 1] = 44                 # one comma-separated list for np.fromstring
    return out[:-1].tobytes()


def _metadata(comments: list[bytes]) -> dict:
    """{"header": first comment's JSON, "trailer": the trailer's JSON or {}}."""
    import json
    head, trailer = {}, {}
    for i, c in enumerate(comments):
        try:
            obj = json.loads(c[1:].decode("ascii", "replace"))
        except (ValueError, RecursionError):
            continue
        if isinstance(obj, dict) and "trailer" in obj:
            trailer = obj["trailer"] if isinstance(obj["trailer"], dict) else \
                {"stop_reason": f"unreadable trailer: {str(obj['trailer'])[:200]}"}
        elif i == 0 and isinstance(obj, dict):
            head = obj
    return {"header": head, "trailer": trailer}


def _state_name(v: float) -> str:
    """The lifecycle state's name of a telemetry value (any number: 'state 7?')."""
    if not math.isfinite(v):
        return "unknown"
    try:
        return LifecycleState(int(v)).name if v == int(v) else f"state {v:g}?"
    except (ValueError, OverflowError):
        return f"state {v:g}?"


def _number(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) \
        and math.isfinite(v) else None


def _to_track(meta: dict, out: dict, n: int, b: int, t_first: float) -> Track:
    tr = Track("file", 0)
    m = len(out["t"]) if n else 0
    if m:
        t0 = t_first
        table = np.column_stack([out[c] for c in STREAM_COLUMNS])
        xs = np.round(out["t"] - t0, 6)
        for i in range(m):
            row = [None if not math.isfinite(v) else v for v in table[i].tolist()]
            tr.rows.append([0, float(xs[i])] + row)
    head, trailer = meta.get("header"), meta.get("trailer")
    head = head if isinstance(head, dict) else {}
    trailer = trailer if isinstance(trailer, dict) or not trailer else \
        {"stop_reason": f"unreadable trailer: {str(trailer)[:200]}"}
    trailer = trailer or {}
    lcfg = head.get("loop_config")
    lcfg = lcfg if isinstance(lcfg, dict) else {}
    state = "STOPPED" if trailer else (_state_name(out["state"][-1]) if m else "unknown")
    reason = trailer.get("stop_reason") if trailer else "no trailer: the run did not end cleanly (killed?)"
    code = trailer.get("exit_code")
    tr.status = {"state": state, "stop_reason": str(reason)[:500] if reason is not None else None,
                 "exit_code": code if isinstance(code, int) and not isinstance(code, bool) else None,
                 "torque_limit_nm": _number(lcfg.get("torque_limit_nm")),
                 "rate_hz": _number(lcfg.get("rate_hz")), "rows": n, "rows_per_point": b, "final": True}
    tr.gone_reason = "recorded run: " + str(tr.status["stop_reason"])
    tr.final = True
    return tr


def write_synthetic(path, minutes: float = 10.0, rate_hz: float = 500.0) -> int:
    """A telemetry file in the loop's layout (controller fields included), a smooth fake
    motion; returns the row count. For the `--file` benchmark only."""
    from firmware_py.controller import FIELDS
    from firmware_py.loop import LoopConfig, open_loop_telemetry
    from firmware_py.loop_telemetry import BASE_COLUMNS

    class _Fields:
        telemetry_fields = FIELDS

    n = int(round(minutes * 60 * rate_hz))
    w = open_loop_telemetry(path, _Fields(), LoopConfig(rate_hz=rate_hz), flush_every_rows=5000)
    nf = len(FIELDS)
    no_drive = (math.nan,) * (len(BASE_COLUMNS) - 19)          # drv_*: not reported
    with w:
        for k in range(n):
            t = 100.0 + k / rate_hz
            s = math.sin(0.7 * t)
            w.write((k, 2, t, t + 2e-5, 2e-5, 3e-5, 0, t, s, 1.0, 8, t, 0.1, 0.01, 0.02, 1.0,
                     0.02 * s, 0.02 * s, 0) + no_drive + (0.01 * s,) * nf)
    return n
