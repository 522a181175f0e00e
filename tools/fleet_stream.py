"""The lock-step fleet, watched live: real-time pacing and one telemetry stream per robot.

`FleetStreams` is the observer `tools.fleet_sim.run_fleet_lockstep` calls (launched /
tick / removed / close). With `pace_speed` it paces the simulation to the wall clock
(1.0 = real time; the lateness it publishes is how late each paced tick ran against the
wall clock), so `bfly monitor` shows the fleet as it would run on the rig:
`bfly fleet --lockstep --realtime`.

Each robot gets its own `firmware_py.stream.StreamHub` - its own Zenoh session - so a robot
the plan kills (`--kill`) drops its link as a killed robot process does: its liveliness
token vanishes without a goodbye. A clean stop, a divergence or the end of the run sends a
final message with the reason in words. Samples are the loop's stream columns built from
the robot's controller output, with its fleet view (active list, exchange counters) in
the status.
"""
from __future__ import annotations

import math
import time

from firmware_py.controller import FIELDS
from firmware_py.lifecycle import LifecycleState
from firmware_py.stream import StreamConfig, StreamHub

#: the row layout handed to the robots' streams (loop names, see firmware_py.stream)
COLUMNS = ("t_start_s", "state", "lateness_s", "torque_request_nm", "torque_cmd_nm", "clipped",
           "ball_quality") + FIELDS


class FleetStreams:
    """Observer of a lock-step fleet run. stream: StreamConfig (None: no streams, pacing
    only). fleet: the key space name. pace_speed: None = as fast as it goes."""

    def __init__(self, stream: StreamConfig | None, fleet: str, torque_limit_nm: float,
                 pace_speed: float | None = 1.0) -> None:
        self.cfg, self.fleet, self.lim = stream, fleet, float(torque_limit_nm)
        self.speed = pace_speed
        self.hubs: dict[int, StreamHub] = {}
        self._closing: list[StreamHub] = []     # streams of removed robots, still finishing
        self.sinks: dict = {}
        self._wall0: float | None = None
        self._late = 0.0
        self._t_now = 0.0
        self.behind_max_s = 0.0

    # -- observer hooks ---------------------------------------------------------------
    def launched(self, i: int, robot, t: float) -> None:
        if self.cfg is None or not self.cfg.enabled:
            return
        hub = StreamHub(self.cfg)
        ex = robot.ex

        def extra(t_last: float, ex=ex) -> dict:
            # the exchange's newest time, not the sample's: a view at an older time than
            # the messages it holds would count nobody
            return {"active": list(ex.active_peers(self._t_now)), **ex.counters()}

        self.sinks[i] = s = hub.robot(self.fleet, i, COLUMNS, extra=extra,
                                      torque_limit_nm=self.lim, rate_hz=None)
        s.status["timing_note"] = ("lock-step fleet paced to the wall clock: loop lateness is how "
                                   "far the simulation ran behind real time" if self.speed
                                   else "lock-step fleet, not paced: loop lateness is not measured")
        self.hubs[i] = hub.start()

    def tick(self, t: float, dt: float, robots: dict) -> None:
        """After every tick: pace, then hand each robot's sample to its stream if due."""
        self._t_now = t
        if self.speed is not None:
            self._pace(t + dt)
        for i, r in robots.items():
            s = self.sinks.get(i)
            if s is None or not s.due(t):
                continue
            f = getattr(r, "fields", None) or {}
            u = float(r.u)
            state = LifecycleState.ACTIVE if r.active else LifecycleState.ARMED
            row = (t, int(state), self._late, u, u, int(abs(u) >= self.lim - 1e-12), 1.0) + \
                tuple(float(f.get(n, math.nan)) for n in FIELDS)
            s.on_tick(row)

    def removed(self, i: int, robot, t: float, how: str, reason: str = "") -> None:
        """how: 'kill' (silence, the link drops), 'stop' or 'diverged' (a final message)."""
        s, hub = self.sinks.pop(i, None), self.hubs.pop(i, None)
        if s is None:
            return
        if how == "kill":
            s.end(final=False)
        else:
            s.end(final=True, reason=reason or how)
        hub.close(timeout_s=0.0)          # the stream thread finishes on its own
        self._closing.append(hub)

    def close(self, reason: str = "duration reached") -> None:
        for i in list(self.sinks):
            self.sinks[i].end(final=True, reason=reason)
        for hub in list(self.hubs.values()) + self._closing:
            hub.close()
        self.hubs.clear()
        self.sinks.clear()

    # -- pacing -----------------------------------------------------------------------
    def _pace(self, t_next: float) -> None:
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0 = now - t_next / self.speed
        target = self._wall0 + t_next / self.speed
        if target > now:
            time.sleep(target - now)
            self._late = max(0.0, time.monotonic() - target)
        else:
            self._late = now - target
            self.behind_max_s = max(self.behind_max_s, self._late)
