"""The process fleet's records merged into one `FleetResult`: the robot CSV's columns
(`CSV_COLUMNS`, written by `tools.fleet_robot`), each robot's CSV resampled onto one grid,
its JSON summary, and the times the others took to drop a robot that ended. The metrics
are `tools.fleet_metrics.fleet_metrics`."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from firmware_py.fleet_wire import PeerStatus
from firmware_py.laws import LawConfig, sync_torque_bound
from tools.fleet_metrics import FleetResult, fleet_metrics
from tools.fleet_plan import FleetSimConfig

#: the robot CSV's columns (written by `tools.fleet_robot`, one row per record_dt_s)
CSV_COLUMNS = ("t_s", "on_orbit", "status", "tau_s", "h_s", "s_s", "xi1_rad", "xi2_rad_s",
               "xi3_rad_s", "u_sync_nm", "nu", "ball_used", "ball_rejected", "active")


def read_robot_csv(path) -> dict:
    """A robot CSV as arrays: t_s, on_orbit, status, tau_s, h_s, u_sync_nm, nu (float,
    NaN where empty) and active (list of tuples of ids)."""
    cols = {k: [] for k in CSV_COLUMNS}
    try:
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                if row.get("active") is None:          # a torn last line (killed robot)
                    continue
                try:
                    vals = {k: float(row[k]) if row[k] != "" else math.nan
                            for k in CSV_COLUMNS[:-1]}
                except (TypeError, ValueError):
                    continue
                for k, v in vals.items():
                    cols[k].append(v)
                cols["active"].append(tuple(int(x) for x in row["active"].split(";") if x))
    except FileNotFoundError:
        pass
    out = {k: np.asarray(v, dtype=float) for k, v in cols.items() if k != "active"}
    out["active"] = cols["active"]
    return out


def _resample(d: dict, origin: float, grid):
    """One robot's CSV `d` (non-empty) on the grid (K,) s after `origin`: tau (linear in
    time), h, u_sync, status, counts (on its orbit, contributing), number of active peers
    (each from the last row at or before the grid time; NaN / 0 / -1 where it is not live
    or not on its orbit)."""
    t = d["t_s"] - origin
    j = np.searchsorted(t, grid, side="right") - 1        # last row at or before
    live = (j >= 0) & (grid <= t[-1] + 1e-9)
    jj = np.clip(j, 0, t.size - 1)
    on = live & (d["on_orbit"][jj] > 0) & np.isfinite(d["tau_s"][jj])
    ok = np.isfinite(d["tau_s"])
    tau = np.where(on, np.interp(grid, t[ok], d["tau_s"][ok]), np.nan) if ok.sum() >= 2 \
        else np.nan
    st = d["status"][jj].astype(int)
    contributing = np.isin(st, [int(s) for s in PeerStatus if s.contributing])
    return (tau, np.where(on, d["h_s"][jj], np.nan), np.where(on, d["u_sync_nm"][jj], np.nan),
            np.where(live, st, 0), on & contributing,
            np.where(live, [len(d["active"][k]) for k in jj], -1))


def merge_robot_records(cfg: FleetSimConfig, procs: dict, origin: float,
                        events: dict, table, law_cfg: LawConfig = LawConfig()) -> FleetResult:
    """Resample every robot's CSV onto one grid (record_dt_s from the origin) and compute
    the fleet metrics; adds per-robot summaries, exit codes and the kill dropout times.

    procs: robot id -> its process record (`.csv`, `.summary` paths, `.popen` ended)."""
    n = cfg.robots
    grid = np.arange(0.0, cfg.duration_s + 1e-9, cfg.record_dt_s)
    K = grid.size
    tau = np.full((n, K), np.nan)
    h = np.full((n, K), np.nan)
    u_sync = np.full((n, K), np.nan)
    counts = np.zeros((n, K), dtype=bool)
    status = np.zeros((n, K), dtype=np.int16)
    n_act = np.full((n, K), -1, dtype=np.int16)
    raw, summaries, counters, exit_codes = {}, {}, {}, {}
    for i, pr in procs.items():
        d = read_robot_csv(pr.csv)
        raw[i] = d
        exit_codes[str(i)] = pr.popen.returncode
        try:
            summaries[i] = json.loads(Path(pr.summary).read_text())
            counters[i] = summaries[i].get("counters", {})
        except (FileNotFoundError, json.JSONDecodeError):
            summaries[i] = None
            counters[i] = {}
        if d["t_s"].size == 0:
            continue
        tau[i], h[i], u_sync[i], status[i], counts[i], n_act[i] = _resample(d, origin, grid)
    series = {"t": grid, "tau": tau, "h": h, "u_sync": u_sync, "counts": counts,
              "status": status, "n_active_peers": n_act}
    law_k = max(law_cfg.k_late_s_per_rad, law_cfg.k_early_s_per_rad)
    extra = {
        "mode": "processes", "rate_hz": cfg.rate_hz,
        "exit_codes": exit_codes,
        "diverged": {str(i): (s or {}).get("diverged") for i, s in sorted(summaries.items())},
        "joins": {str(i): (s or {}).get("join") for i, s in sorted(summaries.items())},
        "max_abs_u_sync_nm": {str(i): (s or {}).get("max_abs_u_sync_nm")
                              for i, s in sorted(summaries.items())},
        "loop_timing": {str(i): ((s or {}).get("loop") or {}).get("timing")
                        for i, s in sorted(summaries.items())},
        "sync_torque_bound_nm": sync_torque_bound(table, law_k, law_cfg.rate_exponent),
        # CPU per robot process: its CPU time over its lifetime (includes start-up imports)
        "cpu_fraction_per_robot": {str(i): (round(s["cpu_s"] / s["wall_s"], 4) if s and s.get("wall_s") else None)
                                   for i, s in sorted(summaries.items())},
        "kill_dropout_s": dropout_times(raw, events.get("kills", {}), origin),
        "stop_dropout_s": dropout_times(raw, events.get("stops", {}), origin),
    }
    metrics = fleet_metrics(cfg, series, events, counters, extra)
    return FleetResult(metrics, series, events)


def dropout_times(raw: dict[int, dict], ends: dict[int, float], origin: float) -> dict:
    """For each ended robot j (at time te after origin) and each other robot i that had j
    in its active list before te: the time from te until i's first row without j
    ({str(j): {str(i): s or None}})."""
    out = {}
    for j, te in ends.items():
        row = {}
        for i, d in raw.items():
            if i == j or d["t_s"].size == 0:
                continue
            t = d["t_s"] - origin
            before = [k for k in range(t.size) if t[k] < te and j in d["active"][k]]
            if not before or t[-1] < te:          # never saw j, or ended before j did
                continue
            after = [k for k in range(t.size) if t[k] >= te and j not in d["active"][k]]
            row[str(i)] = float(t[after[0]] - te) if after else None
        out[str(j)] = row
    return out
