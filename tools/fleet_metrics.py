"""The metrics of a fleet run (`fleet_metrics`, the JSON of `bfly fleet`), from its recorded
series, events and the robots' exchange counters; `FleetResult` carries them. The same for
the lock-step fleet (`tools.fleet_sim`) and the process fleet of `bfly run` processes
(`tools.fleet_runs`).

Metrics (`fleet_metrics`, the JSON of `bfly fleet`)
---------------------------------------------------
The robots that *count* at a time are those live, on their orbit and with a contributing
status (ground truth, not any robot's view). Lateness relative to the active average:
rel_i = tau_i - mean(tau over counting robots); spread(t) = max_i |rel_i| (defined with >= 2
counting robots). Launch groups = the distinct launch times. For a group launched at L:
`t_on_orbit` = first time all of its robots count; its sync time is the first record time
after that from which spread < `sync_threshold_s` (0.02 s) holds until the next launch or
stop or the sync-off (or the end); t_sync = that time - L (None if it never does).
*Settling* after the last launch is at L_last + t_sync(L_last); `spread_after_last_launch_s`
= the max of spread(t) from then to the end or the sync-off (stops included: the rest must
stay synchronized).
`settling_time_s` = t_sync of the first group (from the initial spread).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.phase import convergence
from tools.fleet_plan import FleetSimConfig


# --------------------------------------------------------------------------- results
@dataclass
class FleetResult:
    """metrics: the JSON dict. series: t (K,), tau / h / u_sync (N, K) float (NaN = not
    live or no reference), counts (N, K) bool, status (N, K) int (PeerStatus, 0 = not live),
    n_active_peers (N, K) int (-1 = not live). events: launches/stops/kills/sync_off."""

    metrics: dict
    series: dict = field(repr=False)
    events: dict = field(default_factory=dict)


def relative_lateness(series: dict) -> tuple[np.ndarray, np.ndarray]:
    """(rel (N, K): tau_i - mean tau over the counting robots, NaN where i does not count;
    spread (K,): max_i |rel_i|, NaN with fewer than 2 counting robots)."""
    tau, counts = series["tau"], series["counts"]
    m = counts & np.isfinite(tau)
    n = m.sum(axis=0)
    mean = np.where(n > 0, np.where(m, tau, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    rel = np.where(m, tau - mean, np.nan)
    with np.errstate(invalid="ignore"):
        spread = np.where(n >= 2, np.nanmax(np.where(m, np.abs(rel), -np.inf), axis=0), np.nan)
    return rel, spread


def _first_stays_below(t, spread, t_from, t_until, thr) -> float | None:
    """First record time >= t_from from which spread < thr until t_until (NaN = fine)."""
    idx = np.nonzero((t >= t_from - 1e-9) & (t < t_until - 1e-9))[0]
    if idx.size == 0:
        return None
    # the one convergence definition (firmware_py.phase.convergence), band = thr, no hold:
    # the window ends at the next launch/stop
    sp = spread[idx]
    outside = np.where(np.isnan(sp) | (sp < thr), 0.0, np.inf)  # NaN: fewer than 2 robots count
    return convergence(t[idx], outside, band_s=0.0, hold_s=0.0)["t_converge_s"]


def _oscillation(t, rel, ids, t_from, t_until, thr) -> dict:
    """Sign changes (with +-thr hysteresis) and overshoot of rel_i in [t_from, t_until)."""
    sel = (t >= t_from) & (t < t_until)
    crossings, overshoot = 0, 0.0
    for i in ids:
        r = rel[i, sel]
        r = r[np.isfinite(r)]
        if r.size == 0:
            continue
        sign, first, n = 0, 0, 0
        for v in r:
            s = 1 if v > thr else -1 if v < -thr else 0
            if s and sign and s != sign:
                n += 1
            if s:
                sign = s
                first = first or s
        crossings = max(crossings, n)
        if first:
            opp = -first * r
            overshoot = max(overshoot, float(opp.max()) if opp.max() > 0 else 0.0)
    return {"zero_crossings_max": crossings, "overshoot_s": overshoot}


def active_timeline(series: dict) -> list:
    """[(t, [ids counting])] at every change of the counting set."""
    t, counts = series["t"], series["counts"]
    out, prev = [], None
    for k in range(t.size):
        ids = [int(i) for i in np.nonzero(counts[:, k])[0]]
        if ids != prev:
            out.append([round(float(t[k]), 4), ids])
            prev = ids
    return out


def aggregate_rejections(counters: dict[int, dict]) -> dict:
    """{"total", "by_reason", "by_robot"} from each robot's exchange counters."""
    by_reason: dict[str, int] = {}
    by_robot = {}
    for i, c in sorted(counters.items()):
        rej = {k.split(".", 1)[1]: v for k, v in c.items() if k.startswith("rejected.")}
        by_robot[str(i)] = rej
        for k, v in rej.items():
            by_reason[k] = by_reason.get(k, 0) + v
    return {"total": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
            "by_robot": by_robot,
            "accepted": {str(i): c.get("accepted", 0) for i, c in sorted(counters.items())},
            "flags": {str(i): {k: v for k, v in c.items() if k.startswith("flags.")}
                      for i, c in sorted(counters.items())}}


def _clock_metrics(cfg, series, events) -> dict:
    """clock scheme: per robot h = tau* - tau, time to the schedule; after sync off the
    range max_i tau_i - min_i tau_i at sync off and at the end and its mean growth rate."""
    t, h, tau = series["t"], series["h"], series["tau"]
    thr = cfg.sync_threshold_s
    off = events.get("sync_off_s")
    t_until = off if off is not None else math.inf
    out = {"t_sync_to_schedule_s": {}, "final_h_s": {}, "h_at_sync_off_s": {}}
    for i in range(tau.shape[0]):
        L = events["launches"].get(i)
        if L is None:
            continue
        hi = np.abs(h[i])
        ok = np.where(np.isfinite(hi), hi, np.inf)
        fin = np.nonzero(np.isfinite(h[i]))[0]
        # the window ends with the robot's record (the NaN after it is no data, not out of band)
        end = min(t_until, float(t[fin[-1]]) + 2e-9) if fin.size else t_until
        ts = _first_stays_below(t, ok, L, end, thr)
        out["t_sync_to_schedule_s"][str(i)] = None if ts is None else ts - L
        out["final_h_s"][str(i)] = float(h[i, fin[-1]]) if fin.size else None
        if off is not None:
            k = np.searchsorted(t, off)
            out["h_at_sync_off_s"][str(i)] = float(h[i, k]) if k < t.size and np.isfinite(h[i, k]) else None
    if off is not None:
        m = series["counts"] & np.isfinite(tau)
        rng = np.where(m, tau, -np.inf).max(axis=0) - np.where(m, tau, np.inf).min(axis=0)
        after = np.nonzero((t >= off) & (m.sum(axis=0) >= 2))[0]
        if after.size:
            r0, r1 = float(rng[after[0]]), float(rng[after[-1]])
            dur = float(t[after[-1]] - t[after[0]])
            out["range_at_sync_off_s"] = r0
            out["range_at_end_s"] = r1
            out["drift_rate_after_sync_off"] = (r1 - r0) / dur if dur > 0 else None
    return out


def _next_boundary(boundaries: list, t0: float) -> float:
    """The first launch/stop/sync-off time after t0 (inf if none)."""
    return min([b for b in boundaries if b > t0 + 1e-9], default=math.inf)


def _launch_group(g, t, counts, rel, spread, launches, boundaries, t_end, thr) -> dict:
    """The entry of the group launched at g in `t_sync_after_launch_s`: when all its
    robots count, when the fleet is synchronized from then on, and its oscillation."""
    ids = [i for i, v in launches.items() if round(v, 9) == g]
    nxt = _next_boundary(boundaries, g)
    live_ids = [i for i in ids if counts[i].any()]
    on = None
    if live_ids:
        both = np.all(counts[live_ids], axis=0) & (t < nxt)
        k = np.nonzero(both & (t >= g))[0]
        on = float(t[k[0]]) if k.size else None
    ts = _first_stays_below(t, spread, on, nxt, thr) if on is not None else None
    entry = {"t_launch_s": g, "robots": sorted(ids),
             "t_on_orbit_s": None if on is None else on - g,
             "t_sync_s": None if ts is None else ts - g,
             "window_s": (nxt if math.isfinite(nxt) else t_end) - g}
    if on is not None:
        entry.update(_oscillation(t, rel, range(rel.shape[0]), on,
                                  ts if ts is not None else nxt, thr))
    return entry


def _after_last_launch(syncs: list, t, spread, off) -> tuple:
    """(settling time after the last launch, max spread from then to the end or the sync
    off), each None if the last group never synchronizes."""
    last = syncs[-1] if syncs else None
    if last is None or last["t_sync_s"] is None:
        return None, None
    t_settle = last["t_launch_s"] + last["t_sync_s"]
    sel = (t >= t_settle) & np.isfinite(spread) & (t < (off if off is not None else math.inf))
    return t_settle, float(spread[sel].max()) if sel.any() else None


def _after_stop(te, t, spread, boundaries, thr) -> dict:
    """The entry of the stop or kill at te in `spread_after_stops`."""
    nxt = _next_boundary(boundaries, te)
    sel = (t >= te) & (t < nxt) & np.isfinite(spread)
    ts = _first_stays_below(t, spread, te, nxt, thr)
    return {"t_s": te, "max_spread_s": float(spread[sel].max()) if sel.any() else None,
            "t_sync_s": None if ts is None else ts - te}


def fleet_metrics(cfg: FleetSimConfig, series: dict, events: dict,
                  counters: dict[int, dict], extra: dict | None = None) -> dict:
    """The run's metrics (see the module docstring for every definition)."""
    t = series["t"]
    thr = cfg.sync_threshold_s
    rel, spread = relative_lateness(series)
    t_end = float(t[-1]) if t.size else 0.0
    launches = events["launches"]
    ends = sorted(set(events.get("stops", {}).values()) | set(events.get("kills", {}).values()))
    groups = sorted(set(round(v, 9) for v in launches.values()))
    off = events.get("sync_off_s")
    boundaries = sorted(set(groups) | set(ends) | ({off} if off is not None else set()))
    syncs = [_launch_group(g, t, series["counts"], rel, spread, launches, boundaries, t_end,
                           thr) for g in groups]
    t_settle, spread_after = _after_last_launch(syncs, t, spread, off)
    after_stops = [_after_stop(te, t, spread, boundaries, thr) for te in ends]
    m = {
        "scheme": cfg.scheme, "robots": cfg.robots, "duration_s": t_end,
        "sync_threshold_s": thr,
        "settling_definition": ("a launch group is synchronized from the first record time "
                                "after all its robots count from which max_i |tau_i - mean "
                                "tau| < sync_threshold_s holds until the next launch/stop; "
                                "settling after the last launch is at that time"),
        "settling_time_s": syncs[0]["t_sync_s"] if syncs else None,
        "t_sync_after_launch_s": syncs,
        "t_settled_after_last_launch_s": t_settle,
        "spread_after_last_launch_s": spread_after,
        "spread_after_stops": after_stops,
        "final_spread_s": float(spread[np.isfinite(spread)][-1]) if np.isfinite(spread).any() else None,
        "active_timeline": active_timeline(series),
        "rejected_messages": aggregate_rejections(counters),
        "events": {"launches": {str(k): v for k, v in sorted(launches.items())},
                   "stops": {str(k): v for k, v in sorted(events.get("stops", {}).items())},
                   "kills": {str(k): v for k, v in sorted(events.get("kills", {}).items())},
                   "sync_off_s": events.get("sync_off_s")},
        "spread_s": cfg.spread_s, "seed": cfg.seed,
    }
    if cfg.scheme == "clock":
        m["clock"] = _clock_metrics(cfg, series, events)
    if extra:
        m.update(extra)
    return m
