"""The run-time estimator replayed over a recorded run: what it would have estimated.

`replay_estimator(seg, params, table, est_cfg)` feeds the production `StateEstimator` and
`PhaseTracker` (`firmware_py`) the run's ticks in order: the encoder sample of each tick,
the newest camera sample exposed at or before it (a recording keeps the exposure time, not
the arrival - except bfly telemetry, whose reader keeps each sample's arrival tick: there
the estimator sees it when the loop did; else delay_s after its exposure, default 0) and the
torque applied over the previous tick. It returns the ball innovations (camera minus
prediction at the exposure time), the samples used and rejected, and the phase theta,
period nu, self-time tau and lateness h = t_ref - tau along the run, with t_ref the
recorded reference where bfly telemetry has it (then h is compared with the lateness the
run itself estimated: `vs_recorded`), else the run's own clock (for a lab log, whose t
starts at 0, h's changes are what count).
"""
from __future__ import annotations

import math

import numpy as np


def _ball_sample(seg, j: int):
    from hal.interfaces import BallSample
    x, y, v = float(seg.cam_x_m[j]), float(seg.cam_y_m[j]), float(seg.cam_varphi_rad[j])
    if math.isfinite(x) and math.isfinite(y):
        return BallSample(float(seg.cam_t_s[j]), x, y, 1.0, None)
    return BallSample(float(seg.cam_t_s[j]), math.nan, math.nan, 1.0, v)


def _estimator(params, table, est_cfg):
    """The production StateEstimator as `firmware_py.controller.Controller` builds it."""
    from firmware_py.estimate import StateEstimator
    from gains.models.butterfly import Butterfly
    from gains.models.butterfly_fast import FastButterfly
    from gains.table import IDX
    fm = FastButterfly(Butterfly(params), viscous_nms=(est_cfg.frame_viscous_nms, 0.0),
                       coulomb_nm=(est_cfg.frame_coulomb_nm, 0.0))
    est = StateEstimator(fm, est_cfg)
    iv = IDX["x_star_3"]
    est.dphi_prior = lambda ph: float(table.lookup(ph)[iv])
    return est


def _vs_recorded(h, ticks, hr, n_ticks: int):
    """RMS / max of the replayed h minus the recorded h at the same ticks, or None."""
    if hr is None or len(hr) != n_ticks or not len(h):
        return None
    d = h - hr[ticks]
    d = d[np.isfinite(d)]
    if not len(d):
        return None
    return {"h_minus_recorded_rms_s": float(np.sqrt(np.mean(d * d))),
            "h_minus_recorded_max_s": float(np.max(np.abs(d))), "n_compared": len(d)}


def replay_estimator(seg, params, table, est_cfg, offset_rad: float = 0.0,
                     delay_s: float = 0.0, every_s: float = 0.01, max_s: float = math.inf) -> dict:
    """The estimator over one segment (module docstring; its first max_s): a JSON-able dict
    with the innovation RMS / max (rad), counts, and the series t, theta, nu, tau, h (every
    every_s)."""
    from firmware_py.phase import PhaseTracker
    from hal.interfaces import EncoderSample
    est = _estimator(params, table, est_cfg)
    tracker = PhaseTracker(table)
    t, th, dth, u = seg.t_s, seg.vartheta_rad + offset_rad, seg.dvartheta_rad_s, seg.torque_nm
    arrival = seg.meta.get("cam_arrival_t_s")
    tc = arrival if arrival is not None and len(arrival) == len(seg.cam_t_s) and not delay_s \
        else seg.cam_t_s + delay_s
    rec = seg.meta.get("recorded", {})
    t_ref = rec.get("t_ref")
    has_ref = t_ref is not None and len(t_ref) == len(t) and np.any(np.isfinite(t_ref))
    m, j, used = len(tc), -1, 0
    innov, series, t_next = [], [], -math.inf
    ball = None
    n = int(np.searchsorted(t, t[0] + max_s, side="right")) if len(t) else 0
    for i in range(n):
        ti = float(t[i])
        while j + 1 < m and tc[j + 1] <= ti:
            j += 1
            ball = _ball_sample(seg, j)
        x = est.update(ti, EncoderSample(ti, float(th[i]), float(dth[i])), ball,
                       float(u[i - 1]) if i else 0.0)
        if x is None:
            continue
        if est.ball_used != used:
            used = est.ball_used
            innov.append(est.innovation)
        ph = tracker.update(x)
        if ti >= t_next:
            t_next = ti + every_s
            tr = float(t_ref[i]) if has_ref and math.isfinite(t_ref[i]) else ti
            series.append((ti, ph.theta, ph.nu, ph.tau, tr - ph.tau, i))
    e = np.asarray(innov, dtype=float)
    s = np.asarray(series, dtype=float).reshape(-1, 6)
    h = s[:, 4]
    out_rec = _vs_recorded(h, s[:, 5].astype(int), rec.get("h"), len(t))
    return {"segment": seg.label, "replayed_s": float(t[n - 1] - t[0]) if n else 0.0,
            "ball_samples_used": int(est.ball_used),
            "ball_samples_rejected": int(est.rejected), "ball_lost": bool(est.ball_lost),
            "innovation_rms_rad": float(np.sqrt(np.mean(e * e))) if len(e) else math.nan,
            "innovation_max_rad": float(np.max(np.abs(e))) if len(e) else math.nan,
            "periods": int(s[-1, 2] - s[0, 2]) if len(s) else 0,
            "h_start_s": float(h[0]) if len(h) else math.nan,
            "h_end_s": float(h[-1]) if len(h) else math.nan,
            "vs_recorded": out_rec,
            "series": {"t_s": s[:, 0].tolist(), "theta_rad": s[:, 1].tolist(),
                       "nu": s[:, 2].astype(int).tolist(), "tau_s": s[:, 3].tolist(),
                       "h_s": h.tolist()}}
