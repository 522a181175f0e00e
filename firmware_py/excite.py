"""Identification experiments as controllers: what `bfly excite` runs in the normal loop.

Each experiment is a `Controller` (`firmware_py.loop_contract`) the production
`ControlLoop` runs on any backend, so the lifecycle, watchdogs, torque clip, telemetry
and zero torque on every way out are the loop's own. The torque is a function of the
tick time t (from the first ACTIVE tick) and the encoder only; nothing here sleeps or
reads a clock.

- `step` (frame only): torque steps of +-amplitude_nm (full and half) that reverse when
  the frame passes 0.8 speed_limit_rad_s, with coasting at zero torque in between
  (inertia from the steps, friction from the coasting);
- `hold` (frame only): a PI on the encoder velocity holds the frame at each of `speeds`
  for hold_s, both directions (the friction curve);
- `chirp` (frame only, or with the ball held by hand): amplitude_nm sin of a linear
  chirp from chirp_f0_hz to chirp_f1_hz, with a weak velocity feedback that keeps the
  frame from drifting;
- `rolling` (with the ball): a PD on the encoder angle holds the frame where it was at
  the start while the ball rolls (the ball's own dynamics).

Safety: the speed limit brakes (full torque against the motion) above speed_limit_rad_s
and stops the run above 1.5 times it; the torque is clipped to torque_limit_nm; a
frame-only experiment stops the moment the camera (`ball_probe`, optional) sees a ball.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.loop_contract import ControlOutput
from gains.config_validation import require_positive

EXPERIMENTS = ("step", "hold", "chirp", "rolling")
FRAME_ONLY = ("step", "hold", "chirp")


@dataclass(frozen=True)
class ExciteConfig:
    """One experiment's settings (units in the names).

    experiment: one of EXPERIMENTS; ball_held: chirp with the ball held on the frame (the
    camera sees it; not frame-only); torque_limit_nm, speed_limit_rad_s: hard limits;
    amplitude_nm: step / chirp torque; speeds_rad_s: hold speeds (each both ways); hold_s:
    time at each; chirp_f0_hz / chirp_f1_hz / duration_s: chirp sweep over the duration;
    kp_nms, ki_nm: the velocity PI; kp_pos_nm, kd_pos_nms: the angle PD of `rolling`.
    """

    experiment: str = "step"
    ball_held: bool = False
    duration_s: float = 20.0
    torque_limit_nm: float = 0.03
    speed_limit_rad_s: float = 10.0
    amplitude_nm: float = 0.02
    speeds_rad_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 7.0)
    hold_s: float = 2.0
    coast_s: float = 0.6
    chirp_f0_hz: float = 0.2
    chirp_f1_hz: float = 3.0
    kp_nms: float = 0.02
    ki_nm: float = 0.2
    kp_pos_nm: float = 0.5
    kd_pos_nms: float = 0.03

    def __post_init__(self):
        if self.experiment not in EXPERIMENTS:
            raise ValueError(f"experiment must be one of {', '.join(EXPERIMENTS)}, "
                             f"got {self.experiment!r}")
        if self.ball_held and self.experiment != "chirp":
            raise ValueError("ball_held applies to the chirp only")
        for k in ("duration_s", "torque_limit_nm", "speed_limit_rad_s", "amplitude_nm",
                  "hold_s", "chirp_f0_hz", "chirp_f1_hz"):
            require_positive(k, getattr(self, k))
        if self.experiment == "hold" and (not self.speeds_rad_s or any(
                not (0 < v < self.speed_limit_rad_s) for v in self.speeds_rad_s)):
            raise ValueError(f"hold speeds must lie in (0, speed_limit_rad_s = "
                             f"{self.speed_limit_rad_s:g}), got {self.speeds_rad_s}")

    @property
    def frame_only(self) -> bool:
        return self.experiment in FRAME_ONLY and not self.ball_held

    def hold_schedule(self) -> tuple[float, ...]:
        """The hold speeds in order: up, then the same backwards, rad/s."""
        up = tuple(sorted(self.speeds_rad_s))
        return up + tuple(-v for v in up)

    def planned_duration_s(self) -> float:
        if self.experiment == "hold":
            return self.hold_s * len(self.hold_schedule())
        return self.duration_s


class ExcitationController:
    """The experiment of `cfg` as a loop controller (see the module docstring).
    ball_probe: optional object with `latest()` (a BallSensor) polled once a tick in a
    frame-only experiment: a sample newer than the start stops the run."""

    telemetry_fields = ("excite_ref", "excite_phase")

    def __init__(self, cfg: ExciteConfig, ball_probe=None) -> None:
        self.cfg = cfg
        self.ball_probe = ball_probe if cfg.frame_only else None
        self._t0 = None
        self._q0 = 0.0
        self._integ = 0.0
        self._t_prev = None
        self._step = {"dir": 1.0, "coast_until": -1.0, "n": 0}

    def ready(self, t, enc, ball):
        if enc is None:
            return False, "no encoder sample"
        return True, f"experiment {self.cfg.experiment}"

    def step(self, t, enc, ball) -> ControlOutput:
        cfg = self.cfg
        if self._t0 is None:
            self._t0, self._q0 = t, enc.angle_rad
        s = t - self._t0
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        w = enc.velocity_rad_s
        if abs(w) > 1.5 * cfg.speed_limit_rad_s:
            return ControlOutput(0.0, {}, f"speed {w:.3g} rad/s beyond 1.5 x the limit")
        probe = self.ball_probe
        if probe is not None:
            b = probe.latest()
            if b is not None and b.t >= self._t0:
                return ControlOutput(0.0, {}, "the camera sees a ball: frame-only experiment")
        ref, phase, u = self._law(s, dt, enc)
        if abs(w) > cfg.speed_limit_rad_s:
            u = -math.copysign(cfg.torque_limit_nm, w)
        u = max(-cfg.torque_limit_nm, min(cfg.torque_limit_nm, u))
        return ControlOutput(u, {"excite_ref": ref, "excite_phase": phase})

    def _law(self, s: float, dt: float, enc):
        e = self.cfg.experiment
        if e == "step":
            return self._relay(s, enc.velocity_rad_s)
        if e == "hold":
            return self._hold(s, dt, enc.velocity_rad_s)
        if e == "chirp":
            return self._chirp(s, enc.velocity_rad_s)
        return self._rolling(enc)

    def _relay(self, s: float, w: float):
        cfg, st = self.cfg, self._step
        if s < st["coast_until"]:
            return 0.0, 0.0, 0.0
        vhi = 0.8 * cfg.speed_limit_rad_s
        if st["dir"] * w > vhi:
            st["dir"] = -st["dir"]
            st["n"] += 1
            st["coast_until"] = s + cfg.coast_s
            return 0.0, 0.0, 0.0
        scale = 1.0 if st["n"] % 4 < 2 else 0.5
        return st["dir"], float(st["n"]), st["dir"] * scale * cfg.amplitude_nm

    def _hold(self, s: float, dt: float, w: float):
        cfg = self.cfg
        sched = cfg.hold_schedule()
        i = min(int(s / cfg.hold_s), len(sched) - 1)
        ref = sched[i]
        err = ref - w
        self._integ += err * dt
        lim = cfg.torque_limit_nm / max(cfg.ki_nm, 1e-12)
        self._integ = max(-lim, min(lim, self._integ))
        return ref, float(i), cfg.kp_nms * err + cfg.ki_nm * self._integ

    def _chirp(self, s: float, w: float):
        cfg = self.cfg
        k = (cfg.chirp_f1_hz - cfg.chirp_f0_hz) / cfg.duration_s
        ph = 2 * math.pi * (cfg.chirp_f0_hz * s + 0.5 * k * s * s)
        f = cfg.chirp_f0_hz + k * s
        return f, ph, cfg.amplitude_nm * math.sin(ph) - 0.1 * cfg.kp_nms * w

    def _rolling(self, enc):
        cfg = self.cfg
        err = self._q0 - enc.angle_rad
        return self._q0, 0.0, cfg.kp_pos_nm * err - cfg.kd_pos_nms * enc.velocity_rad_s
