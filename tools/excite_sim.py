"""The simulated rig `bfly excite --backend sim` runs its experiments on, and the run itself.

`SimRigConfig`: the rig's true parameters and sensors (the plant's inertia off by
inertia_error, friction, torque noise, encoder quantization and velocity noise, the camera's
rate, delay, position noise, pivot offset and the encoder's zero offset) and where the ball is
(`ball`: "off" - taken off the frame, "on" - free on the rim, "held" - held by hand).
`sim_rig` builds (plant, drive, camera) on a SimClock (`sim_hal.rig`); `run_lockstep`
runs one `ControlLoop` with the experiment's controller against them, stepped as fast as
it goes, and returns the loop's result.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from gains.config_validation import require_positive

#: where the ball starts in a rolling run: in the dip at the top of the rim, off its bottom
ROLLING_START_RAD = 0.35
#: the frame angle and ball angle of a run with the ball held
HELD_AT_RAD = 0.5


@dataclass(frozen=True)
class SimRigConfig:
    """The simulated rig (units in the names); see the module docstring."""

    ball: str = "off"
    rate_hz: float = 1000.0
    inertia_error: float = 0.0
    friction: bool = True
    noise: bool = True
    torque_noise_nm: float = 2e-4
    camera_rate_hz: float = 190.0
    camera_noise_m: float = 3e-4
    camera_delay_s: float = 0.0
    pivot_m: tuple[float, float] = (0.0, 0.0)
    offset_rad: float = 0.0
    ball_start_rad: float = ROLLING_START_RAD
    seed: int = 0

    def __post_init__(self):
        if self.ball not in ("off", "on", "held"):
            raise ValueError(f"ball must be off, on or held, got {self.ball!r}")
        require_positive("rate_hz", self.rate_hz)
        require_positive("camera_rate_hz", self.camera_rate_hz)
        require_positive("camera_noise_m", self.camera_noise_m, allow_zero=True)
        if not 0.0 <= self.camera_delay_s <= 0.2:
            raise ValueError(f"camera_delay_s must lie in [0, 0.2] s, got {self.camera_delay_s!r}")
        require_positive("torque_noise_nm", self.torque_noise_nm, allow_zero=True)
        if not -0.9 < self.inertia_error < 10:
            raise ValueError("inertia_error must lie in (-0.9, 10)")


def plant_config(rig: SimRigConfig, params):
    """The PlantConfig of the rig: friction values from [plant] (`ButterflyParams`)."""
    from sim_hal.plant import PlantConfig
    return PlantConfig(friction=rig.friction, viscous_frame_nms=params.viscous_frame_nms,
                       coulomb_frame_nm=params.coulomb_frame_nm,
                       viscous_ball_nms=params.viscous_ball_nms,
                       coulomb_ball_nm=params.coulomb_ball_nm, inertia_error=rig.inertia_error,
                       torque_noise_nm=rig.torque_noise_nm if rig.noise else 0.0,
                       max_substep_s=min(0.002, 1.0 / rig.rate_hz), history_s=0.0, seed=rig.seed)


def sim_rig(rig: SimRigConfig, params, clock):
    """(plant, drive, camera) of the simulated rig on `clock`, not yet opened."""
    from sim_hal.direct_drive import DirectDrive
    from sim_hal.plant import ButterflyPlant
    from sim_hal.rig import FrameOnlyPlant, OffsetEncoder, RigCamera
    from sim_hal.sensor_models import COUNTS_PER_REV, VELOCITY_NOISE_RAD_S
    pc = plant_config(rig, params)
    if rig.ball == "off":
        plant = FrameOnlyPlant(params.frame_inertia_kgm2, pc)
    elif rig.ball == "on":
        plant = ButterflyPlant(params, [0.0, rig.ball_start_rad, 0.0, 0.0], pc)
    else:
        plant = ButterflyPlant(params, [0.0, HELD_AT_RAD, 0.0, 0.0], pc)
        plant.hold_ball()
    seen = OffsetEncoder(plant, rig.offset_rad)
    n = rig.noise
    drive = DirectDrive(seen, clock, counts_per_rev=COUNTS_PER_REV if n else None,
                        max_substep_s=1.0 / rig.rate_hz, record_max=1,
                        velocity_noise_rad_s=VELOCITY_NOISE_RAD_S if n else 0.0, seed=rig.seed)
    cam = RigCamera(drive, params.centre_path(), rig.camera_rate_hz, rig.camera_delay_s, rig.pivot_m,
                    rig.camera_noise_m if n else 0.0, rig.seed + 1)
    return plant, drive, cam


def camera_sees_ball_sim(cam, clock, look_s: float = 0.2) -> bool:
    """Open the camera and let look_s of simulated time pass: did it see a ball?"""
    cam.open()
    clock.advance(look_s)
    return cam.latest() is not None


def run_lockstep(ctl, drive, cam, clock, loop_cfg, telemetry, use_camera: bool):
    """One ControlLoop with `ctl` stepped on `clock` until its duration or its own stop;
    the camera is the loop's ball sensor when use_camera (else the controller's probe
    only). Returns the LoopResult."""
    from firmware_py.lockstep import LockstepExecutor
    from firmware_py.loop import ControlLoop
    dt = 1.0 / loop_cfg.rate_hz
    t0 = clock.now()
    n = int(math.ceil(loop_cfg.duration_s * loop_cfg.rate_hz)) + 2
    ex = LockstepExecutor(clock)
    loop = ControlLoop(drive, cam if use_camera else None, clock, ctl, loop_cfg, telemetry)
    if not ex.add(0, loop):
        return ex.results[0]
    k0 = math.ceil(t0 / dt)
    for k in range(k0, k0 + n):
        if ex.tick(k * dt):
            return ex.results[0]
    return ex.close("duration reached")[0]
