"""The fleet self-time exchange: the message, its validation, and the exchange logic.

Each robot i publishes its self-time tau_i (s; tau = t*(theta) + nu*T, about 1 s/s on
schedule) at `publish_rate_hz` (default 60 Hz) and keeps the self-times of the other active
robots, from which `reference.py` forms the reference time tau*.

This module is transport-agnostic and free of I/O: a transport (`fleet_zenoh.py` for Zenoh,
`fleet_emulated.py` for lock-step simulation) hands received bytes to
`FleetExchange.on_message` and liveliness changes to `FleetExchange.on_liveliness`, and
sends what `FleetExchange.publish` gives its `send` hook. It never reads the clock: every
call carries the caller's time `now` (monotonic s, the loop's `Clock`).

Wire format (version 1), little endian, 40 bytes + the fleet name (1..32 ASCII bytes)
(+ a 32-byte tag in an authenticated fleet):

====== ===== ======= ================================================================
offset size  type    field
====== ===== ======= ================================================================
0      3     bytes   magic ``b"BFT"`` (bfly time)
3      1     u8      version (1)
4      1     u8      robot id (0..255; the id order the ring scheme uses)
5      1     u8      status (`PeerStatus`)
6      1     u8      fleet name length L (1..32)
7      1     u8      flags: bit 0 = dtau_dt present, bit 1 = tag present; others 0
8      4     u32     sequence number (starts at 0, +1 per message of this boot)
12     4     u32     boot id (random per process start; tells restarts and id clashes)
16     8     f64     sender's clock at publication, s (its monotonic clock)
24     8     f64     tau, s
32     8     f64     dtau/dt reported by the sender (0.0 when the flag is clear)
40     L     ascii   fleet name, [A-Za-z0-9_-]
40+L   32    bytes   tag (flag bit 1 only): HMAC-SHA256 of bytes 0..40+L under the fleet key
====== ===== ======= ================================================================

The length must be exactly 40 + L (+ 32 with a tag). Authentication
(`firmware_py.fleet_auth`): a robot given the fleet key tags what it sends and refuses any
message without a valid tag, before it touches any per-robot state - a process without
the key can neither forge nor alter a message, only re-send captured ones, which the
stream checks refuse as replays. Without a key (the default) the fleet trusts every
process that can reach its sessions - on one host, every local process: the checks below
only limit what a faulty or hostile peer can do to a reference time. Validation, in
order, each failure dropped and counted by reason:

1. schema (`decode`): length, magic, version, flags, status, fleet-name charset, finite
   and in-range numbers (|tau| <= 1e9 s, |sender time| <= 1e12 s, 0 <= dtau_dt <= 100);
   with a key: the tag (`unauthenticated` without one, `bad_mac` if it does not verify);
2. flood (`on_message`, before decoding): token buckets per claimed robot id (rate
   `flood_factor * publish_rate_hz`) and for the whole fleet, so a 10 kHz flood costs one
   bucket update per message;
3. fleet name and transport key (the id in the key expression must match the payload);
4. own id: an echo of our own messages (same boot id) is ignored; another boot id claiming
   our id is a conflict (`self_id_conflict`);
5. stream consistency, against that robot's stream: sequence numbers must increase
   (a sequence number received before, older than the last `max_seq_gap`, or a late one
   (reordered: sent before the newest) = `replay`; one below the newest, never received
   and sent after it = `same_boot_id`: a second sender using this boot id, e.g. copied
   from the messages; forward jumps > `max_seq_gap` =
   `seq_jump`); with a key, a message of another boot id whose sender time is not later
   than the stream's (a replay of an earlier boot: a restarted robot on the same host
   reads the same monotonic clock, later) is `stale_boot` while the stream is live; the sender's
   clock must advance like ours (`sender_clock`): the stream keeps the *offset floor*, the
   least (receive time - sender time) seen, i.e. the sender's clock mapped onto ours through
   its fastest delivery (it follows a slow sender clock up at `clock_drift_max` s/s). A
   message is refused when it arrives more than `jitter_tolerance_s` before the floor allows
   (the sender's clock jumped or runs ahead) or more than `peer_timeout_s` after it (stale, or
   the sender's clock lags). A message that was only delayed - a host stall, a burst after a
   busy receive thread - is accepted, and its age is counted from when it was sent (sender
   time + floor), so the delay does not turn into a tau error; tau must advance at `tau_rate_min..tau_rate_max`
   s/s of sender time (+- `tau_tolerance_s`: `implausible_rate`), both since the previous
   message and over the stream's history (up to `rate_window_s`), while the robot is on
   its orbit (a contributing status). A single outlier is dropped and the stream goes on;
   two consecutive messages that agree with each other but not with the stream are a
   deliberate jump of tau (a re-chosen period count): the stream restarts from them
   (`rebases`);
6. untrusted ids: two boot ids interleaving under one id (two robots configured with the
   same id), or `same_boot_limit` `same_boot_id` messages within `duplicate_window_s` (two
   senders with one boot id) flag `duplicate_id`; `inconsistency_limit` stream-consistency rejections within
   `duplicate_window_s` (`inconsistent_stream`; replays do not count: a reordered or
   repeated message is harmless once dropped), flag the id untrusted for
   `duplicate_hold_s`: its messages are dropped (`untrusted`) and it is not active.

A peer is *active* (counts in the reference) while its liveliness token is alive, its id is
trusted, its last accepted message is at most `peer_timeout_s` old, its status is
contributing, and its stream is *verified*: its tau has advanced at a plausible rate over
at least `rate_baseline_s` (so a new, restarted or rebased stream counts after 0.25 s).

A robot that restarts (a new boot id while the old stream stops) is accepted at once (a
fresh stream; with a key, if its sender time is later than the old stream's). A stream silent for
`resync_after_s`, or whose liveliness token went away,
starts afresh too (no consistency check against its old messages). Without authentication
a peer that forges messages under another robot's id can at worst get that id dropped
(flagged untrusted) or have single messages ignored; it cannot move the id's tau
arbitrarily without passing the rate checks. (Measured, issue 16: reusing a robot's boot id
with a sequence number 590 ahead made the others take its real messages for replays; a
few messages with random boot ids took every robot off sync for ~2 s; with a key, all of
that is refused.) Liveliness tokens are not authenticated (Zenoh's): a process can still
declare a robot's token; with `require_liveliness` that cannot make a silent robot count,
since its messages must still verify.
"""
from __future__ import annotations

import enum
import math
import random
import re
import struct
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from firmware_py.fleet_auth import TAG_SIZE, tag, verify
from gains.config_validation import require_positive

# --------------------------------------------------------------------------- wire format
MAGIC = b"BFT"
VERSION = 1
FLAG_DTAU_DT = 0x01
FLAG_AUTH = 0x02
KNOWN_FLAGS = FLAG_DTAU_DT | FLAG_AUTH
HEADER = struct.Struct("<3sBBBBBIIddd")
HEADER_SIZE = HEADER.size                     # 40
FLEET_NAME_MAX = 32
MESSAGE_MAX = HEADER_SIZE + FLEET_NAME_MAX + TAG_SIZE    # 104 (with a tag)
ROBOT_ID_OFFSET = 4
ROBOT_ID_MAX = 255
U32_MAX = 0xFFFF_FFFF
TAU_ABS_MAX_S = 1e9
SENDER_TIME_ABS_MAX_S = 1e12
DTAU_DT_MAX = 100.0
FLEET_NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,32}")

assert HEADER_SIZE == 40


class PeerStatus(enum.IntEnum):
    """What a robot says about itself in each message."""

    ACTIVE = 1          # on its orbit, synchronizing to a reference
    SYNC_OFF = 2        # on its orbit, synchronization switched off
    ORBITAL_ONLY = 3    # on its orbit, no reference available (e.g. alone)
    STARTING = 4        # not on its orbit yet: tau not meaningful
    STOPPING = 5        # leaving: tau about to stop

    @property
    def contributing(self) -> bool:
        """True if this robot's tau counts in the others' reference (it is on its orbit)."""
        return self in CONTRIBUTING


CONTRIBUTING = frozenset({PeerStatus.ACTIVE, PeerStatus.SYNC_OFF, PeerStatus.ORBITAL_ONLY})


class MessageRejected(ValueError):
    """A received message failed validation; `reason` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class SelfTimeMessage:
    """One self-time publication (see the module docstring for the wire layout).

    fleet: fleet name ([A-Za-z0-9_-]{1,32}). robot_id: 0..255. seq: u32 sequence number.
    boot_id: u32, random per process start. sender_time_s: sender's monotonic clock at
    publication, s. tau_s: self-time, s. status: PeerStatus. dtau_dt: the sender's own
    estimate of d tau / dt (dimensionless, ~1), or None.
    """

    fleet: str
    robot_id: int
    seq: int
    boot_id: int
    sender_time_s: float
    tau_s: float
    status: PeerStatus
    dtau_dt: float | None = None


def _check_fields(fleet, robot_id, seq, boot_id, sender_time_s, tau_s, status, dtau_dt):
    """Raise MessageRejected(reason) if any field is outside the schema."""
    if not isinstance(fleet, str) or FLEET_NAME_RE.fullmatch(fleet) is None:
        raise MessageRejected("bad_fleet_name", repr(fleet))
    for name, v, hi in (("robot_id", robot_id, ROBOT_ID_MAX), ("seq", seq, U32_MAX),
                        ("boot_id", boot_id, U32_MAX)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
            raise MessageRejected("out_of_range", f"{name}={v!r}")
    try:
        PeerStatus(status)
    except ValueError:
        raise MessageRejected("bad_status", repr(status)) from None
    nums = [("sender_time_s", sender_time_s), ("tau_s", tau_s)]
    if dtau_dt is not None:
        nums.append(("dtau_dt", dtau_dt))
    for name, v in nums:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MessageRejected("bad_type", f"{name}={v!r}")
        if not math.isfinite(v):
            raise MessageRejected("non_finite", f"{name}={v!r}")
    if abs(tau_s) > TAU_ABS_MAX_S or abs(sender_time_s) > SENDER_TIME_ABS_MAX_S:
        raise MessageRejected("out_of_range", f"tau={tau_s!r} sender_time={sender_time_s!r}")
    if dtau_dt is not None and not 0.0 <= dtau_dt <= DTAU_DT_MAX:
        raise MessageRejected("out_of_range", f"dtau_dt={dtau_dt!r}")


def encode(msg: SelfTimeMessage, key: bytes | None = None) -> bytes:
    """The wire bytes of `msg`, tagged under `key` if one is given (see the module doc).
    Raises MessageRejected (a ValueError) for a bad field."""
    _check_fields(msg.fleet, msg.robot_id, msg.seq, msg.boot_id, msg.sender_time_s,
                  msg.tau_s, msg.status, msg.dtau_dt)
    name = msg.fleet.encode("ascii")
    flags = (FLAG_DTAU_DT if msg.dtau_dt is not None else 0) | (FLAG_AUTH if key else 0)
    head = HEADER.pack(MAGIC, VERSION, msg.robot_id, int(msg.status), len(name), flags,
                       msg.seq, msg.boot_id, float(msg.sender_time_s), float(msg.tau_s),
                       float(msg.dtau_dt) if msg.dtau_dt is not None else 0.0)
    return head + name + tag(key, head + name) if key else head + name


def decode(data: bytes, key: bytes | None = None) -> SelfTimeMessage:
    """Parse and schema-check wire bytes; with `key`, require a tag that verifies.
    Raises MessageRejected(reason); nothing else.

    A returned message has finite, in-range numbers (see the module docstring). Without
    a key a message's tag, if any, is not checked.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageRejected("bad_type", type(data).__name__)
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise MessageRejected("too_short", f"{len(data)} bytes")
    if len(data) > MESSAGE_MAX:
        raise MessageRejected("bad_length", f"{len(data)} bytes")
    (magic, version, robot_id, status, name_len, flags, seq, boot_id, sender_t, tau,
     dtau_dt) = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MessageRejected("bad_magic", repr(magic))
    if version != VERSION:
        raise MessageRejected("bad_version", str(version))
    body = HEADER_SIZE + name_len
    tagged = bool(flags & FLAG_AUTH)
    if not 1 <= name_len <= FLEET_NAME_MAX or len(data) != body + (TAG_SIZE if tagged else 0):
        raise MessageRejected("bad_length", f"{len(data)} bytes, name length {name_len}")
    if flags & ~KNOWN_FLAGS:
        raise MessageRejected("bad_flags", hex(flags))
    if key:
        if not tagged:
            raise MessageRejected("unauthenticated", "no tag")
        if not verify(key, data[:body], data[body:]):
            raise MessageRejected("bad_mac", f"robot id {robot_id}")
    if not flags & FLAG_DTAU_DT:
        if dtau_dt != 0.0:
            raise MessageRejected("bad_flags", "dtau_dt set without its flag")
        dtau_dt = None
    try:
        fleet = data[HEADER_SIZE:body].decode("ascii")
    except UnicodeDecodeError:
        raise MessageRejected("bad_fleet_name", "not ASCII") from None
    _check_fields(fleet, robot_id, seq, boot_id, sender_t, tau, status, dtau_dt)
    return SelfTimeMessage(fleet, robot_id, seq, boot_id, sender_t, tau, PeerStatus(status),
                           dtau_dt)


def peek_robot_id(data: bytes) -> int | None:
    """The claimed robot id (one byte at a fixed offset) without decoding; None if short."""
    try:
        return data[ROBOT_ID_OFFSET] if len(data) > ROBOT_ID_OFFSET else None
    except TypeError:
        return None


# --------------------------------------------------------------------------- config
_LOOPBACK_ENDPOINT_RE = re.compile(r"tcp/(127\.\d{1,3}\.\d{1,3}\.\d{1,3}|localhost):(\d{1,5})")
_ANY_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic)/[^\s#]+:(\d{1,5})")


def check_endpoint(endpoint: str, allow_non_loopback: bool = False) -> str:
    """Return `endpoint` if it is `tcp/127.x.y.z:PORT` (loopback, 127.0.0.0/8) or
    `tcp/localhost:PORT` (or, with `allow_non_loopback`, any `proto/host:port`); raise
    ValueError otherwise."""
    rx = _ANY_ENDPOINT_RE if allow_non_loopback else _LOOPBACK_ENDPOINT_RE
    m = rx.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is not None and not allow_non_loopback and m.group(1) != "localhost" \
            and any(int(o) > 255 for o in m.group(1).split(".")):
        m = None
    if m is None or not 0 <= int(m.group(2)) <= 65535:
        hint = "" if allow_non_loopback else (
            " (loopback only: tcp/127.x.y.z:PORT or tcp/localhost:PORT; set "
            "allow_non_loopback = true to use another address)")
        raise ValueError(f"endpoint {endpoint!r} refused{hint}")
    return endpoint


@dataclass(frozen=True)
class FleetConfig:
    """One robot's fleet settings (the `[fleet]` config section; SI units in names).

    Identity and rate: fleet name, robot_id (0..255, ring order), publish_rate_hz.
    Zenoh transport: listen_endpoint, connect_endpoints (other robots or a rendezvous
    peer), loopback-only unless allow_non_loopback; lease_s with keep_alive_per_lease
    keep-alives per lease (a hung robot drops out after ~lease_s; a killed one at once).
    Exchange: peer_timeout_s (a peer's last message must be at most this old to count),
    resync_after_s (a stream silent this long starts afresh), flood_factor / flood_burst
    (per-peer token bucket at flood_factor x publish_rate_hz), max_peers (fleet bucket
    size), tau_rate_min / tau_rate_max (s/s), tau_tolerance_s and jitter_tolerance_s
    (consistency checks), max_seq_gap, duplicate_window_s / inconsistency_limit /
    duplicate_hold_s / same_boot_limit (duplicate-id detection), require_liveliness (a peer counts only while
    its liveliness token is alive), latency_compensation_s (added to each peer's age when
    extrapolating its tau), clock_drift_max (s/s: how fast a sender's clock may fall behind
    ours before its messages count as late; crystals are ~1e-4).
    """

    fleet: str = "lab"
    robot_id: int = 0
    publish_rate_hz: float = 60.0
    listen_endpoint: str = "tcp/127.0.0.1:7447"
    connect_endpoints: tuple[str, ...] = ()
    allow_non_loopback: bool = False
    lease_s: float = 1.0
    keep_alive_per_lease: int = 4
    peer_timeout_s: float = 0.5
    resync_after_s: float = 2.0
    flood_factor: float = 10.0
    flood_burst: int = 20
    max_peers: int = 16
    tau_rate_min: float = 0.25
    tau_rate_max: float = 2.0
    tau_tolerance_s: float = 0.02
    rate_baseline_s: float = 0.25
    rate_window_s: float = 1.0
    jitter_tolerance_s: float = 0.1
    max_seq_gap: int = 600
    duplicate_window_s: float = 1.0
    inconsistency_limit: int = 5
    same_boot_limit: int = 3
    duplicate_hold_s: float = 2.0
    require_liveliness: bool = True
    latency_compensation_s: float = 0.0
    clock_drift_max: float = 1e-3

    def __post_init__(self) -> None:
        if not isinstance(self.fleet, str) or FLEET_NAME_RE.fullmatch(self.fleet) is None:
            raise ValueError(f"fleet name {self.fleet!r} must match [A-Za-z0-9_-]{{1,32}}")
        if isinstance(self.robot_id, bool) or not isinstance(self.robot_id, int) \
                or not 0 <= self.robot_id <= ROBOT_ID_MAX:
            raise ValueError(f"robot_id must be an integer 0..255, got {self.robot_id!r}")
        check_endpoint(self.listen_endpoint, self.allow_non_loopback)
        if isinstance(self.connect_endpoints, str):
            raise ValueError("connect_endpoints must be a list of endpoints, not a string")
        for ep in self.connect_endpoints:
            check_endpoint(ep, self.allow_non_loopback)
        for name in ("publish_rate_hz", "lease_s", "peer_timeout_s", "resync_after_s",
                     "flood_factor", "tau_rate_min", "tau_rate_max", "duplicate_window_s",
                     "duplicate_hold_s", "rate_baseline_s", "rate_window_s"):
            require_positive(name, getattr(self, name))
        for name in ("tau_tolerance_s", "jitter_tolerance_s", "latency_compensation_s",
                     "clock_drift_max"):
            require_positive(name, getattr(self, name), allow_zero=True)
        for name in ("keep_alive_per_lease", "flood_burst", "max_peers", "max_seq_gap",
                     "inconsistency_limit", "same_boot_limit"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.publish_rate_hz > 1000:
            raise ValueError(f"publish_rate_hz {self.publish_rate_hz} above 1000 Hz")
        if self.tau_rate_min >= self.tau_rate_max:
            raise ValueError("tau_rate_min must be < tau_rate_max")
        if self.flood_factor < 1:
            raise ValueError("flood_factor must be >= 1")
        if self.rate_window_s < self.rate_baseline_s:
            raise ValueError("rate_window_s must be >= rate_baseline_s")
        if self.clock_drift_max > 0.1:
            raise ValueError(f"clock_drift_max {self.clock_drift_max} s/s above 0.1")
        if self.lease_s < 0.1:
            raise ValueError("lease_s below 0.1 s")


# --------------------------------------------------------------------------- exchange
Sender = Callable[[bytes, float], None]
"""send(payload, now): hand one encoded message to the transport; must not block."""

REJECT_REASONS = (
    "bad_type", "too_short", "bad_length", "bad_magic", "bad_version", "bad_flags",
    "bad_status", "bad_fleet_name", "non_finite", "out_of_range", "flood", "wrong_fleet",
    "key_mismatch", "own_id_conflict", "replay", "seq_jump", "sender_clock",
    "implausible_rate", "duplicate_id", "inconsistent_stream", "untrusted", "bad_key",
    "bad_time", "internal_error", "unauthenticated", "bad_mac", "same_boot_id", "stale_boot")


@dataclass(frozen=True, slots=True)
class PeerView:
    """A snapshot of what we know about one peer at time `now` (s).

    tau_s: last accepted tau; tau_now_s: extrapolated to now (tau + (age + latency comp) *
    rate_used); age_s: now - when that message was sent, on our clock (its sender time +
    the stream's offset floor; the receive time when it was not delayed beyond the stream's
    fastest delivery). alive: liveliness token seen.
    trusted: id not flagged. fresh: age <= peer_timeout_s. verified: tau's rate checked over
    >= rate_baseline_s. active: counts in the reference (alive or liveliness not required,
    trusted, fresh, verified, contributing status).
    """

    robot_id: int
    alive: bool
    trusted: bool
    fresh: bool
    verified: bool
    active: bool
    status: PeerStatus
    seq: int
    boot_id: int
    tau_s: float
    tau_now_s: float
    age_s: float
    sender_time_s: float
    receive_time_s: float
    rate_used: float


@dataclass(slots=True)
class _Last:
    """What the stream checks remember of one received message (accepted or pending)."""

    boot_id: int
    seq: int
    tau_s: float
    sender_time_s: float
    receive_time_s: float
    status: PeerStatus


@dataclass(slots=True)
class _Accepted:
    """The last accepted message of a robot, with the rate used to extrapolate it."""

    msg: SelfTimeMessage
    receive_time_s: float
    rate: float
    sent_local_s: float                  # sender time mapped onto our clock (<= receive time)


@dataclass(slots=True)
class _Bucket:
    capacity: float
    rate_hz: float
    tokens: float
    t_s: float | None = None

    def take(self, now: float) -> bool:
        if self.t_s is not None and now > self.t_s:
            self.tokens = min(self.capacity, self.tokens + (now - self.t_s) * self.rate_hz)
        if self.t_s is None or now > self.t_s:
            self.t_s = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass(slots=True)
class _Robot:
    robot_id: int
    bucket: _Bucket
    alive: bool = False
    last: _Last | None = None            # last message that passed the stream checks
    pending: _Last | None = None         # last message that failed them (a possible jump)
    accepted: _Accepted | None = None
    history: deque = field(default_factory=deque)   # (sender time, tau) of accepted msgs
    floor: tuple[float, float] | None = None  # (least receive - sender offset, its sender time)
    verified: bool = False               # a plausible rate over >= rate_baseline_s
    seq_high: int = -1
    seen: set = field(default_factory=set)       # sequence numbers received in this stream
    seen_order: deque = field(default_factory=deque)
    same_boot: deque = field(default_factory=deque)   # times of same_boot_id messages
    last_boot_id: int | None = None
    switches: deque = field(default_factory=deque)
    inconsistencies: deque = field(default_factory=deque)
    untrusted_until_s: float = -math.inf

    def reset_stream(self) -> None:
        self.last = None
        self.pending = None
        self.accepted = None
        self.history.clear()
        self.floor = None
        self.verified = False
        self.seq_high = -1
        self.seen.clear()
        self.seen_order.clear()


def _pending_msg(pending: _Last, like: SelfTimeMessage) -> SelfTimeMessage:
    """The message `pending` recorded (fields not kept are taken from `like`)."""
    return SelfTimeMessage(like.fleet, like.robot_id, pending.seq, pending.boot_id,
                           pending.sender_time_s, pending.tau_s, pending.status, like.dtau_dt)


class FleetExchange:
    """One robot's view of the fleet's self-times (transport-agnostic, thread-safe).

    `publish` is called by the loop every tick and sends at most `publish_rate_hz`;
    `on_message` / `on_liveliness` are called by the transport (any thread). Nothing here
    blocks beyond a short internal lock, reads the clock, or raises into the caller on bad
    input: rejected messages are counted by reason (`counters()`).

    config: FleetConfig. send: the transport's `send(payload, now)` (None: publish only
    counts). boot_id: u32 identifying this process start (random if None). key: the
    fleet key (`firmware_py.fleet_auth.load_fleet_key`): messages are tagged and only
    messages with a valid tag are accepted; None: no authentication.
    """

    def __init__(self, config: FleetConfig, send: Sender | None = None,
                 boot_id: int | None = None, key: bytes | None = None) -> None:
        self.config = config
        if key is not None and (not isinstance(key, bytes) or len(key) < 16):
            raise ValueError("the fleet key must be at least 16 bytes")
        self.key = key or None
        self._send = send
        self.boot_id = random.getrandbits(32) if boot_id is None else int(boot_id)
        if not 0 <= self.boot_id <= U32_MAX:
            raise ValueError(f"boot_id {boot_id!r} not a u32")
        self._lock = threading.Lock()
        self._robots: dict[int, _Robot] = {}
        self._seq = 0
        self._next_publish_s: float | None = None
        self._counts: dict[str, int] = {}
        per_peer = config.flood_factor * config.publish_rate_hz
        self._fleet_bucket = _Bucket(config.flood_burst * config.max_peers,
                                     per_peer * config.max_peers,
                                     config.flood_burst * config.max_peers)
        self._self_conflict_until_s = -math.inf
        self._first_publish_s: float | None = None
        self.last_internal_error: str | None = None

    # ------------------------------------------------------------------ publishing
    @property
    def robot_id(self) -> int:
        return self.config.robot_id

    def set_sender(self, send: Sender | None) -> None:
        """Attach (or detach) the transport's send hook."""
        self._send = send

    def publish(self, now: float, tau_s: float, status: PeerStatus,
                dtau_dt: float | None = None, force: bool = False) -> bool:
        """Send our self-time if a publication is due at `now` (or `force`); True if sent.

        Runs in the control loop every tick; never blocks, never raises: a non-finite tau
        or a transport error is counted (`publish_refused`, `publish_errors`) instead.
        Publications are spaced by 1/publish_rate_hz on an absolute schedule; a missed
        slot is skipped, never burst.
        """
        period = 1.0 / self.config.publish_rate_hz
        due = self._next_publish_s is None or now >= self._next_publish_s
        if not due and not force:
            return False
        if due:
            if self._next_publish_s is None or now >= self._next_publish_s + period:
                self._next_publish_s = now + period
            else:
                self._next_publish_s += period
        msg = SelfTimeMessage(self.config.fleet, self.config.robot_id, self._seq,
                              self.boot_id, now, tau_s, status, dtau_dt)
        try:
            payload = encode(msg, self.key)
        except (MessageRejected, TypeError, ValueError):
            self._count("publish_refused")
            return False
        self._seq = (self._seq + 1) & U32_MAX
        if self._first_publish_s is None:
            self._first_publish_s = now
        self._count("published")
        if self._send is not None:
            try:
                self._send(payload, now)
            except Exception as exc:  # the transport must never take the robot down
                self._count("publish_errors")
                self.last_internal_error = f"send: {exc!r}"
                return False
        return True

    # ------------------------------------------------------------------ receiving
    def on_liveliness(self, robot_id: int, alive: bool, now: float) -> None:
        """The transport saw robot `robot_id`'s liveliness token appear (alive) or vanish.

        A vanished robot's stream is forgotten, so a restarted robot is accepted afresh.
        Our own id is ignored.
        """
        if not isinstance(robot_id, int) or not 0 <= robot_id <= ROBOT_ID_MAX \
                or robot_id == self.config.robot_id:
            return
        with self._lock:
            rec = self._robot(robot_id)
            if alive and not rec.alive:
                self._count_locked("liveliness_up")
            elif not alive and rec.alive:
                self._count_locked("liveliness_down")
            rec.alive = bool(alive)
            if not alive:
                rec.reset_stream()
                rec.last_boot_id = None
                rec.switches.clear()
                rec.inconsistencies.clear()

    def on_message(self, data: bytes, receive_time: float,
                   key_robot_id: int | None = None) -> bool:
        """Validate and store one received message; True if accepted.

        data: wire bytes. receive_time: our clock when it arrived, s. key_robot_id: the
        robot id the transport's key expression named, if any (must match the payload).
        Any thread; never raises: rejections are counted by reason.
        """
        try:
            with self._lock:
                return self._on_message_locked(data, float(receive_time), key_robot_id)
        except Exception as exc:  # a bug here must not reach the robot
            self._count("rejected.internal_error")
            self.last_internal_error = f"on_message: {exc!r}"
            return False

    def reject_external(self, reason: str) -> None:
        """Count a message the transport itself refused (e.g. "bad_key"): received and
        rejected.<reason>."""
        with self._lock:
            self._count_locked("received")
            self._count_locked("rejected." + reason)

    def _reject(self, reason: str) -> bool:
        self._count_locked("rejected." + reason)
        return False

    def _on_message_locked(self, data, now: float, key_robot_id) -> bool:
        self._count_locked("received")
        cfg = self.config
        if not math.isfinite(now):
            return self._reject("bad_time")
        if self.key:
            return self._on_keyed_message(data, now, key_robot_id)
        rid = peek_robot_id(data) if isinstance(data, (bytes, bytearray, memoryview)) else None
        if rid is not None and len(data) <= MESSAGE_MAX:
            if not self._fleet_bucket.take(now):
                return self._reject("flood")
            if rid != cfg.robot_id and not self._robot(rid).bucket.take(now):
                return self._reject("flood")
        try:
            msg = decode(data)
        except MessageRejected as exc:
            return self._reject(exc.reason)
        reason = self._claim_check(msg, now, key_robot_id)
        if reason is not None:
            return self._reject(reason) if reason != "own_echo" else False
        return self._stream_check(self._robot(msg.robot_id), msg, now)

    def _on_keyed_message(self, data, now: float, key_robot_id) -> bool:
        """An authenticated fleet: the tag first (a forgery touches nothing, not even the
        flood buckets it could otherwise use up for a genuine robot), then replays of
        genuine messages (dropped before they count against that robot's bucket), then
        the buckets and the stream checks."""
        try:
            msg = decode(data, self.key)
        except MessageRejected as exc:
            return self._reject(exc.reason)
        reason = self._claim_check(msg, now, key_robot_id)
        if reason is not None:
            return self._reject(reason) if reason != "own_echo" else False
        rec = self._robot(msg.robot_id)
        if rec.last is not None and msg.boot_id == rec.last.boot_id \
                and self._sequence_check(rec, msg) in ("replay", "same_boot_id"):
            return self._reject("replay")
        if not self._fleet_bucket.take(now) or not rec.bucket.take(now):
            return self._reject("flood")
        return self._stream_check(rec, msg, now)

    def _claim_check(self, msg: SelfTimeMessage, now: float, key_robot_id) -> str | None:
        """Why `msg` is refused for what it claims (fleet, transport key, our own id), or
        None; "own_echo" for our own message coming back (counted, not a rejection)."""
        cfg = self.config
        if msg.fleet != cfg.fleet:
            return "wrong_fleet"
        if key_robot_id is not None and key_robot_id != msg.robot_id:
            return "key_mismatch"
        if msg.robot_id == cfg.robot_id:
            if msg.boot_id == self.boot_id:
                self._count_locked("own_echo")
                return "own_echo"
            if self.key and (self._first_publish_s is None
                             or msg.sender_time_s <= self._first_publish_s):
                return "stale_boot"            # a replay of an earlier boot of ours
            self._self_conflict_until_s = now + cfg.duplicate_hold_s
            return "own_id_conflict"
        return None

    def _stream_check(self, rec: _Robot, msg: SelfTimeMessage, now: float) -> bool:
        cfg = self.config
        if self.key and self._stale_boot(rec, msg, now):
            return self._reject("stale_boot")
        switched = rec.last_boot_id is not None and rec.last_boot_id != msg.boot_id
        rec.last_boot_id = msg.boot_id
        if switched:
            self._window(rec.switches, now).append(now)
            if len(rec.switches) >= 2:        # two streams interleave under one id
                return self._flag(rec, now, "duplicate_id")
        if now < rec.untrusted_until_s:
            return self._reject("untrusted")
        last = rec.last
        if switched and last is not None:     # a restart: the old stream stopped
            self._count_locked("restarts")
            rec.reset_stream()
        elif last is not None and now - last.receive_time_s > cfg.resync_after_s:
            rec.reset_stream()
        if rec.last is None:
            self._accept(rec, msg, now)
            return True
        reason = self._sequence_check(rec, msg)
        if reason == "replay":                # late (reordered), repeated or replayed
            return self._reject(reason)
        if reason == "same_boot_id" and self.key:
            return self._reject("replay")     # keyed: a late (reordered) genuine message
        if reason == "same_boot_id":          # this boot's, never seen, older: a 2nd sender
            self._window(rec.same_boot, now).append(now)
            if len(rec.same_boot) >= self.config.same_boot_limit:
                return self._flag(rec, now, "duplicate_id")
            return self._reject(reason)
        self._saw(rec, msg.seq)
        if reason is not None:                # keep the stream we have
            return self._inconsistent(rec, now, reason)
        reason = (self._pair_check(rec.last, msg, now, paired=False)
                  or self._clock_check(rec, msg, now) or self._rate_check(rec, msg))
        if reason is None:
            self._accept(rec, msg, now)
            return True
        pending, rec.pending = rec.pending, _Last(
            msg.boot_id, msg.seq, msg.tau_s, msg.sender_time_s, now, msg.status)
        if pending is not None and pending.seq < msg.seq \
                and self._pair_check(pending, msg, now) is None:
            # two consecutive messages agree with each other but not with the stream:
            # the robot moved its tau (e.g. re-chose its period count). Start over from
            # them; the peer counts again once its rate is verified.
            self._count_locked("rebases")
            rec.reset_stream()
            # the pending message was counted as rejected when it arrived: it re-enters the
            # stream here without being counted again (received = accepted + rejected + echo)
            self._accept(rec, _pending_msg(pending, msg), pending.receive_time_s, count=False)
            self._accept(rec, msg, now)
            return True
        return self._inconsistent(rec, now, reason)

    def _inconsistent(self, rec: _Robot, now: float, reason: str) -> bool:
        self._window(rec.inconsistencies, now).append(now)
        if len(rec.inconsistencies) >= self.config.inconsistency_limit:
            return self._flag(rec, now, "inconsistent_stream")
        return self._reject(reason)

    def _stale_boot(self, rec: _Robot, msg: SelfTimeMessage, now: float) -> bool:
        """Keyed fleets: a message of another boot id than the live stream's, not sent
        later than the stream's last message (sender clocks: one host, one monotonic
        clock per robot), is a replay of an earlier boot."""
        last = rec.last
        return (last is not None and msg.boot_id != last.boot_id
                and now - last.receive_time_s <= self.config.resync_after_s
                and msg.sender_time_s <= last.sender_time_s)

    def _saw(self, rec: _Robot, seq: int) -> None:
        """Remember a sequence number of the stream (the last max_seq_gap of them)."""
        if seq in rec.seen:
            return
        rec.seen.add(seq)
        rec.seen_order.append(seq)
        while len(rec.seen_order) > self.config.max_seq_gap:
            rec.seen.discard(rec.seen_order.popleft())

    def _sequence_check(self, rec: _Robot, msg: SelfTimeMessage) -> str | None:
        if msg.seq <= rec.seq_high:
            if msg.seq in rec.seen or msg.seq <= rec.seq_high - self.config.max_seq_gap:
                return "replay"
            if rec.last is not None and msg.sender_time_s > rec.last.sender_time_s:
                return "same_boot_id"         # sequence back, sender clock forward
            return "replay"                   # late: reordered on the way
        if msg.seq - rec.seq_high > self.config.max_seq_gap:
            return "seq_jump"
        return None

    def _pair_check(self, last: _Last, msg: SelfTimeMessage, now: float,
                    paired: bool = True) -> str | None:
        """Why `msg` does not follow `last` (sender clock, tau step), or None.

        The sender's clock must advance; with `paired` (two messages outside any stream)
        also like ours between them (within jitter_tolerance_s); inside a stream that is
        `_clock_check`'s job, against the stream's offset floor."""
        cfg = self.config
        dt_send = msg.sender_time_s - last.sender_time_s
        dt_recv = now - last.receive_time_s
        if dt_send <= 0 or (paired and abs(dt_send - dt_recv) > cfg.jitter_tolerance_s):
            return "sender_clock"
        if msg.status.contributing and last.status.contributing:
            dtau = msg.tau_s - last.tau_s
            tol = cfg.tau_tolerance_s
            if not cfg.tau_rate_min * dt_send - tol <= dtau <= cfg.tau_rate_max * dt_send + tol:
                return "implausible_rate"
        return None

    def _floor_at(self, rec: _Robot, sender_time_s: float) -> float | None:
        """The stream's offset floor (s, receive - sender time) at a sender time: the least
        offset seen, allowed to creep up at clock_drift_max (a slow sender clock)."""
        if rec.floor is None:
            return None
        offset, t = rec.floor
        return offset + self.config.clock_drift_max * max(0.0, sender_time_s - t)

    def _clock_check(self, rec: _Robot, msg: SelfTimeMessage, now: float) -> str | None:
        """sender_clock if `msg` arrived earlier than its sender's clock allows (by more
        than jitter_tolerance_s) or later than peer_timeout_s after it was sent."""
        floor = self._floor_at(rec, msg.sender_time_s)
        if floor is None:
            return None
        delay = (now - msg.sender_time_s) - floor
        if not -self.config.jitter_tolerance_s <= delay <= self.config.peer_timeout_s:
            return "sender_clock"
        return None

    def _rate_check(self, rec: _Robot, msg: SelfTimeMessage) -> str | None:
        """tau's rate over the stream's history (up to rate_window_s of sender time)."""
        if not msg.status.contributing or not rec.history:
            return None
        cfg = self.config
        t0, tau0 = rec.history[0]
        dt = msg.sender_time_s - t0
        dtau = msg.tau_s - tau0
        tol = cfg.tau_tolerance_s
        if not cfg.tau_rate_min * dt - tol <= dtau <= cfg.tau_rate_max * dt + tol:
            return "implausible_rate"
        return None

    def _accept(self, rec: _Robot, msg: SelfTimeMessage, now: float, count: bool = True) -> None:
        cfg = self.config
        lo, hi = cfg.tau_rate_min, cfg.tau_rate_max
        hist = rec.history
        if msg.status.contributing:
            hist.append((msg.sender_time_s, msg.tau_s))
            while len(hist) > 2 and msg.sender_time_s - hist[1][0] >= cfg.rate_window_s:
                hist.popleft()
        else:
            hist.clear()
            rec.verified = False
        est = None
        if len(hist) >= 2 and hist[-1][0] - hist[0][0] >= cfg.rate_baseline_s:
            rec.verified = True
            est = min(hi, max(lo, (hist[-1][1] - hist[0][1]) / (hist[-1][0] - hist[0][0])))
        if msg.dtau_dt is not None:
            rate = min(hi, max(lo, msg.dtau_dt))
        else:
            rate = est if est is not None else 1.0
        offset = now - msg.sender_time_s
        floor = self._floor_at(rec, msg.sender_time_s)
        if floor is None or offset <= floor:
            rec.floor = (offset, msg.sender_time_s)
            floor = offset
        rec.last = _Last(msg.boot_id, msg.seq, msg.tau_s, msg.sender_time_s, now, msg.status)
        rec.pending = None
        rec.seq_high = msg.seq
        self._saw(rec, msg.seq)
        rec.accepted = _Accepted(msg, now, rate, min(now, msg.sender_time_s + floor))
        if count:
            self._count_locked("accepted")

    def _flag(self, rec: _Robot, now: float, cause: str) -> bool:
        """Mark the id untrusted for duplicate_hold_s (two senders, or a stream that keeps
        contradicting itself); when trust returns the surviving stream starts afresh."""
        if now >= rec.untrusted_until_s:
            self._count_locked("flags." + cause)
        rec.untrusted_until_s = now + self.config.duplicate_hold_s
        rec.reset_stream()
        return self._reject(cause)

    def _window(self, times: deque, now: float) -> deque:
        while times and now - times[0] > self.config.duplicate_window_s:
            times.popleft()
        return times

    def _robot(self, robot_id: int) -> _Robot:
        rec = self._robots.get(robot_id)
        if rec is None:
            cfg = self.config
            rec = _Robot(robot_id, _Bucket(cfg.flood_burst,
                                           cfg.flood_factor * cfg.publish_rate_hz,
                                           cfg.flood_burst))
            self._robots[robot_id] = rec
        return rec

    # ------------------------------------------------------------------ queries
    def _view(self, rec: _Robot, now: float) -> PeerView | None:
        acc = rec.accepted
        if acc is None:
            return None
        cfg = self.config
        age = now - acc.sent_local_s
        alive = rec.alive or not cfg.require_liveliness
        trusted = now >= rec.untrusted_until_s
        fresh = -cfg.jitter_tolerance_s <= age <= cfg.peer_timeout_s
        active = (alive and trusted and fresh and rec.verified
                  and acc.msg.status.contributing)
        tau_now = acc.msg.tau_s + (max(age, 0.0) + cfg.latency_compensation_s) * acc.rate
        return PeerView(rec.robot_id, rec.alive, trusted, fresh, rec.verified, active,
                        acc.msg.status,
                        acc.msg.seq, acc.msg.boot_id, acc.msg.tau_s, tau_now, age,
                        acc.msg.sender_time_s, acc.receive_time_s, acc.rate)

    def peers(self, now: float) -> dict[int, PeerView]:
        """Every peer we have accepted a message from (active or not), by id."""
        with self._lock:
            views = {rid: self._view(rec, now) for rid, rec in self._robots.items()}
        return {rid: v for rid, v in sorted(views.items()) if v is not None}

    def active_peers(self, now: float) -> tuple[int, ...]:
        """Ids (ascending) of peers that count at `now`: liveliness token alive (unless
        `require_liveliness` is off), id trusted, last message at most `peer_timeout_s`
        old, status contributing. Never includes our own id."""
        return tuple(rid for rid, v in self.peers(now).items() if v.active)

    def peer_taus(self, now: float) -> dict[int, float]:
        """Each active peer's tau (s) extrapolated to `now`: tau + (age + latency
        compensation) * rate, rate = the peer's reported dtau/dt, else our estimate from its
        stream, else 1 (clipped to tau_rate_min..tau_rate_max)."""
        return {rid: v.tau_now_s for rid, v in self.peers(now).items() if v.active}

    def self_id_conflict(self, now: float) -> bool:
        """True if another process claimed our robot id within `duplicate_hold_s`."""
        return now < self._self_conflict_until_s

    def untrusted_ids(self, now: float) -> tuple[int, ...]:
        """Peer ids currently flagged as claimed by more than one sender."""
        with self._lock:
            return tuple(sorted(r for r, rec in self._robots.items()
                                if now < rec.untrusted_until_s))

    def counters(self) -> dict[str, int]:
        """Flat counters: received, accepted, published, own_echo, restarts,
        duplicate_flags, liveliness_up/down, publish_refused/errors, rejected.<reason>."""
        with self._lock:
            return dict(self._counts)

    def rejected(self) -> dict[str, int]:
        """Rejected-message counts by reason (only reasons seen)."""
        return {k.split(".", 1)[1]: v for k, v in self.counters().items()
                if k.startswith("rejected.")}

    def _count(self, key: str) -> None:
        with self._lock:
            self._count_locked(key)

    def _count_locked(self, key: str) -> None:
        self._counts[key] = self._counts.get(key, 0) + 1
