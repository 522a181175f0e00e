"""One robot process of the real-time fleet (`tools.fleet_proc`): ``python -m tools.fleet_robot``.

Robot (`robot_main`): the robot's own controller in the production loop
(`firmware_py.loop.ControlLoop` on `MonotonicClock`) against its own simulated robot
(`ButterflyPlant` behind `sim_hal.direct_drive.DirectDrive` + `DirectBallSensor`, stepped by
elapsed real time), with its `FleetAgent` / `FleetController` (`firmware_py.fleet_agent`)
on a `ZenohFleet` node:
peer mode, listening on its own ``tcp/127.0.0.1:PORT`` and connecting to the robots launched
before it (gossip completes the mesh over those links), multicast scouting off. Each tick
it publishes its tau (rate-limited to 60 Hz by the exchange).

Every robot writes a compact CSV (every `record_dt_s`, flushed every 0.25 s, so a killed
robot leaves what it had): ``t_s`` (monotonic, shared by all processes on this machine),
``on_orbit``, ``status`` (PeerStatus), ``tau_s``, ``h_s``, ``s_s`` (the sliding variable),
``xi1_rad`` / ``xi2_rad_s`` / ``xi3_rad_s``, ``u_sync_nm``, ``nu``,
``ball_used`` / ``ball_rejected`` (estimator counts), ``active`` (its active peer ids,
``;``-separated); and at a clean exit a JSON summary (loop
result, exchange counters, how its count was settled, max |u_sync|).

With a `StreamConfig` (`bfly fleet` streams by default) each robot also publishes its live
telemetry stream (`firmware_py.stream`) for `bfly monitor`, with its active list and
exchange counters in the status.
"""
from __future__ import annotations

import argparse
import csv
import gc
import json
import math
import os
import sys
import time

from firmware_py.controller import Controller
from firmware_py.fleet_agent import FleetAgent, FleetController, fleet_config
from firmware_py.fleet_auth import load_fleet_key
from firmware_py.fleet_wire import PeerStatus
from firmware_py.fleet_zenoh import ZenohFleet
from firmware_py.laws import LawConfig
from firmware_py.lifecycle import ExitCode
from firmware_py.loop import ControlLoop, LoopConfig
from firmware_py.loop_telemetry import telemetry_columns
from gains.models.butterfly import ButterflyParams
from gains.table import GainTable
from hal.interfaces import MonotonicClock
from sim_hal.orbit import held_on_orbit
from sim_hal.plant import PlantConfig
from tools.fleet_records import CSV_COLUMNS
from tools.wiring import direct_parts


class _Recorder:
    """The robot's compact CSV: one row per record_dt_s of ticks, flushed every 0.25 s."""

    def __init__(self, path: str, record_dt_s: float) -> None:
        self.fh = open(path, "w", newline="")
        self.w = csv.writer(self.fh)
        self.w.writerow(CSV_COLUMNS)
        self.fh.flush()
        self.dt = record_dt_s
        self.next_t = -math.inf
        self.next_flush = -math.inf

    def maybe(self, t: float, agent: FleetAgent, exchange) -> None:
        if t < self.next_t:
            return
        self.next_t = t + self.dt
        tau, h, _ = agent.current()
        last = agent.ctl.last
        xi = ("", "", "") if last is None else tuple(f"{v:.6g}" for v in last[0].xi)
        self.w.writerow([f"{t:.6f}", int(agent.on_orbit), int(agent.status),
                         "" if tau is None else f"{tau:.6f}", "" if h is None else f"{h:.6f}",
                         "" if last is None or h is None else f"{last[1].s:.6g}", *xi,
                         "" if last is None else f"{last[1].u_sync:.6g}",
                         agent.ctl.tracker.counter.nu, agent.ctl.estimator.ball_used,
                         agent.ctl.estimator.rejected,
                         ";".join(map(str, exchange.active_peers(t)))])
        if t >= self.next_flush:
            self.fh.flush()
            self.next_flush = t + 0.25

    def close(self) -> None:
        self.fh.flush()
        self.fh.close()


def _robot_args(argv):
    p = argparse.ArgumentParser(prog="python -m tools.fleet_robot",
                                description="One fleet robot: controller + simulated robot "
                                            "in real time, self-times over Zenoh (loopback).")
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", type=int, required=True, dest="robot_id")
    p.add_argument("--scheme", required=True, choices=["clock", "ring", "average"])
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--rate", type=float, default=200.0, help="control rate, Hz")
    p.add_argument("--camera-rate", type=float, default=100.0, help="ball sensor rate, Hz")
    p.add_argument("--publish-rate", type=float, default=60.0)
    p.add_argument("--origin", type=float, required=True,
                   help="monotonic time of the shared schedule origin (clock scheme), s")
    p.add_argument("--tau0", type=float, help="initial self-time (ring/average), s")
    p.add_argument("--h0", type=float, help="initial lateness on the schedule (clock), s")
    p.add_argument("--inertia-error", type=float, default=0.0)
    p.add_argument("--friction", action="store_true")
    p.add_argument("--duration", type=float, default=60.0, help="safety cap on run time, s")
    p.add_argument("--sync-off-at", type=float, default=math.inf,
                   help="monotonic time at which the sync term goes off, s")
    p.add_argument("--join-wait", type=float, default=1.0)
    p.add_argument("--record-dt", type=float, default=0.02)
    p.add_argument("--law-json", default="{}", help="LawConfig fields as JSON")
    p.add_argument("--no-gc-freeze", action="store_true",
                   help="do not gc.freeze() the start-up objects before the loop")
    p.add_argument("--csv", required=True)
    p.add_argument("--summary", required=True)
    p.add_argument("--stream-connect", nargs="+", default=[], dest="stream_connect",
                   help="publish the live telemetry stream to these endpoints (bfly monitor)")
    p.add_argument("--stream-rate", type=float, default=50.0, dest="stream_rate")
    p.add_argument("--fleet-key", metavar="FILE", dest="fleet_key",
                   help="the fleet key (mode 0600): authenticated self-times")
    return p.parse_args(argv)


def _open_stream(a, node, clock, columns, torque_limit_nm: float):
    """(hub, sink) of the robot's live stream (None, None without --stream-connect); the
    status carries its fleet view: active list and exchange counters."""
    if not a.stream_connect:
        return None, None
    from firmware_py.stream import StreamConfig, StreamHub
    hub = StreamHub(StreamConfig(rate_hz=a.stream_rate, connect_endpoints=tuple(a.stream_connect)))
    sink = hub.robot(a.fleet, a.robot_id, columns, torque_limit_nm=torque_limit_nm, rate_hz=a.rate,
                     extra=lambda t: {"active": list(node.active_peers(clock.now())),
                                      **node.counters()})
    return hub.start(), sink


def robot_main(argv=None) -> int:
    """One robot process (see the module docstring). Prints "ready" when its session is
    open. Exit status: 0 normal end, 143 after SIGTERM, the loop's ExitCode otherwise,
    2 on bad arguments."""
    a = _robot_args(sys.argv[1:] if argv is None else argv)
    try:
        law_cfg, fcfg, key = _checked_settings(a)
    except (ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    clock = MonotonicClock()
    table = GainTable.default()
    params = ButterflyParams()
    rec = _Recorder(a.csv, a.record_dt)
    summary: dict = {"robot_id": a.robot_id, "pid": os.getpid(), "t_process_start_s": clock.now()}
    node = ZenohFleet(fcfg, clock, key=key)
    try:
        with node:
            print("ready", flush=True)
            t_start = clock.now()
            tau0 = a.tau0 if a.tau0 is not None else (t_start - a.origin) - a.h0
            # held on its orbit (the lab's launch) until the controller's first torque, as
            # `bfly run` does: the set-up below (the stream's session, gc) takes 10-300 ms on
            # a loaded host, and a free plant would fall off its unstable orbit meanwhile
            plant, theta0, nu0 = held_on_orbit(table, params, PlantConfig(
                friction=a.friction, inertia_error=a.inertia_error), tau0)
            agent = FleetAgent(a.scheme, a.robot_id, node, schedule_origin_s=a.origin,
                               join_wait_s=a.join_wait)
            ctl = Controller(table, law_cfg, params=params, nu0=nu0, reference=agent)
            wrapped = FleetController(ctl, agent, a.sync_off_at,
                                      on_tick=lambda t, fc: rec.maybe(t, agent, node))
            loop_cfg = LoopConfig(rate_hz=a.rate, duration_s=a.duration,
                                  torque_limit_nm=law_cfg.torque_limit_nm)
            if not a.no_gc_freeze:
                # everything allocated so far (modules, numpy, zenoh, the table) is never
                # garbage: keep the collector from scanning it in the loop (a full pass
                # over it takes ~5-20 ms on this machine)
                gc.collect()
                gc.freeze()
            res = _run_loop(a, plant, clock, wrapped, loop_cfg, node, summary)
            tau, _, _ = agent.current()
            if tau is not None:
                node.publish(clock.now(), tau, PeerStatus.STOPPING, force=True)
            summary.update({"t_start_s": t_start, "tau0_s": tau0, "theta0_rad": theta0,
                            "nu0": nu0, **_end_summary(res, wrapped, agent, ctl, node)})
    finally:
        rec.close()
    summary["cpu_s"] = time.process_time()
    summary["wall_s"] = clock.now() - summary["t_process_start_s"]
    with open(a.summary, "w") as fh:
        json.dump(summary, fh, indent=1, default=str)
    code = int(res.exit_code)
    return 0 if code == int(ExitCode.OK) else code


def _checked_settings(a):
    """(LawConfig, FleetConfig, fleet key or None) from the arguments; ValueError or
    TypeError if they do not make one."""
    law_cfg = LawConfig(**json.loads(a.law_json))
    fcfg = fleet_config(a.fleet, a.robot_id, a.publish_rate, a.listen, tuple(a.connect))
    key = load_fleet_key(a.fleet_key) if a.fleet_key else None
    if (a.tau0 is None) == (a.h0 is None):
        raise ValueError("give exactly one of --tau0 (ring/average) or --h0 (clock)")
    return law_cfg, fcfg, key


def _run_loop(a, plant, clock, wrapped, loop_cfg, node, summary: dict):
    """The production loop against the simulated robot (drive, ball sensor, live stream,
    each closed on every path out); returns its LoopResult. A drive that fails to close
    is reported in summary["drive_close_error"]."""
    drive, ball = direct_parts(plant, clock, camera_rate_hz=a.camera_rate)
    drive.open()
    try:
        ball.open()
        try:
            hub, sink = _open_stream(a, node, clock, telemetry_columns(wrapped),
                                     loop_cfg.torque_limit_nm)
            try:
                return ControlLoop(drive, ball, clock, wrapped, loop_cfg, sink=sink).run()
            finally:
                if hub is not None:
                    hub.close()
        finally:
            ball.close()
    finally:
        summary["drive_close_error"] = _close_quietly(drive)


def _end_summary(res, wrapped, agent, ctl, node) -> dict:
    """What the robot's JSON summary reports after its loop ended."""
    return {
        "t_on_orbit_s": wrapped.t_on_orbit, "loop": res.summary(),
        "diverged": None if res.exit_code in (ExitCode.OK, ExitCode.TERMINATED,
                                              ExitCode.INTERRUPTED) else res.stop_reason,
        "join": agent.join, "final_status": agent.status.name,
        "max_abs_u_sync_nm": wrapped.max_abs_u_sync,
        "estimator": {"ball_used": ctl.estimator.ball_used,
                      "ball_rejected": ctl.estimator.rejected,
                      "ball_lost": ctl.estimator.ball_lost},
        "counters": node.counters()}


def _close_quietly(drive) -> str | None:
    """Close the simulated drive; return (not raise) an error. DirectDrive's disarm/close
    integrate the plant up to now, which raises BallOff again once the ball has left the
    rim (the loop already stopped on it); the drive ends closed and disarmed anyway."""
    try:
        drive.close()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def main(argv=None) -> int:
    """``python -m tools.fleet_robot ...`` (one robot process)."""
    return robot_main(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
