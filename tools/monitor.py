"""What `bfly monitor` knows: the robots it has heard of, their recent samples and status.

    Zenoh callbacks (MonitorNode) or a recorded file (tools.monitor_file)
        -> MonitorState.on_message / on_liveliness / add_track
        -> MonitorState.snapshot(since) -> JSON-able dict for the page (tools.monitor_web)

Each robot is a `Track` keyed by (fleet, robot id). Its samples are rows of
`firmware_py.stream.STREAM_COLUMNS`, each stored with a sequence number (the page asks for
what is newer than the last one it has) and an x value: the sample's time on the monitor's
clock, in s since the monitor started (the robot's loop time plus the offset measured at
its first message of that boot, so robots on different clocks share one time axis). A
track keeps the last `keep_s` seconds of samples.

A robot is *live* while its samples arrive; *no data* when none came for `stale_s` (the
page then shows "no data", never the last values as if they were current); *gone* when
its liveliness token went away (process ended or died: at once) or when it said goodbye
(its last message is final: state STOPPED and the stop reason in words). A robot that
comes back (a new boot id) continues the same track after a break in its lines.

Malformed messages are dropped and counted by reason (`rejected`): bad_json, bad_key,
bad_shape, wrong_fleet.
"""
from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from firmware_py.stream import STREAM_COLUMNS, key_telemetry, key_telemetry_alive

DEFAULT_KEEP_S = 600.0
DEFAULT_STALE_S = 1.0
_NCOL = len(STREAM_COLUMNS)
_I_T = STREAM_COLUMNS.index("t")


def parse_key(key: str, leaf: str) -> tuple[str, int] | None:
    """(fleet, robot id) of ``bfly/<fleet>/<id>/<leaf>``, or None."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != "bfly" or parts[3] != leaf:
        return None
    if not parts[2].isascii() or not parts[2].isdigit() or not parts[1]:
        return None
    return parts[1], int(parts[2])


@dataclass
class Track:
    """One robot: recent rows [seq, x, *STREAM_COLUMNS], status and liveness."""

    fleet: str
    robot_id: int
    rows: deque = field(default_factory=deque)
    status: dict = field(default_factory=dict)
    alive: bool | None = None          # liveliness token: True / False / None (never seen)
    final: bool = False                # said goodbye (a clean stop)
    boot: int | None = None
    offset: float | None = None        # monitor time - robot loop time, s
    last_rx: float = -math.inf         # monitor clock at the last message with samples
    last_t: float | None = None        # robot time of its newest sample
    messages: int = 0
    restarts: int = 0
    gone_at: float | None = None
    gone_reason: str | None = None

    @property
    def key(self) -> str:
        return f"{self.fleet}/{self.robot_id}"


class MonitorState:
    """Thread-safe store of all tracks (Zenoh callbacks write, the web server reads).

    keep_s: seconds of samples kept per robot. stale_s: no sample for this long -> "no
    data". clock: the monitor's monotonic clock (injectable for tests). fleet: only this
    fleet (None: all). mode: "live" or "file" (shown on the page).
    """

    def __init__(self, keep_s: float = DEFAULT_KEEP_S, stale_s: float = DEFAULT_STALE_S,
                 clock=time.monotonic, fleet: str | None = None, mode: str = "live",
                 source: str = "") -> None:
        self.keep_s, self.stale_s = float(keep_s), float(stale_s)
        self.clock = clock
        self.t0 = clock()
        self.fleet = fleet
        self.mode, self.source = mode, source
        self.tracks: dict[tuple[str, int], Track] = {}
        self.rejected: dict[str, int] = {}
        self.received = 0
        self._seq = 0
        self._lock = threading.Lock()

    # -- input ---------------------------------------------------------------------------
    def _reject(self, why: str) -> bool:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        return False

    def _track(self, fleet: str, rid: int) -> Track:
        tr = self.tracks.get((fleet, rid))
        if tr is None:
            tr = self.tracks[(fleet, rid)] = Track(fleet, rid)
        return tr

    def on_message(self, key: str, payload: bytes, rx: float | None = None) -> bool:
        """One stream message (see `firmware_py.stream`); False if it was rejected."""
        rx = self.clock() if rx is None else rx
        with self._lock:
            self.received += 1
            fk = parse_key(key, "telemetry")
            if fk is None:
                return self._reject("bad_key")
            if self.fleet is not None and fk[0] != self.fleet:
                return self._reject("wrong_fleet")
            try:
                msg = json.loads(payload)
                rows, status = msg["rows"], msg["status"]
                cols = msg["cols"]
                ok = (isinstance(rows, list) and isinstance(status, dict)
                      and list(cols) == list(STREAM_COLUMNS) and msg.get("id") == fk[1]
                      and all(isinstance(r, list) and len(r) == _NCOL for r in rows))
            except (ValueError, KeyError, TypeError):
                return self._reject("bad_json")
            if not ok:
                return self._reject("bad_shape")
            self._ingest(self._track(*fk), msg.get("boot"), rows, status, rx)
            return True

    def _ingest(self, tr: Track, boot, rows: list, status: dict, rx: float) -> None:
        if boot != tr.boot:
            if tr.boot is not None:
                tr.restarts += 1
                self._break(tr)
            tr.boot, tr.offset, tr.final = boot, None, False
            tr.gone_at = tr.gone_reason = None
        tr.messages += 1
        tr.status = status
        for r in rows:
            t = r[_I_T]
            if not isinstance(t, (int, float)):
                continue
            if tr.offset is None or abs(t + tr.offset - rx) > 2.0 + 2 * self.stale_s:
                if tr.offset is not None:
                    self._break(tr)           # the robot's clock jumped: re-anchor
                tr.offset = rx - float(rows[-1][_I_T] or t)
            self._seq += 1
            tr.rows.append([self._seq, round(t + tr.offset - self.t0, 6)] + r)
            tr.last_t = t
        if rows:
            tr.last_rx = rx
        if status.get("final"):
            tr.final = True
            why = "stopped: " + str(status.get("stop_reason") or "stream closed")
            self._set_gone(tr, rx, why)
            tr.gone_reason = why              # even if the token vanished first
            self._break(tr)                   # (then these rows came after its break)
        self._trim(tr, rx)

    def _break(self, tr: Track) -> None:
        """A null row after a track's last sample: its lines end there."""
        if tr.rows and tr.rows[-1][2] is not None:
            self._seq += 1
            tr.rows.append([self._seq, tr.rows[-1][1] + 1e-3] + [None] * _NCOL)

    def _trim(self, tr: Track, now: float) -> None:
        x_min = now - self.t0 - self.keep_s
        while tr.rows and tr.rows[0][1] < x_min:
            tr.rows.popleft()

    def _set_gone(self, tr: Track, now: float, reason: str) -> None:
        if tr.gone_at is None:
            tr.gone_at = now
            tr.gone_reason = reason
            self._break(tr)

    def on_liveliness(self, key: str, alive: bool, rx: float | None = None) -> None:
        """A stream's token appeared (alive) or vanished."""
        rx = self.clock() if rx is None else rx
        fk = parse_key(key, "telemetry_alive")
        if fk is None or (self.fleet is not None and fk[0] != self.fleet):
            return
        with self._lock:
            tr = self._track(*fk)
            tr.alive = bool(alive)
            if not alive and not tr.final:
                self._set_gone(tr, rx, "gone: its stream vanished without a goodbye "
                                       "(process killed, crashed or cut off)")

    def add_track(self, tr: Track) -> None:
        """A finished track (a recorded file): rows already carry x."""
        with self._lock:
            for r in tr.rows:
                self._seq += 1
                r[0] = self._seq
            self.tracks[(tr.fleet, tr.robot_id)] = tr

    # -- output --------------------------------------------------------------------------
    def _condition(self, tr: Track, now: float) -> str:
        if self.mode == "file":
            return "recorded"
        if tr.gone_at is not None:
            return "gone"
        if now - tr.last_rx > self.stale_s:
            return "no data"
        return "live"

    def snapshot(self, since: int = 0) -> dict:
        """Everything newer than sequence number `since`, per robot, plus each robot's
        condition (live / no data / gone / recorded), status and age; JSON-able (no NaN)."""
        now = self.clock()
        with self._lock:
            robots = []
            for (fleet, rid), tr in sorted(self.tracks.items()):
                new = [r for r in tr.rows if r[0] > since] if since else list(tr.rows)
                cond = self._condition(tr, now)
                robots.append({
                    "fleet": fleet, "id": rid, "key": tr.key, "condition": cond,
                    "alive": tr.alive, "status": tr.status, "gone_reason": tr.gone_reason,
                    "age_s": None if tr.last_rx == -math.inf else round(now - tr.last_rx, 3),
                    "messages": tr.messages, "restarts": tr.restarts, "rows": new})
            return {"mode": self.mode, "source": self.source, "seq": self._seq,
                    "now_x": round(now - self.t0, 3), "keep_s": self.keep_s,
                    "stale_s": self.stale_s, "cols": ["seq", "x", *STREAM_COLUMNS],
                    "received": self.received, "rejected": dict(self.rejected),
                    "robots": robots}


class MonitorNode:
    """The monitor's Zenoh session: listens on `listen` (default the stream's default
    monitor endpoint), connects to `connect`, subscribes to every robot's telemetry and
    token (of `fleet`, or all fleets). Multicast and gossip scouting off. A context
    manager; `close` is idempotent."""

    def __init__(self, state: MonitorState, listen: str | None, connect=(),
                 allow_non_loopback: bool = False) -> None:
        from firmware_py.stream import StreamConfig
        # reuse the stream's endpoint checks and Zenoh settings (loopback unless allowed)
        self.cfg = StreamConfig(connect_endpoints=tuple(connect), listen_endpoint=listen,
                                allow_non_loopback=allow_non_loopback)
        self.state = state
        self._session = None
        self._subs: list = []

    def open(self) -> "MonitorNode":
        from firmware_py.fleet_zenoh import _zenoh
        from firmware_py.stream import zenoh_stream_config
        zenoh = _zenoh()
        c = zenoh_stream_config(self.cfg)
        c.insert_json5("listen/exit_on_failure", "true")
        self._session = s = zenoh.open(c)
        f = self.state.fleet or "*"
        st = self.state
        self._subs = [
            s.liveliness().declare_subscriber(
                key_telemetry_alive(f, "*"),
                lambda smp: st.on_liveliness(str(smp.key_expr), smp.kind == zenoh.SampleKind.PUT),
                history=True),
            s.declare_subscriber(key_telemetry(f, "*"), self._on_sample)]
        return self

    def _on_sample(self, smp) -> None:
        try:
            data = smp.payload.to_bytes()
        except Exception:
            with self.state._lock:
                self.state._reject("bad_payload")
            return
        self.state.on_message(str(smp.key_expr), data)

    def close(self) -> None:
        s, self._session = self._session, None
        if s is None:
            return
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs = []
        s.close()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
