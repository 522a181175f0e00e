"""`bfly excite --backend can|servo`: an experiment on the rig, through `bfly run`'s wiring.

The drive and the ball sensor are the ones `bfly run` builds (`tools.wiring`, from the same
lab options and [motor]/[can]/[servo]/[camera]/[tracker] sections); the loop runs on the
wall clock (or the servo box's pacing) with the experiment's controller, so the loop's
lifecycle, watchdogs, signals (Ctrl-C, SIGTERM) and zero torque on every way out are those
of `bfly run`. Before the prompt the ball sensor is watched for `LOOK_S`: a frame-only
experiment refuses to start if it sees a ball, a ball experiment if it sees none. During a
frame-only experiment the sensor stays a probe: a ball appearing stops the run.
"""
from __future__ import annotations

import math
import time
from collections import deque
from types import SimpleNamespace

from gains.config_validation import ConfigError

#: how long the ball sensor is watched before the start, s
LOOK_S = 0.5


class RigController:
    """The experiment's controller as the wiring expects one: `law.lim` (the torque limit
    the drive is configured with) and `vartheta_at(t)` (the camera's geometry, from the
    encoder samples seen); ready/step are the experiment's."""

    def __init__(self, ctl, torque_limit_nm: float) -> None:
        self.ctl = ctl
        self.law = SimpleNamespace(lim=torque_limit_nm, name="excite")
        self.telemetry_fields = ctl.telemetry_fields
        self._hist: deque = deque(maxlen=512)

    def _seen(self, enc) -> None:
        if enc is not None and (not self._hist or enc.t > self._hist[-1][0]):
            self._hist.append((enc.t, enc.angle_rad))

    def vartheta_at(self, t: float) -> float:
        h = self._hist
        if not h:
            return math.nan
        for i in range(len(h) - 1, 0, -1):
            if h[i - 1][0] <= t:
                (t0, a0), (t1, a1) = h[i - 1], h[i]
                return a0 + (a1 - a0) * ((t - t0) / (t1 - t0) if t1 > t0 else 0.0)
        return h[0][1]

    def ready(self, t, enc, ball):
        self._seen(enc)
        return self.ctl.ready(t, enc, ball)

    def step(self, t, enc, ball):
        self._seen(enc)
        return self.ctl.step(t, enc, ball)


def _run_namespace(args):
    """`bfly run`'s options for args.backend with excite's own values laid over them."""
    import argparse

    from tools.cmd_run import add_arguments
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    ns = p.parse_args(["--backend", args.backend])
    for k, v in vars(args).items():
        if v is not None or not hasattr(ns, k):
            setattr(ns, k, v)
    return ns


def sees_ball(ball, look_s: float = LOOK_S) -> bool:
    """Watch the (opened) ball sensor for look_s of wall time: any sample?"""
    t_end = time.monotonic() + look_s
    while time.monotonic() < t_end:
        if ball.latest() is not None:
            return True
        time.sleep(0.01)
    return False


def open_rig(args, cfg, torque_limit_nm: float):
    """(clock, driver, ball sensor, RigController factory) of the rig (not yet opened)."""
    from tools import wiring
    from tools.lab_config import lab_setup
    ns = _run_namespace(args)
    lab = lab_setup(ns, cfg)
    parts = wiring.choose_parts(ns, False, lab)
    clock = wiring.make_clock(parts)
    shim = RigController(SimpleNamespace(telemetry_fields=(), ready=None, step=None),
                         torque_limit_nm)
    robot = wiring.build_robot(parts, ns, cfg, lab, None, shim, clock)
    return clock, robot.driver, robot.ball, shim


def run_on_rig(args, cfg, ecfg, lcfg, make_ctl, open_telemetry, confirm):
    """The experiment on the rig; returns the LoopResult, or None when not started.
    make_ctl(ball_probe) -> the experiment's controller; open_telemetry(ctl) -> the sink;
    confirm() -> bool (the prompt). ConfigError when the ball check refuses."""
    from firmware_py.loop import ControlLoop
    clock, driver, ball, shim = open_rig(args, cfg, ecfg.torque_limit_nm)
    try:
        with driver:
            ball.open()
            try:
                seen = sees_ball(ball)
                if ecfg.frame_only and seen:
                    raise ConfigError(f"the camera sees a ball: {ecfg.experiment} is a frame-only "
                                      f"experiment - take the ball off the frame first")
                if not ecfg.frame_only and not seen:
                    raise ConfigError(f"the camera sees no ball: {ecfg.experiment} needs the "
                                      f"ball on the frame")
                if not confirm():
                    return None
                shim.ctl = make_ctl(ball if ecfg.frame_only else None)
                shim.telemetry_fields = shim.ctl.telemetry_fields
                tel = open_telemetry(shim)
                return ControlLoop(driver, None if ecfg.frame_only else ball, clock, shim,
                                   lcfg, tel).run()
            finally:
                ball.close()
    except ConfigError:
        raise
    except Exception as exc:                  # opening the device failed: nothing ran
        raise ConfigError(f"cannot start the {args.backend} backend: "
                          f"{type(exc).__name__}: {exc}") from None
