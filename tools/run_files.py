"""Recorded runs from files: bfly telemetry and the lab controller's log, as `Segment`s.

`read_runs(path)` recognizes the format (a bfly telemetry file begins with its JSON
metadata comment; anything else is read as a lab log) and returns a `RunFile`: the
segments and what was skipped. The lab log is the C++ controller's one line per tick,
    [log] t=<s>,torque=<N*m>,theta=<rad>,phi=<rad>,dtheta=<rad/s>,dphi=<rad/s>,x=<m>,y=<m>
after any prefix ("[log] ", "[inf] ", "[inf] [log] ", "[info] at 1.2s: "), often inside a
terminal transcript: escape codes are stripped, other lines (prompts, build output) are
ignored, a line that carries "torque=" but does not parse is counted as malformed and
skipped. Facts of that format the reader undoes: t starts again for each run (a new
segment); theta and phi may be reduced by a multiple of pi (the jumps are removed, so
vartheta is continuous); the camera's x, y (image axes, y down, relative to the pivot)
repeat between camera frames (a repeated value is no new sample) and are 0, 0 when no
ball is seen. x, y go to the plane's axes as x, -y.

`write_telemetry(segments, path)` writes bfly telemetry (the loop's columns plus a
`segment` column; `read_runs` splits on it), `write_lab_log(segments, path)` the lab's
format (for fixtures and for a lab's own tools). A file with nothing readable is a
`RunFileError` (a ConfigError: one line, exit 2).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gains.config_validation import ConfigError
from gains.identify.runs import Segment

__all__ = ["RunFile", "RunFileError", "read_runs", "read_all", "write_telemetry",
           "write_lab_log", "LAB_FIELDS"]

LAB_FIELDS = ("t", "torque", "theta", "phi", "dtheta", "dphi", "x", "y")
_NUM = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?nan|[-+]?inf)"
_LAB_RE_M = re.compile(",".join(f"{k}={_NUM}" for k in LAB_FIELDS) + r"[ \t\r]*$", re.M)
_ESC_RE = re.compile(r"\x1b(?:\[[0-?]*[ -/]*[@-~]|\][^\x07\x1b]*(?:\x07|\x1b\\)?|[@-Z\\-_])")
_TELEMETRY_MAGIC = '# {"format":"bfly-telemetry"'
_MCAP_MAGIC = "\ufffdMCAP0"          # b"\x89MCAP0" read as ASCII with errors replaced
#: a camera value older than this many camera periods is "no ball" in a written lab log
_LOST_PERIODS = 3.0


class RunFileError(ConfigError):
    """A run file that cannot be read (missing, or nothing readable in it); names it."""


@dataclass
class RunFile:
    """What one file held: its segments and the lines read, ignored and malformed."""

    path: str
    kind: str
    segments: list[Segment]
    lines: int = 0
    data_lines: int = 0
    malformed_lines: int = 0
    ignored_lines: int = 0
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        return {"path": self.path, "kind": self.kind, "segments": len(self.segments),
                "lines": self.lines, "data_lines": self.data_lines,
                "malformed_lines": self.malformed_lines, "ignored_lines": self.ignored_lines,
                "ticks": [s.n_ticks for s in self.segments],
                "camera_samples": [len(s.cam_t_s) for s in self.segments],
                "notes": self.notes}


def read_runs(path) -> RunFile:
    """The segments of a bfly telemetry file or a lab log (recognized by content)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(64).decode("ascii", "replace")
    except OSError as exc:
        raise RunFileError(f"cannot read run file {p}: {exc.strerror or exc}") from None
    if head.startswith(_TELEMETRY_MAGIC):
        return _read_bfly(p)
    if head.startswith(_MCAP_MAGIC):
        return _read_mcap(p)
    return _read_lab(p)


def _read_mcap(p: Path) -> RunFile:
    """An MCAP recording (`--record`): its first robot's tick channel, read as the bfly
    telemetry it holds (`tools.recording_convert.mcap_to_csv`); a cut file says so in notes."""
    import tempfile
    from tools.recording_convert import mcap_to_csv
    from tools.recording_read import RecordingReadError
    with tempfile.TemporaryDirectory(prefix="bfly-mcap-") as d:
        try:
            rep = mcap_to_csv(p, Path(d) / "tick.csv")
        except RecordingReadError as exc:
            raise RunFileError(str(exc)) from None
        rf = _read_bfly(Path(d) / "tick.csv")
    rf.path, rf.kind = str(p), "mcap"
    for seg in rf.segments:
        seg.source = str(p)
    rf.notes.append(f"MCAP channel {rep['topic']}")
    if rep["cut"]:
        rf.notes.append(rep["cut"])
    return rf


def read_all(paths) -> list[Segment]:
    """All segments of several files, in order."""
    out: list[Segment] = []
    for p in paths:
        out.extend(read_runs(p).segments)
    return out


# ------------------------------------------------------------------------ lab log
def _lab_rows(text: str):
    """(rows (k, 8) float array, lines, data lines, malformed, ignored). One pass of the
    compiled pattern over the whole text (C speed: ~10 minutes of a 1 kHz log in ~1 s);
    a line counts as data when it carries "torque=", as malformed when that line does
    not match or its first six values are not finite."""
    if "\x1b" in text:
        text = _ESC_RE.sub("", text)
    lines = text.splitlines()
    torque_lines = sum(1 for line in lines if "torque=" in line)
    ignored = sum(1 for line in lines if line.strip()) - torque_lines
    found = _LAB_RE_M.findall(text)
    a = np.array(found, dtype=float).reshape(-1, len(LAB_FIELDS))
    ok = np.all(np.isfinite(a[:, :6]), axis=1)
    a = a[ok]
    bad = torque_lines - len(a)
    return a, len(lines), len(a), bad, ignored


def _read_lab(p: Path) -> RunFile:
    try:
        text = p.read_bytes().decode("utf-8", "replace")
    except OSError as exc:
        raise RunFileError(f"cannot read run file {p}: {exc.strerror or exc}") from None
    rows, n_lines, n_data, bad, ignored = _lab_rows(text)
    if not len(rows):
        raise RunFileError(f"{p}: nothing readable: neither bfly telemetry nor a lab log "
                           f"(no 't=..,torque=..,theta=..,phi=..,dtheta=..,dphi=..,x=..,y=..' "
                           f"line among {n_lines} lines, {bad} malformed)")
    a = rows
    cuts = np.flatnonzero(np.diff(a[:, 0]) < 0) + 1
    rf = RunFile(str(p), "lab", [], n_lines, n_data, bad, ignored)
    for i, part in enumerate(np.split(a, cuts)):
        if len(part) < 2:
            rf.notes.append(f"run {i}: a single line, skipped")
            continue
        rf.segments.append(_lab_segment(part, str(p), len(rf.segments), rf.notes))
    if not rf.segments:
        raise RunFileError(f"{p}: no run with more than one line")
    return rf


def _unreduce(t, theta, dtheta) -> np.ndarray:
    """The multiple of pi subtracted at each tick (a reduced log), as an array to add back."""
    d = np.diff(theta)
    expect = 0.5 * (dtheta[1:] + dtheta[:-1]) * np.diff(t)
    k = np.round((d - expect) / math.pi)
    k[np.abs(d - expect) < 0.5 * math.pi] = 0.0
    return np.concatenate([[0.0], -np.cumsum(k) * math.pi])


def _lab_segment(a: np.ndarray, src: str, index: int, notes: list) -> Segment:
    t, u, th, ph, dth, _, x, y = a.T
    shift = _unreduce(t, th, dth)
    if np.any(shift):
        notes.append(f"run {index}: theta/phi reduced by multiples of pi in the log, undone "
                     f"({int(np.count_nonzero(np.diff(shift)))} jumps)")
    th = th + shift
    seen = np.isfinite(x) & np.isfinite(y) & ~((x == 0.0) & (y == 0.0))
    new = seen.copy()
    new[1:] &= ~(seen[:-1] & (x[1:] == x[:-1]) & (y[1:] == y[:-1]))
    idx = np.flatnonzero(new)
    nan = np.full(len(idx), np.nan)
    meta = {"format": "lab-log", "ticks_with_ball": int(seen.sum()),
            "repeated_camera_values": int(seen.sum() - len(idx))}
    return Segment(src, index, "lab", t.copy(), u.copy(), th, dth.copy(), t[idx].copy(),
                   x[idx].copy(), -y[idx], nan, meta)


# ------------------------------------------------------------------------ bfly telemetry
_BFLY_COLS = ("t_start_s", "enc_t_s", "enc_angle_rad", "enc_velocity_rad_s", "ball_t_s",
              "ball_varphi_rad", "ball_x_m", "ball_y_m", "torque_cmd_nm")


def _read_bfly(p: Path) -> RunFile:
    from firmware_py.telemetry import TelemetryError, read_columns
    try:
        cols = read_columns(p, _BFLY_COLS + _RECORDED)     # a controller run's estimates too
    except TelemetryError:
        try:
            cols = read_columns(p, _BFLY_COLS)
        except TelemetryError as exc:
            raise RunFileError(str(exc)) from None
    try:
        cols.update(read_columns(p, ("segment",)))
    except TelemetryError:
        pass
    n = len(cols["enc_t_s"])
    ok = np.isfinite(cols["enc_angle_rad"]) & np.isfinite(cols["enc_velocity_rad_s"])
    rf = RunFile(str(p), "bfly", [], n, int(ok.sum()), 0, n - int(ok.sum()))
    if not ok.any():
        raise RunFileError(f"{p}: bfly telemetry without one encoder reading ({n} rows)")
    c = {k: v[ok] for k, v in cols.items()}
    t = np.where(np.isfinite(c["enc_t_s"]), c["enc_t_s"], c["t_start_s"])
    seg_id = c.get("segment", np.zeros(len(t)))
    cuts = np.flatnonzero((np.diff(seg_id) != 0) | (np.diff(t) < 0)) + 1
    for part in np.split(np.arange(len(t)), cuts):
        if len(part) >= 2:
            rf.segments.append(_bfly_segment(c, t, part, str(p), len(rf.segments)))
    if not rf.segments:
        raise RunFileError(f"{p}: no run with more than one row")
    return rf


#: the run-time estimates a bfly telemetry segment keeps (meta "recorded"; `bfly replay`
#: compares its estimator replay with them)
_RECORDED = ("t_ref", "h", "theta", "nu", "ball_innovation")


def _bfly_segment(c: dict, t: np.ndarray, rows: np.ndarray, src: str, index: int) -> Segment:
    bt = c["ball_t_s"][rows]
    fin = np.isfinite(bt)
    new = fin.copy()
    new[1:] &= ~(fin[:-1] & (bt[1:] == bt[:-1]))
    idx = rows[new]
    return Segment(src, index, "bfly", t[rows], c["torque_cmd_nm"][rows],
                   c["enc_angle_rad"][rows], c["enc_velocity_rad_s"][rows], c["ball_t_s"][idx],
                   c["ball_x_m"][idx], c["ball_y_m"][idx], c["ball_varphi_rad"][idx],
                   {"format": "bfly-telemetry", "cam_arrival_t_s": t[idx],
                    "recorded": {k: c[k][rows] for k in _RECORDED if k in c}})


# ------------------------------------------------------------------------ writers
def _latest_camera(seg: Segment) -> np.ndarray:
    """For each tick the index of the newest camera sample at or before it (-1: none, or
    older than a few camera periods: no ball). A sample counts from the tick at which it
    arrived where the source knows it (bfly telemetry: meta cam_arrival_t_s), as the lab
    controller logs it, else from its exposure."""
    stamps = seg.meta.get("cam_arrival_t_s", seg.cam_t_s)
    if len(stamps) != len(seg.cam_t_s):
        stamps = seg.cam_t_s
    j = np.searchsorted(stamps, seg.t_s, side="right") - 1
    if len(seg.cam_t_s) >= 2:
        lost = _LOST_PERIODS / seg.camera_rate_hz()
        old = (j >= 0) & (seg.t_s - stamps[np.maximum(j, 0)] > lost)
        j[old] = -1
    return j


def write_telemetry(segments, path, metadata: dict | None = None) -> Path:
    """bfly telemetry of the segments (one file, a `segment` column numbering them)."""
    from firmware_py.lifecycle import LifecycleState
    from firmware_py.loop_telemetry import BASE_COLUMNS
    from firmware_py.telemetry import TelemetryWriter
    cols = tuple(n for n, _ in BASE_COLUMNS) + ("segment",)
    fmts = tuple(f for _, f in BASE_COLUMNS) + ("%d",)
    meta = {"command": "bfly log convert",
            "sources": sorted({s.source for s in segments}), **(metadata or {})}
    active, nan = int(LifecycleState.ACTIVE), math.nan
    no_drive = (nan,) * sum(n.startswith("drv_") for n, _ in BASE_COLUMNS)   # the log has none
    with TelemetryWriter(path, cols, fmts, meta, flush_every_rows=2000) as w:
        k = 0
        for si, seg in enumerate(segments):
            j = _latest_camera(seg)
            for i in range(seg.n_ticks):
                t = float(seg.t_s[i])
                if j[i] >= 0:
                    c = j[i]
                    ball = (seg.cam_t_s[c], seg.cam_varphi_rad[c], seg.cam_x_m[c],
                            seg.cam_y_m[c], 1.0)
                else:
                    ball = (nan, nan, nan, nan, nan)
                u = float(seg.torque_nm[i])
                w.write((k, active, t, t, 0.0, nan, 0, t, seg.vartheta_rad[i],
                         seg.dvartheta_rad_s[i], nan) + ball + (u, u, 0) + no_drive + (si,))
                k += 1
    return Path(path)


def _ball_plane_angle(seg: Segment, c: int, vartheta: float) -> float:
    if math.isfinite(seg.cam_x_m[c]) and math.isfinite(seg.cam_y_m[c]):
        return vartheta + math.atan2(seg.cam_x_m[c], seg.cam_y_m[c])
    return float(seg.cam_varphi_rad[c])


def write_lab_log(segments, out_path, prefix: str = "[inf] [log] ", reduce_pi: bool = False,
                  between=None, path=None) -> Path:
    """The segments as the lab controller logs them: one line per tick, C++'s default
    six significant digits, x, y in image axes (y down; 0, 0 without a ball; repeated
    between camera samples), t from 0 in each run. reduce_pi: theta and phi reduced by
    pi * floor(phi / pi), as some versions print them. between(i): optional text to put
    before tick line i (a transcript's noise), or None. A sample with an angle only (no
    x, y: `bfly sim`'s ball channel) is written as the point at radius r(varphi) of the
    centre path `path` (default: the shipped one)."""
    out = []
    for seg in segments:
        j = _latest_camera(seg)
        t0 = float(seg.t_s[0])
        phi_prev, t_prev = math.nan, math.nan
        for i in range(seg.n_ticks):
            th = float(seg.vartheta_rad[i])
            x = y = 0.0
            ph = phi_prev if math.isfinite(phi_prev) else th
            if j[i] >= 0:
                c = j[i]
                ph = _ball_plane_angle(seg, c, float(np.interp(seg.cam_t_s[c], seg.t_s,
                                                               seg.vartheta_rad)))
                if math.isfinite(seg.cam_x_m[c]) and math.isfinite(seg.cam_y_m[c]):
                    x, y = float(seg.cam_x_m[c]), -float(seg.cam_y_m[c])
                elif math.isfinite(ph):       # an angle only: the ball on the centre path
                    if path is None:
                        from gains.models.butterfly import ButterflyParams
                        path = ButterflyParams().centre_path()
                    a = ph - float(np.interp(seg.cam_t_s[c], seg.t_s, seg.vartheta_rad))
                    r = float(path.r(ph))
                    x, y = r * math.sin(a), -r * math.cos(a)
            t = float(seg.t_s[i]) - t0
            dph = (ph - phi_prev) / (t - t_prev) if math.isfinite(phi_prev) and t > t_prev else 0.0
            phi_prev, t_prev = ph, t
            if reduce_pi:
                n = math.floor(ph / math.pi)
                th, ph = th - n * math.pi, ph - n * math.pi
            if between is not None:
                extra = between(len(out))
                if extra:
                    out.append(extra)
            out.append(f"{prefix}t={t:g},torque={float(seg.torque_nm[i]):g},theta={th:g},"
                       f"phi={ph:g},dtheta={float(seg.dvartheta_rad_s[i]):g},dphi={dph:g},"
                       f"x={x:g},y={y:g}")
    from gains.files import atomic_write
    return atomic_write(out_path, "\n".join(out) + "\n")
