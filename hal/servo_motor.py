"""A `MotorDriver` for the paper's rig: the drive behind a TCP servo box
(`hal.servo_codec` for the packets), and `BoxPacedClock`, the loop's clock paced by it.

The box streams a state packet (theta, dtheta) about every 1.1 ms once a client has sent
`start`, and takes one `torque` command per state. The driver runs in the control loop's
thread, no receive thread: `read` takes what has arrived without blocking; the clock's
`sleep_until` waits on the socket (select), so a state is read - and stamped on the loop's
clock - the moment it arrives.

Conventions: angle_rad = sign * theta - zero_offset_rad, velocity_rad_s = sign * dtheta
(the box reports the frame joint, multi-turn); torque sent = sign * clamp(torque) with
the clamp at +-torque_limit_nm (counted in `stats`).

Lifecycle on the wire: open = connect + `start`; arm = zero torque; write = `torque`;
disarm = `torque 0` then `stop`; close = the socket closed. Every way out of the loop
passes through disarm (zero torque, then `stop`).

Supervision (`check(now)`, DriveFault, one line): the connection lost or refused, a
corrupted packet (wrong magic, non-finite or implausible values), no state within
first_state_timeout_s of `start`, and no state for state_stale_s or more afterwards.
A lost connection or a corrupted packet is raised by `read` itself, so it is the reason
the loop stops on, before anything read after it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from gains.config_validation import require_finite, require_positive
from hal.interfaces import (Clock, DriveFault, DriveStatus, EncoderSample, MonotonicClock,
                            MotorDriver)
from hal.servo_codec import ServoDecodeError, ServoStream, decode_state, encode_command
from hal.tcp_link import TcpLink, TcpLinkError, parse_tcp_endpoint

#: bytes read off the socket per pump (decoding them takes ~0.1 ms)
READ_BYTES = 4096
#: the kernel's send buffer for the commands: a box that leaves ~16 KB (500 commands,
#: half a second) unread is not reading them
SEND_BUFFER_BYTES = 16384
#: float slack when comparing an age with a limit that is a whole number of periods
_AGE_EPS_S = 1e-9


@dataclass(frozen=True)
class ServoMotorConfig:
    """The servo box and the joint behind it.

    endpoint: "HOST:PORT" of the box (the lab's: 192.168.7.2:11006; no default - a rig
      names it). sign: +1 / -1, the box's theta direction vs the frame angle.
    zero_offset_rad: subtracted from sign * theta. torque_limit_nm: the clamp at the output.
    state_stale_s: a newest state older than this is a fault (the loop's encoder limit).
    first_state_timeout_s: the first state must arrive this soon after `start`.
    connect_timeout_s: how long to try to connect.
    max_velocity_rad_s / max_angle_rad: a state beyond them is a corrupted packet.
    """

    endpoint: str
    sign: int = 1
    zero_offset_rad: float = 0.0
    torque_limit_nm: float = 0.1
    state_stale_s: float = 0.0033
    first_state_timeout_s: float = 0.5
    connect_timeout_s: float = 2.0
    max_velocity_rad_s: float = 200.0
    max_angle_rad: float = 1.0e6

    def __post_init__(self) -> None:
        parse_tcp_endpoint(self.endpoint)
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign!r}")
        require_finite("zero_offset_rad", self.zero_offset_rad)
        for name in ("torque_limit_nm", "state_stale_s", "first_state_timeout_s",
                     "connect_timeout_s", "max_velocity_rad_s", "max_angle_rad"):
            require_positive(name, getattr(self, name))


def epoch_us() -> int:
    """Now on the wall clock, integer microseconds since the epoch (the command's t)."""
    return time.time_ns() // 1000


class ServoMotorDriver(MotorDriver):
    """The servo box as a MotorDriver (see module doc). clock: the loop's clock (samples
    are stamped on it when read off the socket)."""

    def __init__(self, config: ServoMotorConfig, clock: Clock | None = None) -> None:
        super().__init__()
        self.config = config
        self.clock = clock or MonotonicClock()
        self._link: TcpLink | None = None
        self._stream = ServoStream(decode_state)
        self._stats = dict.fromkeys(("states_rx", "torque_writes", "torque_clamped",
                                     "commands_tx"), 0)
        self._sample: EncoderSample | None = None
        self.last_box_t_us: int | None = None
        #: the decoder's line once a packet from the box did not decode (then every read raises it)
        self.corrupted: str | None = None
        self._t_start = 0.0

    # -- lifecycle hooks -------------------------------------------------------------
    def _open_hook(self) -> None:
        cfg = self.config
        link = TcpLink("servo box", cfg.endpoint, cfg.connect_timeout_s,
                       max_read_bytes=READ_BYTES, max_queued_bytes=4096,
                       send_buffer_bytes=SEND_BUFFER_BYTES)
        try:
            link.connect()
        except TcpLinkError as exc:
            raise DriveFault(str(exc)) from None
        self._link, self._stream = link, ServoStream(decode_state)
        self._sample, self.corrupted = None, None
        self._t_start = self.clock.now()
        if not self._send("start"):
            raise DriveFault(link.failed)

    def _arm_hook(self) -> None:
        if not self._send("torque", 0.0):
            raise DriveFault(f"cannot arm: {self._link.failed}")

    def _disarm_hook(self) -> None:
        ok = self._send("torque", 0.0)
        ok = self._send("stop") and ok
        if not ok:
            raise DriveFault(f"could not command zero torque / stop: {self._link.failed}")

    def close(self) -> None:
        """Disarm and release; a disarm that cannot reach the box is not raised again here
        (the loop reported it in its shutdown errors)."""
        try:
            super().close()
        except DriveFault:
            pass

    def _close_hook(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()

    # -- I/O -------------------------------------------------------------------------
    def pump(self) -> int:
        """Take the states waiting on the socket (stamped now), at most READ_BYTES of them
        (128 states: a box that floods cannot hold the loop; one period's state is 32
        bytes); returns how many. Raises DriveFault for a lost connection or a corrupted
        packet."""
        link = self._link
        if self.corrupted is not None:
            raise DriveFault(self.corrupted)
        n = 0
        try:
            data = link.receive()
            if not data:
                return n
            now = self.clock.now()
            for st in self._stream.feed(data):
                self._on_state(st, now)
                n += 1
            return n
        except TcpLinkError as exc:
            raise DriveFault(str(exc)) from None
        except ServoDecodeError as exc:
            # the stream is not trusted any more, but the socket still takes commands: the
            # way out sends zero torque and `stop` on it
            self.corrupted = f"corrupted packet from the servo box at {link.endpoint}: {exc}"
            raise DriveFault(self.corrupted) from None

    def _on_state(self, st, now: float) -> None:
        cfg = self.config
        angle = cfg.sign * st.theta_rad - cfg.zero_offset_rad
        velocity = cfg.sign * st.dtheta_rad_s
        if abs(velocity) > cfg.max_velocity_rad_s or abs(angle) > cfg.max_angle_rad:
            raise ServoDecodeError(f"implausible state theta {st.theta_rad!r} rad, "
                                   f"dtheta {st.dtheta_rad_s!r} rad/s")
        self._stats["states_rx"] += 1
        self.last_box_t_us = st.t_us
        status = DriveStatus.ARMED if self._armed else DriveStatus.UNKNOWN
        self._sample = EncoderSample(now, angle, velocity, status)

    def wait_state(self, seen: int, until: float) -> int:
        """Read states as they arrive until more than `seen` have arrived in all or the
        clock reaches `until`; returns the count (`states_rx`). seen < 0: until `until`."""
        clock, link = self.clock, self._link
        while True:
            self.pump()
            n = self._stats["states_rx"]
            if 0 <= seen < n:
                return n
            left = until - clock.now()
            if left <= 0:
                return n
            try:
                link.wait_readable(left)
            except TcpLinkError as exc:
                raise DriveFault(str(exc)) from None

    def _read_hook(self) -> EncoderSample | None:
        self.pump()
        return self._sample

    def _write_hook(self, torque_nm: float) -> None:
        lim = self.config.torque_limit_nm
        limited = min(max(torque_nm, -lim), lim)
        if limited != torque_nm:
            self._stats["torque_clamped"] += 1
        if self._send("torque", self.config.sign * limited):
            self._stats["torque_writes"] += 1
        else:
            raise DriveFault(f"torque not sent: {self._link.failed}")

    def _send(self, cmd: str, torque_nm: float = 0.0) -> bool:
        try:
            self._link.send(encode_command(cmd, epoch_us(), torque_nm))
        except TcpLinkError:
            return False
        self._stats["commands_tx"] += 1
        return True

    # -- supervision -----------------------------------------------------------------
    def check(self, now: float) -> None:
        """DriveFault (one line) if the link failed or the box went silent."""
        self._require_open()
        link, cfg = self._link, self.config
        if link.failed or self.corrupted:
            raise DriveFault(link.failed or self.corrupted)
        s = self._sample
        if s is None:
            age = now - self._t_start
            if age >= cfg.first_state_timeout_s - _AGE_EPS_S:
                raise DriveFault(f"no state packet from the servo box at {cfg.endpoint} "
                                 f"{age * 1e3:.1f} ms after start")
            return
        age = now - s.t
        if age >= cfg.state_stale_s - _AGE_EPS_S:
            raise DriveFault(f"servo box silent: no state packet from {cfg.endpoint} for "
                             f"{age * 1e3:.2f} ms (limit {cfg.state_stale_s * 1e3:.2f} ms)")

    @property
    def states_rx(self) -> int:
        return self._stats["states_rx"]

    @property
    def stats(self) -> dict:
        out = dict(self._stats)
        link = self._link
        if link is not None:
            out.update(bytes_rx=link.bytes_rx, bytes_tx=link.bytes_tx, queued=link.queued)
        return out


class BoxPacedClock(MonotonicClock):
    """The loop's clock on a servo box: monotonic time, but `sleep_until(t)` returns on the
    first state packet that arrives in the tick's window [t - period_s, t + period_s]
    (each tick starts on a state of its own, at most a period before its deadline), or at
    t + period_s if none comes (the tick then runs on the old state and the staleness
    watchdogs judge it; `waits_timed_out` counts these). The deadline grid's phase
    against the box's is arbitrary, so a tick starts up to a period early (the loop
    records that as lateness 0); a box slower than the grid shows as lateness and, once
    it exceeds a period, as a skipped deadline; a faster one as states no tick took.
    Until a driver is attached and open it is a plain MonotonicClock."""

    def __init__(self, period_s: float = 0.0011) -> None:
        super().__init__()
        self.period_s = float(period_s)
        self.driver: ServoMotorDriver | None = None
        self._seen = 0
        self.waits_timed_out = 0

    def attach(self, driver: ServoMotorDriver) -> None:
        self.driver = driver

    def sleep_until(self, t: float) -> None:
        drv = self.driver
        if drv is None or not drv.is_open or drv._link is None or drv._link.failed or drv.corrupted:
            super().sleep_until(t)
            return
        p = self.period_s
        try:
            base = self._seen
            if self.now() < t - p:
                base = drv.wait_state(-1, t - p)     # read (and stamp) states up to the window
            n = drv.wait_state(base, t + p)
        except DriveFault:
            return       # the link failed: the tick's read raises it, the loop stops on it
        if n == base:
            self.waits_timed_out += 1
        self._seen = n


__all__ = ["BoxPacedClock", "ServoMotorConfig", "ServoMotorDriver", "epoch_us"]
