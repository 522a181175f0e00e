"""The closed-loop simulator behind `bfly sim` and `bfly compare`.

The robot's own controller (`firmware_py.controller.Controller`: estimator, phase, law)
runs against the simulated plant (`sim_hal.plant`) with simple sensor models: the encoder
every tick (quantised and noisy with --noise), the ball channel at the camera rate and
late by --delay (varphi only, as a camera gives it). Time is simulated (lock-step), the
torque held between ticks. The robot starts on the orbit (x*(theta0) plus xi0) with its
schedule offset by h0: t_ref(t) = t + h0 (positive = late).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_py.controller import Controller, ControllerConfig
from firmware_py.estimate import EstimatorConfig
from firmware_py.laws import LawConfig
from firmware_py.phase import BAND_MIN_S, convergence
from gains.models.butterfly import ButterflyParams
from gains.config_validation import require_finite, require_positive
from gains.table import IDX, GainTable
from hal.interfaces import BallSample, DriveStatus, EncoderSample
from sim_hal.ball_sensors import BALL_NOISE_RAD, VELOCITY_NOISE_RAD_S
from sim_hal.plant import BallOff, ButterflyPlant, PlantConfig

TWO_PI = 2 * math.pi


@dataclass(frozen=True)
class SimConfig:
    """One simulated run. Units in names; see `bfly sim --help`."""

    h0_s: float = 15.0
    xi0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    theta0_rad: float = 0.0
    duration_s: float = 120.0
    rate_hz: float = 500.0
    delay_s: float = 0.0
    camera_rate_hz: float = 0.0            # 0: the ball channel at the control rate
    noise: bool = False
    encoder_counts_per_rev: int = 32768
    encoder_velocity_noise_rad_s: float = VELOCITY_NOISE_RAD_S
    ball_noise_rad: float = BALL_NOISE_RAD
    seed: int = 0
    record_every: int = 5
    max_records: int = 1 << 16             # series kept in bounded memory (BoundedSeries)
    sync_off_at_s: float = math.inf
    stop_after_converged_s: float = math.inf   # end early once the true |h| <= BAND_MIN_S held this long
    hold_ball_at_s: float = math.inf           # the ball forced to stop (held by hand) from t, s

    def __post_init__(self):
        require_finite("h0_s", self.h0_s)
        require_finite("xi0", *self.xi0)
        require_positive("duration_s", self.duration_s)
        require_positive("rate_hz", self.rate_hz)
        if self.rate_hz > 20000:
            raise ValueError(f"rate_hz {self.rate_hz} is absurd (max 20 kHz)")
        require_positive("delay_s", self.delay_s, allow_zero=True)
        if self.delay_s > 0.2:
            raise ValueError("delay_s above 0.2 s is outside the estimator's history")
        require_positive("camera_rate_hz", self.camera_rate_hz, allow_zero=True)
        if self.record_every < 1:
            raise ValueError("record_every must be >= 1")
        if self.max_records < 16:
            raise ValueError("max_records must be >= 16")


class BoundedSeries(dict):
    """The recorded time series, {name: list}, in bounded memory for any run length: at
    most `cap` samples per series; when full, every other sample is dropped and from then
    on only every other record is kept (the spacing doubles, uniform over the run).
    With the default record_every = 5 at 500 Hz the first halving comes after 655 s."""

    def __init__(self, keys, cap: int = 1 << 16):
        super().__init__((k, []) for k in keys)
        self.cap, self.stride, self._n = cap, 1, 0

    def add(self, pairs) -> None:
        """One record: ((name, value), ...) for every series."""
        n, self._n = self._n, self._n + 1
        if n % self.stride:
            return
        for key, v in pairs:
            self[key].append(v)
        if len(self["t"]) >= self.cap:
            for lst in self.values():
                del lst[1::2]
            self.stride *= 2


@dataclass
class SimResult:
    """Metrics (`metrics` dict, the JSON of `bfly sim`) and decimated time series."""

    metrics: dict
    series: dict = field(repr=False)


class _Sensors:
    """Encoder and delayed ball channel of the simulated robot."""

    def __init__(self, plant: ButterflyPlant, sc: SimConfig):
        self.plant, self.sc = plant, sc
        self.rng = np.random.default_rng(sc.seed + 1)
        self.q = TWO_PI / sc.encoder_counts_per_rev
        self.cam_dt = 1.0 / (sc.camera_rate_hz or sc.rate_hz)
        self.next_exposure = 0.0
        self.pending: list = []
        self.ball = None
        self._z: list = []         # standard normals drawn ahead in blocks (the same sequence)
        self._zi = 0

    def _normal(self, sigma: float) -> float:
        """sigma * N(0, 1): float(rng.normal(0, sigma)) bit for bit, without a numpy call per draw."""
        if self._zi >= len(self._z):
            self._z, self._zi = self.rng.standard_normal(4096).tolist(), 0
        z = self._z[self._zi]
        self._zi += 1
        return sigma * z

    def encoder(self, t: float) -> EncoderSample:
        x = self.plant.x
        th, dth = x[0], x[2]
        if self.sc.noise:
            th = round(th / self.q) * self.q
            dth += self._normal(self.sc.encoder_velocity_noise_rad_s)
        return EncoderSample(t, th, dth, DriveStatus.ARMED, 0)

    def ball_sample(self, t: float):
        sc = self.sc
        while self.next_exposure <= t + 1e-12:
            te = self.next_exposure
            self.pending.append(te)
            self.next_exposure = te + self.cam_dt
        while self.pending and self.pending[0] + sc.delay_s <= t + 1e-12:
            te = self.pending.pop(0)
            ph = self.plant.state_at(te)[1]
            if sc.noise:
                ph += self._normal(sc.ball_noise_rad)
            self.ball = BallSample(te, math.nan, math.nan, 1.0, ph)
        return self.ball


def run_sim(table: GainTable, law_cfg: LawConfig, sc: SimConfig,
            plant_cfg: PlantConfig = PlantConfig(), est_cfg: EstimatorConfig = EstimatorConfig(),
            params: ButterflyParams | None = None, progress=None,
            ctl_cfg: ControllerConfig = ControllerConfig()) -> SimResult:
    """Simulate one robot; returns metrics and time series. Never raises on divergence."""
    params = params or ButterflyParams()
    dt = 1.0 / sc.rate_hz
    row = table.lookup(sc.theta0_rad)
    x0 = [row[IDX["x_star_0"]] + sc.xi0[0], sc.theta0_rad,
          row[IDX["x_star_2"]] + sc.xi0[1], row[IDX["x_star_3"]] + sc.xi0[2]]
    plant = ButterflyPlant(params, x0, plant_cfg)
    tau0 = float(row[IDX["t_star"]])
    h0 = sc.h0_s
    sync_off = sc.sync_off_at_s
    ctl = Controller(table, law_cfg, est_cfg, params, t_ref_of=lambda t: t + h0 + tau0, cfg=ctl_cfg)
    ctl.record_fields = False
    sens = _Sensors(plant, sc)
    n = int(round(sc.duration_s * sc.rate_hz))
    run = _RunRecord(table, sc, plant, h0, tau0)
    active = 0
    u = 0.0
    diverged, reason = False, None
    t_wall = time.perf_counter()
    law = ctl.law
    for k in range(n):
        t = k * dt
        enc = sens.encoder(t)
        ball = sens.ball_sample(t)
        if k and t >= sync_off and law.has_sync_term and law.sync_enabled:
            law.sync_enabled = False
        if not active:
            ok, why = ctl.ready(t, enc, ball)
            u = 0.0
            if ok:
                active = k + 1
        else:
            out = ctl.step(t, enc, ball)
            u = out.torque_nm
            if run.after_step(k, t, u, ctl, out.stop_reason):
                if out.stop_reason:
                    diverged, reason = True, out.stop_reason
                break
        if t >= sc.hold_ball_at_s and plant.ball_held_at is None:
            plant.hold_ball()
        try:
            plant.step(u, dt)
        except BallOff as exc:
            diverged, reason = True, str(exc)
            break
        run.report(k, t, progress)
    wall = time.perf_counter() - t_wall
    series = {k: np.asarray(v) for k, v in run.rec.items()}
    series["h_true"] = true_lateness(table, series)
    metrics = _metrics(series, law_cfg, sc, diverged, reason, run.clipped, active, k + 1,
                       run.max_abs_u, run.max_xi, ctl, wall, dt)
    metrics.update(_true_lateness_metrics(series))
    return SimResult(metrics, series)


class _RunRecord:
    """What `run_sim` keeps of the active ticks: the bounded series, clipped ticks, max |u|,
    max |xi_i|, and the early stop once the true lateness stays within BAND_MIN_S for
    `stop_after_converged_s`. The reference time is t_ref = t + h0 + tau0, s."""

    def __init__(self, table: GainTable, sc: SimConfig, plant: ButterflyPlant, h0: float,
                 tau0: float) -> None:
        self.sc, self.plant, self.h0, self.tau0 = sc, plant, h0, tau0
        self.rec = BoundedSeries(("t", "h", "s", "xi1", "xi2", "xi3", "dtheta", "u",
                                  "theta_unwrapped", "x0", "x1", "x2", "x3", "t_ref", "u_sync",
                                  "est_x3"), sc.max_records)
        self.clipped = 0
        self.max_abs_u = 0.0
        self.max_xi = [0.0, 0.0, 0.0]
        self.conv_since = None
        self.true_tau = _TrueSelfTime(table)
        self.bar_set, self.per_s = None, max(1, int(sc.rate_hz))

    def after_step(self, k: int, t: float, u: float, ctl, stop_reason) -> bool:
        """Book tick k (t s, torque u N*m) after ctl.step; True if the run stops here (a
        stop reason, or converged for long enough)."""
        sc = self.sc
        ph, lo = ctl.last
        if lo.clipped:
            self.clipped += 1
        if stop_reason:
            return True
        if k % sc.record_every == 0:
            x = self.plant.x
            self.rec.add((("t", t), ("h", lo.h), ("s", lo.s), ("xi1", ph.xi[0]),
                          ("xi2", ph.xi[1]), ("xi3", ph.xi[2]), ("dtheta", x[3]), ("u", u),
                          ("theta_unwrapped", x[1]), ("x0", x[0]), ("x1", x[1]), ("x2", x[2]),
                          ("x3", x[3]), ("t_ref", t + self.h0 + self.tau0), ("u_sync", lo.u_sync),
                          ("est_x3", ctl.estimator.x[3])))
        self.max_abs_u = max(self.max_abs_u, abs(u))
        if sc.stop_after_converged_s < math.inf and k % sc.record_every == 0:
            if abs(t + self.h0 + self.tau0 - self.true_tau(self.plant.x[1])) <= BAND_MIN_S:
                self.conv_since = t if self.conv_since is None else self.conv_since
                if t - self.conv_since >= sc.stop_after_converged_s:
                    return True
            else:
                self.conv_since = None
        for i in range(3):
            a = abs(ph.xi[i])
            if a > self.max_xi[i]:
                self.max_xi[i] = a
        return False

    def report(self, k: int, t: float, progress) -> None:
        """Move a `tools.progress.Progress` bar every simulated second; a line every 10 s."""
        bar_set = getattr(progress, "set", None)
        if k % self.per_s == 0 and bar_set is not None:
            bar_set(t)
        if progress and k % int(10 * self.sc.rate_hz) == 0 and k:
            h = self.rec["h"][-1] if self.rec["h"] else float("nan")
            progress(f"t = {t:6.1f} s / {self.sc.duration_s:g} s   h = {h:+.3f} s")


#: convergence must then hold this long (or half the run, if shorter), s
HOLD_S = 10.0


def after_convergence(t, h, xi, duration_s: float, diverged: bool = False):
    """The one convergence measure of a run: (t_converge_s or None, band_s, RMS of each
    row of xi (3, k) after convergence or None, mask of the samples after it or None).

    t (k,) s, h (k,) lateness s: `firmware_py.phase.convergence` with the hold HOLD_S, or
    half of duration_s if shorter; a diverged run has not converged."""
    conv = convergence(t, h, hold_s=min(HOLD_S, 0.5 * duration_s))
    t_conv = None if diverged else conv["t_converge_s"]
    if t_conv is None:
        return None, conv["band_s"], None, None
    m = t >= t_conv
    return t_conv, conv["band_s"], np.sqrt(np.mean(xi[:, m] ** 2, axis=1)).tolist(), m


class _TrueSelfTime:
    """tau of the plant's true varphi (continuous): t*(theta) + nu T, for the simulator's
    own bookkeeping (never seen by the controller)."""

    def __init__(self, table: GainTable):
        self.theta = np.append(table.theta, TWO_PI).tolist()
        self.ts = np.append(table.column("t_star"), table.period_s).tolist()
        self.T, self.n = table.period_s, len(self.theta)

    def __call__(self, varphi: float) -> float:
        nu = math.floor(varphi / TWO_PI)
        th = varphi - nu * TWO_PI
        i = min(max(int(th / TWO_PI * (self.n - 1)), 0), self.n - 2)
        while i > 0 and self.theta[i] > th:
            i -= 1
        while i < self.n - 2 and self.theta[i + 1] < th:
            i += 1
        t0, t1 = self.theta[i], self.theta[i + 1]
        return self.ts[i] + (self.ts[i + 1] - self.ts[i]) * (th - t0) / (t1 - t0) + nu * self.T


def _metrics(s, law_cfg, sc, diverged, reason, clipped, active, ticks, max_abs_u, max_xi, ctl, wall, dt):
    t, h = s["t"], s["h"]
    xi = np.stack([s["xi1"], s["xi2"], s["xi3"]])
    t_conv, band, rms_after, m = after_convergence(t, s["h_true"], xi, sc.duration_s, diverged)
    rms_h_after = None if m is None else float(np.sqrt(np.mean(s["h_true"][m] ** 2)))
    n_active = max(1, ticks - active + 1) if active else 1
    return {
        "law": law_cfg.law, "h0": sc.h0_s, "duration_s": float(t[-1]) if t.size else 0.0,
        "requested_duration_s": sc.duration_s,
        "final_abs_h": float(abs(h[-1])) if h.size else None,
        "t_converge_s": t_conv, "converge_band_s": band, "converged_on": "true lateness",
        "true_rms_h_after_converge": rms_h_after,
        "max_abs_xi": [float(v) for v in max_xi],
        "rms_xi_after_converge": rms_after,
        "max_abs_u": float(max_abs_u),
        "min_true_dvarphi": float(np.min(s["x3"])) if s["x3"].size else None,
        "saturated_fraction": clipped / n_active,
        "diverged": bool(diverged), "divergence_reason": reason,
        "t_stop_s": (ticks - 1) * dt if diverged else None,
        "periods": int(ctl.tracker.counter.nu),
        "rate_hz": sc.rate_hz, "delay_s": sc.delay_s, "noise": sc.noise,
        "k_late": law_cfg.k_late_s_per_rad, "k_early": law_cfg.k_early_s_per_rad,
        "eps": law_cfg.eps_s, "h_max": law_cfg.h_max_s if math.isfinite(law_cfg.h_max_s) else None,
        "estimator_rejected": ctl.estimator.rejected,
        "wall_s": wall, "speed_x_realtime": (ticks * dt) / wall if wall > 0 else None,
    }


def _true_lateness_metrics(s: dict, tail_s: float = 20.0) -> dict:
    """The lateness of the true plant state (h above is the controller's estimate, with the
    sensors' noise and delay in it): its final |value| and its RMS over the last tail_s."""
    t, h = s["t"], s["h_true"]
    if not t.size:
        return {"true_final_abs_h": None, "true_rms_h_last_20s": None}
    tail = t >= t[-1] - tail_s
    return {"true_final_abs_h": float(abs(h[-1])),
            "true_rms_h_last_20s": float(np.sqrt(np.mean(h[tail] ** 2)))}


def true_lateness(table: GainTable, series: dict) -> np.ndarray:
    """t_ref - tau of the *true* plant state (not the estimate), (k,)."""
    ts = table.column("t_star")
    th = np.append(table.theta, TWO_PI)
    tsx = np.append(ts, table.period_s)
    x1 = series["x1"]
    nu = np.floor(x1 / TWO_PI)
    tau = np.interp(x1 - nu * TWO_PI, th, tsx) + nu * table.period_s
    return series["t_ref"] - tau


def tracking_error(table: GainTable, series: dict) -> np.ndarray:
    """x - x*(t_ref) for the recorded samples (angles on the same turn), (k, 4)."""
    out = np.empty((series["t"].size, 4))
    ix = [IDX[f"tv_x_{i}"] for i in range(4)]
    for j, (tr, x0, x1, x2, x3) in enumerate(zip(series["t_ref"], series["x0"], series["x1"],
                                                 series["x2"], series["x3"])):
        r = table.lookup_time(tr)
        e0 = (x0 - r[ix[0]] + math.pi) % TWO_PI - math.pi
        e1 = (x1 - r[ix[1]] + math.pi) % TWO_PI - math.pi
        out[j] = (e0, e1, x2 - r[ix[2]], x3 - r[ix[3]])
    return out


def metrics_from_telemetry(tel: dict, law: str, h0: float, rate_hz: float) -> dict:
    """The `bfly sim` metrics computed from a run's telemetry (ACTIVE ticks)."""
    from firmware_py.lifecycle import LifecycleState
    act = tel["state"] == LifecycleState.ACTIVE
    t = tel["t_start_s"][act]
    t = t - t[0] if t.size else t
    h = tel["h"][act]
    xi = np.stack([tel["xi1"][act], tel["xi2"][act], tel["xi3"][act]]) if t.size else np.zeros((3, 0))
    u = tel["torque_cmd_nm"][act]
    t_conv, band, rms, _ = after_convergence(t, h, xi, float(t[-1])) if t.size else \
        (None, None, None, None)
    return {
        "law": law, "h0": h0, "duration_s": float(t[-1]) if t.size else 0.0,
        "final_abs_h": float(abs(h[-1])) if h.size else None,
        "t_converge_s": t_conv, "converge_band_s": band, "converged_on": "estimated lateness",
        "max_abs_xi": np.max(np.abs(xi), axis=1).tolist() if t.size else [None] * 3,
        "rms_xi_after_converge": rms,
        "max_abs_u": float(np.max(np.abs(u))) if u.size else 0.0,
        "saturated_fraction": float(np.mean(tel["clipped"][act])) if t.size else 0.0,
        "periods": int(tel["nu"][act][-1] - tel["nu"][act][0]) if t.size else 0,
        "rate_hz": rate_hz,
    }
