"""`bfly check`, the CAN part: interface, node, firmware, message rates, bus load, watchdog,
encoder sign. No torque: the drive stays idle, except for the watchdog probe, which asks
for closed loop at zero torque, stops talking and expects the drive to drop out by itself.

    CanProbe(lab, needs).run(ask) -> list[Check]

Each `Check` has a status (PASS / WARN / FAIL / SKIP), the measured value, and the fix in
the user's words (the drive setting to change, for firmware 0.5.x or 0.6.x as measured).
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field

from hal.can_bus import CanLink, CanLinkError
from hal.can_codec import (AxisState, CanDecodeError, ControlMode, ERROR_TABLES, InputMode,
                           default_codec, error_names, firmware_line)
from hal.interfaces import BackendUnavailable
from tools.preflight_drive import latched_verdict, socketcan_facts

TWO_PI = 2.0 * math.pi
#: bits/s that are still fine / the most we accept, as a fraction of the bitrate
LOAD_WARN, LOAD_FAIL = 0.5, 0.8
#: heartbeats per heartbeat timeout: below HB_FAIL one lost heartbeat stops the robot;
#: below HB_GOOD drive errors are seen late
HB_FAIL, HB_GOOD = 2.0, 4.0
#: the drive's watchdog PASSes if the drive dropped out within this (+ one heartbeat period,
#: the measurement's resolution) of the last command, s: the 0.1 s of docs/lab.md and 0.2 s
#: for this host's stalls
WATCHDOG_GOOD_S = 0.3


@dataclass
class Check:
    """One line of `bfly check`: name, status PASS/WARN/FAIL/SKIP, measured value, fix."""

    name: str
    status: str
    value: str
    fix: str = ""
    data: dict = field(default_factory=dict)

    def line(self) -> str:
        out = f"{self.status:<4}  {self.name:<16} {self.value}"
        return out + (f"\n      fix: {self.fix}" if self.fix else "")


@dataclass(frozen=True)
class Needs:
    """What the loop needs: rate_hz (tick rate), encoder_stale_s (encoder age limit)."""

    rate_hz: float = 500.0
    encoder_stale_s: float = 0.006


def frame_bits(dlc: int) -> int:
    """Bits on the wire of a standard-id data frame with `dlc` bytes, worst-case stuffing
    (44 + 8*dlc frame bits, 3 intermission, floor((34 + 8*dlc - 1) / 4) stuff bits)."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def odrive_setting(fw: str, what: str, value) -> str:
    """The odrivetool line that sets `what` on firmware line `fw`."""
    names = {"encoder": {"0.5": "axis0.config.can.encoder_rate_ms", "0.6": "axis0.config.can.encoder_msg_rate_ms"},
             "heartbeat": {"0.5": "axis0.config.can.heartbeat_rate_ms",
                           "0.6": "axis0.config.can.heartbeat_msg_rate_ms"},
             "node": {"0.5": "axis0.config.can.node_id", "0.6": "axis0.config.can.node_id"},
             "baud": {"0.5": "can.config.baud_rate", "0.6": "can.config.baud_rate"}}
    return f"odrv0.{names[what][fw]} = {value}"


SAVE = "then odrv0.save_configuration()"


class Traffic:
    """Frames heard in a listening window, per (node id, message name).

    Rates count the frames taken off the link after `warmup_s` (what was queued before the
    window started does not count) over the time from then to the last drain; for 50 frames
    or more, the median count per 0.1 s bin (a host that stalls and then delivers a burst
    moves a few bins, not the median)."""

    def __init__(self, warmup_s: float = 0.1) -> None:
        self.times: dict = collections.defaultdict(list)
        self.counted: collections.Counter = collections.Counter()
        self.bins: dict = collections.defaultdict(collections.Counter)
        self.last: dict = {}
        self.other = 0
        self.version: dict | None = None
        self._t0 = time.monotonic()
        self._t_warm = self._t0 + warmup_s
        self._t_end = self._t_warm

    def tick(self) -> None:
        """Called after each drain."""
        self._t_end = time.monotonic()

    def add(self, frame, t: float) -> None:
        key = (frame.node_id, frame.name)
        self.times[key].append(t)
        self.last[key] = frame.signals
        now = time.monotonic()
        if now >= self._t_warm:
            self.counted[key] += 1
            self.bins[key][int((now - self._t_warm) / self.BIN_S)] += 1

    @property
    def window_s(self) -> float:
        return max(self._t_end - self._t_warm, 1e-3)

    BIN_S = 0.1

    def rate_hz(self, node: int, name: str, window_s: float | None = None) -> float:
        key = (node, name)
        n_bins = int(self.window_s / self.BIN_S)
        if self.counted[key] < 50 or n_bins < 3:
            return self.counted[key] / self.window_s
        counts = sorted(self.bins[key].get(i, 0) for i in range(n_bins))
        return counts[len(counts) // 2] / self.BIN_S

    def max_gap_s(self, node: int, name: str) -> float | None:
        ts = self.times.get((node, name), [])
        return max((b - a for a, b in zip(ts, ts[1:])), default=None)

    def nodes(self) -> list[int]:
        return sorted({n for n, name in self.times if name in ("Heartbeat", "Get_Encoder_Estimates")})

    def total_rate_hz(self, window_s: float | None = None) -> float:
        return sum(self.counted.values()) / self.window_s


class CanProbe:
    """The CAN checks against the drive [motor] names on the bus [can] names."""

    def __init__(self, lab, needs: Needs, measure_s: float = 1.0, watchdog_wait_s: float = 1.5,
                 skip: tuple[str, ...] = ()) -> None:
        self.lab, self.needs = lab, needs
        self.measure_s, self.watchdog_wait_s, self.skip = measure_s, watchdog_wait_s, skip
        self.codec = default_codec()
        self.node = lab.motor.node_id
        self.link: CanLink | None = None
        self.last_cmd_t = 0.0                 #: monotonic time of the last command sent, s

    # -- traffic ---------------------------------------------------------------------
    def _send(self, name: str, signals: dict | None = None) -> bool:
        try:
            self.link.send(self.codec.encode_message(self.node, name, signals))
            return True
        except CanLinkError:
            return False

    def _request(self, name: str) -> None:
        try:
            self.link.send(self.codec.encode_request(self.node, name))
        except CanLinkError:
            pass

    def _pump(self, traffic: Traffic) -> None:
        for msg in self.link.drain():
            try:
                frame = self.codec.decode_message(msg)
            except CanDecodeError:
                traffic.other += 1
                continue
            if frame.is_request:
                continue
            ts = getattr(msg, "timestamp", 0.0) or time.time()
            traffic.add(frame, ts)
            if frame.name == "Get_Version" and frame.node_id == self.node:
                traffic.version = dict(frame.signals)
        traffic.tick()

    def listen(self, seconds: float, ask_version: bool = True) -> Traffic:
        traffic = Traffic()
        t_end = time.monotonic() + seconds
        asks = [0.0, 0.3, 0.6] if ask_version else []
        t0 = time.monotonic()
        self.link.request_status()
        if ask_version:
            self._request("Get_Error")        # the latched errors' detail (nothing is cleared)
        while time.monotonic() < t_end:
            if asks and time.monotonic() - t0 >= asks[0] and traffic.version is None:
                asks.pop(0)
                self._request("Get_Version")
            time.sleep(0.005)
            self._pump(traffic)
        self._pump(traffic)
        return traffic

    # -- the checks ------------------------------------------------------------------
    def _await_version(self, tr: Traffic, wait_s: float = 1.0) -> None:
        """No Get_Version answer in the window: ask again for up to wait_s (a loaded host
        or bus may answer late; a 0.5.x drive never does)."""
        t_end = time.monotonic() + wait_s
        next_ask = 0.0
        while tr.version is None and time.monotonic() < t_end:
            if time.monotonic() >= next_ask:
                self._request("Get_Version")
                next_ask = time.monotonic() + 0.25
            time.sleep(0.005)
            self._pump(tr)

    def interface(self) -> Check:
        can = self.lab.can
        where = f"{can.interface}:{can.channel}"
        fix_up = f"`ip link set {can.channel} up type can bitrate {can.bitrate_bit_s}`"
        if can.interface == "socketcan":
            facts = socketcan_facts(can.channel)
            if facts is not None and not facts.get("exists", True):
                return Check("can interface", "FAIL", f"{can.channel}: {facts['error']}",
                             f"plug the adapter in, then {fix_up}")
            if facts is not None and not facts["up"]:
                return Check("can interface", "FAIL", f"{can.channel} is down", fix_up, facts)
            if facts is not None and facts.get("bitrate") and facts["bitrate"] != can.bitrate_bit_s:
                return Check("can interface", "FAIL",
                             f"{can.channel} runs at {facts['bitrate']} bit/s, [can] bitrate_bit_s "
                             f"is {can.bitrate_bit_s}", f"`ip link set {can.channel} down`, then "
                             f"{fix_up} (and the drive: {odrive_setting('0.6', 'baud', can.bitrate_bit_s)})", facts)
        try:
            self.link = CanLink.open(can.bus_config())
        except (CanLinkError, BackendUnavailable, ValueError) as exc:
            fix = {"socketcan": f"check [can] channel; {fix_up}",
                   "slcan": "check [can] channel: the adapter's serial port (ls /dev/ttyACM* "
                            "/dev/ttyUSB*) or socket://127.0.0.1:PORT of `bfly sim-robot`"}
            return Check("can interface", "FAIL", f"cannot open {where}: {exc}",
                         fix.get(can.interface, "check [can] interface and channel"))
        told = {"socketcan": "state and bitrate from `ip -details link`",
                "slcan": f"adapter opened at {can.bitrate_bit_s} bit/s (S command); state from its F flags",
                "virtual": "in-process virtual bus"}.get(can.interface, "")
        return Check("can interface", "PASS", f"{where} open ({told})")

    def bus_state(self) -> Check:
        st = self.link.bus_state
        if self.link.bus_fault:
            return Check("can state", "FAIL", self.link.bus_fault.split(". The robot")[0],
                         self.link.bus_fault.split("Recover: ")[-1])
        if st is None:
            return Check("can state", "PASS", "no error reported (error-active)")
        status = "PASS" if st.value == "error-active" else "WARN"
        return Check("can state", status, st.value,
                     "" if status == "PASS" else "bus errors: check termination and wiring")

    def node_answers(self, tr: Traffic) -> Check:
        n = self.node
        hb = len(tr.times.get((n, "Heartbeat"), []))
        enc = len(tr.times.get((n, "Get_Encoder_Estimates"), []))
        if hb or enc:
            return Check("drive node", "PASS", f"node {n}: {hb} heartbeats, {enc} encoder frames "
                         f"in {self.measure_s:g} s")
        others = tr.nodes()
        if others:
            return Check("drive node", "FAIL", f"nothing from node {n}; heard node(s) {others}",
                         f"set [motor] node_id = {others[0]} (or --node-id {others[0]}), or on the "
                         f"drive {odrive_setting('0.6', 'node', n)}, {SAVE}")
        heard = sum(len(v) for v in tr.times.values()) + tr.other
        return Check("drive node", "FAIL", f"the drive never answered: {heard} frames in "
                     f"{self.measure_s:g} s", "power the drive; check CAN H/L wiring, 120 ohm "
                     f"termination, the bitrate on both sides ([can] bitrate_bit_s = "
                     f"{self.lab.can.bitrate_bit_s}; on the drive "
                     f"{odrive_setting('0.6', 'baud', self.lab.can.bitrate_bit_s)}) "
                     "and that CAN Simple is the drive's protocol")

    def firmware(self, tr: Traffic) -> tuple[Check, str]:
        want = self.lab.motor.firmware
        v = tr.version
        if v is not None:
            text = f"{v['Fw_Version_Major']}.{v['Fw_Version_Minor']}.{v['Fw_Version_Revision']}"
            fw = firmware_line(v["Fw_Version_Major"], v["Fw_Version_Minor"])
            value = f"firmware {text} (hardware {v['Hw_Version_Major']}.{v['Hw_Version_Minor']}): {fw} error bits"
        else:
            fw, value = "0.5", "no answer to Get_Version (0.5.x has none): 0.5.x error bits"
            if self.link.failed:
                value += f" (but sending failed: {self.link.failed})"
        if fw != want:
            return Check("firmware", "FAIL", f"{value}; [motor] firmware = \"{want}\"",
                         f"set [motor] firmware = \"{fw}\" (or --firmware {fw}): the error bits "
                         "are named from that table"), fw
        return Check("firmware", "PASS", value, data={"firmware": fw}), fw

    def heartbeat_rate(self, tr: Traffic, fw: str) -> Check:
        timeout = self.lab.motor.heartbeat_timeout_s
        r = tr.rate_hz(self.node, "Heartbeat", self.measure_s)
        need, good = HB_FAIL / timeout, HB_GOOD / timeout
        value = f"{r:.1f} Hz (the loop stops after {timeout * 1e3:.0f} ms without one; drive errors " \
                f"are seen up to {1e3 / max(r, 1e-9):.0f} ms late)"
        fix = f"on the drive {odrive_setting(fw, 'heartbeat', 20)}, {SAVE}"
        if r < need:
            return Check("heartbeat rate", "FAIL", value + f"; needs >= {need:.1f} Hz", fix)
        if r < good:
            return Check("heartbeat rate", "WARN", value + f"; {good:.1f} Hz or more advised", fix)
        return Check("heartbeat rate", "PASS", value)

    def encoder_rate(self, tr: Traffic, fw: str) -> Check:
        r = tr.rate_hz(self.node, "Get_Encoder_Estimates", self.measure_s)
        nd = self.needs
        hard = 2.0 / nd.encoder_stale_s
        gap = tr.max_gap_s(self.node, "Get_Encoder_Estimates")
        value = (f"encoder rate {r:.0f} Hz (every {1e3 / max(r, 1e-9):.1f} ms"
                 f"{'' if gap is None else f', longest gap {gap * 1e3:.1f} ms'}); the loop at "
                 f"{nd.rate_hz:g} Hz stops on a sample older than {nd.encoder_stale_s * 1e3:.1f} ms")
        ms = max(1, int(1000.0 / max(nd.rate_hz * 2, 1)))
        fix = f"on the drive {odrive_setting(fw, 'encoder', ms)} ({1000 // ms} Hz), {SAVE}"
        if r < hard:
            return Check("encoder rate", "FAIL", value + f"; needs >= {nd.rate_hz:g} Hz", fix)
        if r < 0.95 * nd.rate_hz:
            return Check("encoder rate", "WARN", value + f"; {nd.rate_hz:g} Hz or more advised", fix)
        return Check("encoder rate", "PASS", value)

    def bus_load(self, tr: Traffic) -> Check:
        bitrate = self.lab.can.bitrate_bit_s
        heard = tr.total_rate_hz(self.measure_s)
        ours = self.needs.rate_hz + 2 * 10.0          # torque frames + Get_Error probes (10 Hz)
        bits = (heard + ours) * frame_bits(8)
        load = bits / bitrate
        value = (f"{bits / 1e3:.0f} kbit/s = {100 * load:.0f} % of {bitrate / 1e3:g} kbit/s "
                 f"({heard:.0f} frames/s heard + {ours:.0f}/s the loop sends; worst-case bit stuffing)")
        better = 1_000_000 if bitrate < 1_000_000 else bitrate
        ch = self.lab.can.channel
        host = (f"`ip link set {ch} down && ip link set {ch} up type can bitrate {better}` and "
                if self.lab.can.interface == "socketcan" else "")
        fix = (f"raise the bitrate on both sides: drive {odrive_setting('0.6', 'baud', better)}, {SAVE}; "
               f"host {host}[can] bitrate_bit_s = {better}")
        if load > LOAD_FAIL:
            return Check("bus load", "FAIL", value + f"; more than {100 * LOAD_FAIL:.0f} % leaves no "
                         "room for retransmissions", fix)
        if load > LOAD_WARN:
            return Check("bus load", "WARN", value, fix)
        return Check("bus load", "PASS", value)

    def _wait_state(self, tr: Traffic, until, timeout_s: float,
                    feed_s: float | None = None) -> float | None:
        """Pump until until(heartbeat signals) holds; the time it did (monotonic) or None.
        feed_s: send zero torque at least this often meanwhile (keeps the drive's watchdog
        fed while a slow heartbeat is awaited); self.last_cmd_t is the last send's time."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            time.sleep(0.005)
            if feed_s is not None and time.monotonic() - self.last_cmd_t >= feed_s:
                self._send("Set_Input_Torque", {"Input_Torque": 0.0})
                self.last_cmd_t = time.monotonic()
            self._pump(tr)
            hb = tr.last.get((self.node, "Heartbeat"))
            if hb is not None and until(hb):
                return time.monotonic()
        return None

    def _idle(self, clear: bool = False) -> None:
        """Zero torque, IDLE; clear=True also Clear_Errors (only after the watchdog probe,
        which latched WATCHDOG_TIMER_EXPIRED itself: errors found are never cleared)."""
        self._send("Set_Input_Torque", {"Input_Torque": 0.0})
        self._send("Set_Axis_State", {"Axis_Requested_State": AxisState.IDLE})
        if clear:
            self._send("Clear_Errors", {"Identify": 0})

    def drive_errors(self, tr: Traffic, fw: str) -> Check:
        """What the drive has latched, read before anything is cleared (`latched_verdict`)."""
        hb = tr.last.get((self.node, "Heartbeat"), {})
        status, value, fix, bits = latched_verdict(
            int(hb.get("Axis_Error", 0)), tr.last.get((self.node, "Get_Error")), fw)
        return Check("drive errors", status, value, fix, data={"bits": bits})

    def watchdog(self, fw: str, hb_rate_hz: float) -> Check:
        """Closed loop at zero torque, then silence: the drive must drop out by itself."""
        bit = int(ERROR_TABLES[fw].WATCHDOG_TIMER_EXPIRED)
        fix = ("on the drive odrv0.axis0.config.enable_watchdog = True and "
               f"odrv0.axis0.config.watchdog_timeout = 0.1 (s), {SAVE}")
        hb_wait = max(1.0, 3.0 / max(hb_rate_hz, 0.1))
        tr = Traffic()
        self._send("Clear_Errors", {"Identify": 0})
        self.last_cmd_t = t_cmd = time.monotonic()
        try:
            armed = None
            t_end = time.monotonic() + 3.0 * hb_wait    # retried: a loaded host may lose one
            while armed is None and time.monotonic() < t_end:
                # a request may be lost on a loaded bus or host: ask again (idempotent)
                self._send("Set_Controller_Mode", {"Control_Mode": ControlMode.TORQUE_CONTROL,
                                                   "Input_Mode": InputMode.PASSTHROUGH})
                self._send("Set_Input_Torque", {"Input_Torque": 0.0})
                self.last_cmd_t = time.monotonic()
                self._send("Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
                # fed meanwhile: with a watchdog faster than the heartbeat the drive would
                # otherwise drop out (and latch) before a heartbeat could show it armed
                armed = self._wait_state(
                    tr, lambda hb: hb["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL,
                    min(max(0.25, 1.5 / max(hb_rate_hz, 0.1)), max(t_end - time.monotonic(), 0.0)),
                    feed_s=0.02)
            t_cmd = self.last_cmd_t
            if armed is None:
                hb = tr.last.get((self.node, "Heartbeat"), {})
                return Check("drive watchdog", "WARN", "not probed: the drive did not enter closed "
                             f"loop at zero torque (state {hb.get('Axis_State')}, error "
                             f"{error_names(hb.get('Axis_Error', 0), fw)})",
                             "calibrate the drive (odrv0.axis0.requested_state = "
                             "AXIS_STATE_FULL_CALIBRATION_SEQUENCE), then check again; " + fix)
            out = self._wait_state(tr, lambda hb: hb["Axis_State"] != AxisState.CLOSED_LOOP_CONTROL,
                                   self.watchdog_wait_s + hb_wait)
        finally:
            self._idle(clear=True)
        hb = tr.last.get((self.node, "Heartbeat"), {})
        if out is None:
            return Check("drive watchdog", "WARN", f"off: still in closed loop {self.watchdog_wait_s:g} s "
                         "after the last command - a drive cut off from bfly (cable, crash) keeps "
                         "its last torque", fix)
        err = int(hb.get("Axis_Error", 0))
        took = out - t_cmd
        value = (f"the drive left closed loop {1e3 * took:.0f} ms after the last command "
                 f"({error_names(err, fw)})")
        if not err & bit:
            return Check("drive watchdog", "WARN", value + ", not by its watchdog", fix)
        good = WATCHDOG_GOOD_S + 1.0 / max(hb_rate_hz, 0.1)
        if took > good:
            return Check("drive watchdog", "WARN", value + f": slower than {good * 1e3:.0f} ms "
                         f"({WATCHDOG_GOOD_S:g} s + a heartbeat period) - a cut-off drive keeps "
                         "its last torque that long", fix)
        return Check("drive watchdog", "PASS", value)

    def _angle(self) -> float | None:
        tr = self.listen(0.15, ask_version=False)
        sig = tr.last.get((self.node, "Get_Encoder_Estimates"))
        if sig is None:
            return None
        m = self.lab.motor
        return m.sign * TWO_PI * sig["Pos_Estimate"] / m.gear_ratio - m.zero_offset_rad

    def encoder_sign(self, ask) -> Check:
        """Interactive: the user turns the frame the positive way (docs/lab.md)."""
        if ask is None:
            return Check("encoder sign", "SKIP", "needs a person at the rig (--non-interactive)")
        a0 = self._angle()
        reply = ask("Turn the frame by hand about a quarter turn in the positive direction "
                    "(docs/lab.md, 'Zeroing'), hold it, press Enter (s + Enter: skip) ")
        if reply.strip().lower().startswith("s"):
            return Check("encoder sign", "SKIP", "skipped at the rig")
        a1 = self._angle()
        if a0 is None or a1 is None:
            return Check("encoder sign", "FAIL", "no encoder frames to compare", "see 'drive node'")
        d = a1 - a0
        sign = self.lab.motor.sign
        if d > 0.2:
            return Check("encoder sign", "PASS", f"{d:+.2f} rad for a positive turn")
        if d < -0.2:
            return Check("encoder sign", "FAIL", f"{d:+.2f} rad for a positive turn",
                         f"set [motor] sign = {-sign} (or --motor-sign {-sign})")
        return Check("encoder sign", "WARN", f"the frame angle changed by {d:+.2f} rad only",
                     "turn further (about 1.5 rad) and run the check again")

    def run(self, ask=None) -> list[Check]:
        """Every CAN check in order; the link is closed at the end, the drive left idle."""
        out = [self.interface()]
        if out[0].status == "FAIL" or self.link is None:
            return out + [Check(n, "SKIP", "no CAN bus") for n in _LATER]
        try:
            tr = self.listen(self.measure_s)
            out.append(self.bus_state())
            node = self.node_answers(tr)
            out.append(node)
            if node.status == "FAIL":
                out.append(self.bus_load(tr))
                return out + [Check(n, "SKIP", "the drive does not answer") for n in _LATER[2:]
                              if n != "bus load"]
            self._await_version(tr)
            fw_check, fw = self.firmware(tr)
            errors = self.drive_errors(tr, fw)
            out += [fw_check, errors, self.heartbeat_rate(tr, fw), self.encoder_rate(tr, fw),
                    self.bus_load(tr)]
            hb = tr.rate_hz(self.node, "Heartbeat", self.measure_s)
            if "watchdog" in self.skip:
                out.append(Check("drive watchdog", "SKIP", "--skip watchdog"))
            elif errors.status == "FAIL":      # probing would clear what it found
                out.append(Check("drive watchdog", "SKIP", "the drive has latched errors (see "
                                 "'drive errors'); not probed, nothing cleared"))
            else:
                out.append(self.watchdog(fw, hb))
            from tools.preflight_measure import drive_measurements
            out.append(Check("drive measures", *drive_measurements(self, fw)))
            out.append(Check("encoder sign", "SKIP", "--skip sign") if "sign" in self.skip
                       else self.encoder_sign(ask))
        finally:
            try:
                self._idle()
            finally:
                self.link.close()
        return out


_LATER = ("can state", "drive node", "firmware", "drive errors", "heartbeat rate", "encoder rate", "bus load",
          "drive watchdog", "drive measures", "encoder sign")
