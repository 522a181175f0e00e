"""Timing of a run from its telemetry file: tick lateness, skipped deadlines and the age of
the encoder and ball samples the controller used, over the ACTIVE ticks.

Usage: .venv/bin/python scripts/telemetry_timing.py TELEMETRY.csv [METRICS.json]
"""
import json
import sys

import numpy as np

from firmware_py.lifecycle import LifecycleState
from firmware_py.telemetry import read_telemetry


def timing(tel: dict) -> dict:
    a = tel["state"] == LifecycleState.ACTIVE
    lat = tel["lateness_s"][a] * 1e3
    enc = (tel["t_start_s"] - tel["enc_t_s"])[a] * 1e3
    ball = (tel["t_start_s"] - tel["ball_t_s"])[a] * 1e3
    pct = lambda v, q: float(np.nanpercentile(v, q)) if v.size else float("nan")
    return {"active_ticks": int(a.sum()), "skipped": int(np.sum(tel["skipped"][a])),
            "lateness_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "max": pct(lat, 100)},
            "encoder_age_ms": {"p99": pct(enc, 99), "max": pct(enc, 100)},
            "ball_age_ms": {"p50": pct(ball, 50), "p99": pct(ball, 99), "max": pct(ball, 100)}}


if __name__ == "__main__":
    out = timing(read_telemetry(sys.argv[1]))
    if len(sys.argv) > 2:
        m = json.loads(open(sys.argv[2]).read())
        out["metrics"] = {k: m.get(k) for k in ("final_abs_h", "t_converge_s", "max_abs_u",
                                                "diverged", "stop_reason", "duration_s")}
    print(json.dumps(out, indent=1))
