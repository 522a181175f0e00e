"""`bfly replay RUN... [--horizon 0.1,0.3,1.0] [--json F]`: the model against what the robot did.

For every run with the ball (bfly telemetry, an MCAP recording or a lab log:
`tools.run_files`), from states along it (`gains.identify.predict`):
- the ball's motion predicted by the model's ball equation driven by the measured frame
  motion, against the camera's varphi at each horizon, beside a constant-velocity
  predictor's error, and the model's error per rim sector (where along the rim it is worst);
- the frame's motion predicted by the full model from the recorded torque, beside constant
  velocity (the frame's inertia and friction enter here, not in the driven ball equation);
- the run-time estimator replayed over the run (`tools.replay_estimator`, the first
  --estimator-s of the runs in all: it runs tick by tick in Python, ~30 us a tick): its ball
  innovations and the phase and lateness it would have estimated.
Prediction starts are --every apart, about MAX_STARTS in all at most (longer recordings
space them wider, said in the JSON's every_s).
--config gives the plant (geometry, ball, inertia, friction) and the estimator; --offset-rad
the encoder's zero offset to the camera's vertical (`bfly identify` reports it).
"""
from __future__ import annotations

import math
import sys

from gains.config_validation import ConfigError

#: at most about this many prediction starts in all (longer recordings space them wider)
MAX_STARTS = 6000


def add_arguments(p):
    p.add_argument("runs", nargs="+", metavar="RUN", help="bfly telemetry, MCAP or lab logs")
    p.add_argument("--horizon", default="0.1,0.3,1.0", help="prediction horizons, s")
    p.add_argument("--every", type=float, default=0.05, help="one prediction start per this long, s")
    p.add_argument("--offset-rad", type=float, dest="offset_rad", default=0.0,
                   help="the encoder's zero offset to the camera's vertical, rad (added)")
    p.add_argument("--table", metavar="FILE", help="gain table of the estimator replay "
                                                   "(default: the shipped one)")
    p.add_argument("--no-estimator", action="store_true", dest="no_estimator",
                   help="skip the estimator replay")
    p.add_argument("--estimator-s", type=float, dest="estimator_s", default=120.0,
                   help="estimator replay: over this long of the runs in all (from the first), s")
    p.add_argument("--camera-delay", type=float, dest="camera_delay", default=0.0,
                   help="estimator replay: a camera sample reaches it this long after its exposure, s")
    p.add_argument("--json", metavar="FILE", help="the result as JSON ('-' = stdout)")


def replay(segments, params, horizons, args, cfg) -> dict:
    """The JSON-able result of `bfly replay` (see the module docstring)."""
    from gains.identify.frame import IdentifyError
    from gains.identify.predict import predict_runs
    ball = [s for s in segments if s.has_ball]
    every = max(args.every, sum(s.duration_s for s in ball) / MAX_STARTS)
    try:
        errs = predict_runs(segments, params, horizons, args.offset_rad, every_s=every)
    except IdentifyError as exc:
        raise ConfigError(str(exc)) from None
    r = {"runs": [s.label for s in ball], "duration_s": sum(s.duration_s for s in ball),
         "every_s": every,
         "horizons": [e.as_dict() for e in errs], "n_sectors": len(errs[0].sector_n)}
    if not args.no_estimator:
        from gains.table import GainTable
        from tools.replay_estimator import replay_estimator
        table = GainTable.load(args.table) if args.table else GainTable.default()
        left, r["estimator"] = args.estimator_s, []
        for s in ball:
            if left <= 0:
                break
            e = replay_estimator(s, params, table, cfg.estimator, args.offset_rad,
                                 args.camera_delay, max_s=left)
            r["estimator"].append(e)
            left -= max(e["replayed_s"], 1e-3)
    return r


def _mrad(v: float) -> str:
    return "   n/a" if not math.isfinite(v) else f"{v * 1e3:8.2f}"


def format_report(r: dict) -> str:
    hs = r["horizons"]
    out = [f"replay: {len(r['runs'])} run(s) with the ball, {r['duration_s']:.1f} s",
           "ball varphi, RMS error (mrad): the model's ball equation driven by the measured frame",
           "  horizon     model  const-vel   model/cv   starts"]
    out += [f"  {e['horizon_s']:5.2f} s  {_mrad(e['model_rms_rad'])}   {_mrad(e['constant_velocity_rms_rad'])}"
            f"   {e['ratio']:8.3f}   {e['n']:6d}" for e in hs]
    out += ["frame vartheta, RMS error (mrad): the full model driven by the recorded torque",
            "  horizon     model  const-vel"]
    out += [f"  {e['horizon_s']:5.2f} s  {_mrad(e['frame_model_rms_rad'])}   "
            f"{_mrad(e['frame_constant_velocity_rms_rad'])}" for e in hs]
    k = r["n_sectors"]
    mid = min(hs, key=lambda e: abs(e["horizon_s"] - 0.3))
    out.append(f"where along the rim (varphi mod 360 deg at the start), ball model RMS "
               f"at {mid['horizon_s']:g} s (mrad, starts):")
    cells = []
    for i, (v, n) in enumerate(zip(mid["model_sector_rms_rad"], mid["sector_n"])):
        if n:
            cells.append(f"  {i * 360 / k:5.0f}-{(i + 1) * 360 / k:3.0f} deg {_mrad(v)} ({n})")
    out += cells
    good = [i for i, n in enumerate(mid["sector_n"]) if n]
    if good:
        w = max(good, key=lambda i: mid["model_sector_rms_rad"][i])
        out.append(f"  worst: {w * 360 / k:.0f}-{(w + 1) * 360 / k:.0f} deg")
    for e in r.get("estimator", []):
        out.append(f"estimator replayed on {e['segment']}: innovation RMS {e['innovation_rms_rad'] * 1e3:.2f} "
                   f"mrad (max {e['innovation_max_rad'] * 1e3:.1f}), {e['ball_samples_used']} samples used, "
                   f"{e['ball_samples_rejected']} rejected{', ball lost' if e['ball_lost'] else ''}; "
                   f"{e['periods']} periods, lateness h {e['h_start_s']:+.3f} -> {e['h_end_s']:+.3f} s")
        v = e.get("vs_recorded")
        if v:
            out.append(f"  its lateness minus the run's own estimate: {v['h_minus_recorded_rms_s'] * 1e3:.3g} ms "
                       f"RMS, {v['h_minus_recorded_max_s'] * 1e3:.3g} ms max over {v['n_compared']} ticks")
    return "\n".join(out)


def run(args) -> int:
    from tools.common import emit_json, floats
    from tools.config import load_config
    from tools.run_files import read_all
    horizons = floats(args.horizon, None, "--horizon")
    if any(not (0 < h <= 10) for h in horizons):
        raise ConfigError(f"--horizon: each horizon must lie in (0, 10] s, got {args.horizon}")
    if not (0 < args.estimator_s):
        raise ConfigError(f"--estimator-s must be positive, got {args.estimator_s:g}")
    if not (0 < args.every <= 10):
        raise ConfigError(f"--every must lie in (0, 10] s, got {args.every:g}")
    cfg = load_config(args.config)
    segs = read_all(args.runs)
    r = replay(segs, cfg.plant, horizons, args, cfg)
    if not emit_json(r, args.json):
        print(format_report(r))
    sys.stdout.flush()
    return 0
