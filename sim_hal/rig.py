"""The simulated rig for system identification: what `bfly excite --backend sim` runs on.

A lab identifies its rig from experiments that the closed-loop simulator never needs:
the frame turned with the ball taken off, the ball rolling while the frame is held, a
camera that reports the ball's position in its own image with the encoder's zero a little
off the camera's vertical and the pivot a little off where the camera assumes it. Here:

- `FrameOnlyPlant`: the frame without its ball (a `FramePlant`): J_f ddvartheta = u + noise
  - b dvartheta - c tanh(dvartheta / v0), the friction and torque noise of `PlantConfig`
  (the same model as `ButterflyPlant`'s frame joint), RK4 in substeps;
- `OffsetEncoder`: a plant seen through an encoder whose zero is `offset_rad` off: the
  encoder reads vartheta - offset_rad (the true frame angle is the reading + offset);
- `RigCamera`: the ball channel of `DirectBallSensor` reporting the ball centre in the
  plane (x right, y up, relative to where the camera assumes the pivot: the true pivot is
  at `pivot_m`) with white noise of `noise_m` on each coordinate, and varphi as a camera
  pipeline trusting the encoder computes it (reading + atan2(x, y), continuous).
"""
from __future__ import annotations

import math

import numpy as np

from sim_hal.direct_drive import DirectBallSensor, DirectDrive
from sim_hal.plant import PlantConfig

COULOMB_V0_RAD_S = 0.05


class FrameOnlyPlant:
    """The frame alone (FramePlant; ball_angle_rad is NaN: no ball). J: the true inertia
    (PlantConfig.inertia_error applied on top), friction and noise from cfg."""

    def __init__(self, inertia_kgm2: float, cfg: PlantConfig = PlantConfig(),
                 angle_rad: float = 0.0, velocity_rad_s: float = 0.0) -> None:
        self.J = float(inertia_kgm2) * (1.0 + cfg.inertia_error)
        if not self.J > 0:
            raise ValueError("inertia_kgm2 must be > 0")
        self.b = cfg.viscous_frame_nms if cfg.friction else 0.0
        self.c = cfg.coulomb_frame_nm if cfg.friction else 0.0
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self.x = [float(angle_rad), float(velocity_rad_s)]
        self._t = 0.0
        self.torque_nm = 0.0

    def _acc(self, v: float, u: float) -> float:
        return (u - self.b * v - self.c * math.tanh(v / COULOMB_V0_RAD_S)) / self.J

    def step(self, torque_nm: float, dt_s: float) -> None:
        if dt_s <= 0:
            return
        u = float(torque_nm)
        if self.cfg.torque_noise_nm:
            u += float(self._rng.normal(0.0, self.cfg.torque_noise_nm))
        self.torque_nm = u
        n = max(1, math.ceil(dt_s / self.cfg.max_substep_s - 1e-9))
        h = dt_s / n
        q, v = self.x
        acc = self._acc
        for _ in range(n):
            k1 = acc(v, u)
            k2 = acc(v + 0.5 * h * k1, u)
            k3 = acc(v + 0.5 * h * k2, u)
            k4 = acc(v + h * k3, u)
            q += h * (v + h / 6.0 * (k1 + k2 + k3))
            v += h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.x = [q, v]
        self._t += dt_s

    @property
    def t_s(self) -> float:
        return self._t

    @property
    def frame_angle_rad(self) -> float:
        return self.x[0]

    @property
    def frame_velocity_rad_s(self) -> float:
        return self.x[1]

    @property
    def ball_angle_rad(self) -> float:
        return math.nan


class OffsetEncoder:
    """A FramePlant whose frame angle reads `offset_rad` less than the true one; every
    other attribute is the wrapped plant's (`inner`)."""

    def __init__(self, plant, offset_rad: float = 0.0) -> None:
        self.inner = plant
        self.offset_rad = float(offset_rad)

    def step(self, torque_nm: float, dt_s: float) -> None:
        self.inner.step(torque_nm, dt_s)

    @property
    def t_s(self) -> float:
        return self.inner.t_s

    @property
    def frame_angle_rad(self) -> float:
        return self.inner.frame_angle_rad - self.offset_rad

    @property
    def frame_velocity_rad_s(self) -> float:
        return self.inner.frame_velocity_rad_s

    @property
    def ball_angle_rad(self) -> float:
        return self.inner.ball_angle_rad

    def __getattr__(self, name):
        return getattr(self.inner, name)


class RigCamera(DirectBallSensor):
    """The ball in the camera's plane coordinates (see the module docstring).

    drive: a DirectDrive whose plant is an `OffsetEncoder` (or any FramePlant: no offset);
    centre_path: the true plant's `CentrePath`; pivot_m: where the true pivot is in the
    camera's coordinates, m; noise_m: 1 sigma per coordinate, m; rate_hz, delay_s, seed as
    `DirectBallSensor`.
    """

    def __init__(self, drive: DirectDrive, centre_path, rate_hz: float = 190.0,
                 delay_s: float = 0.0, pivot_m=(0.0, 0.0), noise_m: float = 0.0,
                 seed: int = 0) -> None:
        super().__init__(drive, rate_hz, delay_s, centre_path=centre_path, seed=seed)
        self.pivot_m = (float(pivot_m[0]), float(pivot_m[1]))
        self.noise_m = float(noise_m)
        self._gauss = np.random.default_rng(seed + 7919).normal
        self._varphi_prev = math.nan

    def observe(self, t_s: float, plant) -> None:
        ch = self.channel
        if t_s + 1e-12 < ch.next_exposure_s:
            return
        phi = plant.ball_angle_rad
        if not math.isfinite(phi):
            ch.expose(t_s, math.nan)
            return
        inner = getattr(plant, "inner", plant)
        r = float(self.centre_path.r(phi))
        a = phi - inner.frame_angle_rad
        nx, ny = self._gauss(0.0, self.noise_m, 2) if self.noise_m else (0.0, 0.0)
        x = r * math.sin(a) + self.pivot_m[0] + nx
        y = r * math.cos(a) + self.pivot_m[1] + ny
        varphi = plant.frame_angle_rad + math.atan2(x, y)
        prev = self._varphi_prev
        if math.isfinite(prev):
            varphi += 2 * math.pi * round((prev - varphi) / (2 * math.pi))
        self._varphi_prev = varphi
        ch.expose(t_s, varphi, x, y)
