"""One recorded run of a rig as arrays: the `Segment` every reader returns and every fit takes.

Times are seconds on the run's own clock (the loop's clock for bfly telemetry, the lab
controller's t for its log); angles in radians, torque in N*m. Camera samples are the
*new* samples only (a value repeated between camera frames is not a sample); a tick with
no ball seen contributes none.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Segment:
    """One run.

    source: where it was read from (a path); index: the run's number in that file (0-based);
    kind: "bfly" (bfly telemetry) or "lab" (the lab controller's log).
    t_s (n,): tick times, s, increasing. torque_nm (n,): the torque commanded at each tick
      (held to the next one). vartheta_rad (n,), dvartheta_rad_s (n,): the encoder's frame
      angle (multi-turn, continuous) and velocity at the tick.
    cam_t_s (m,): time of each new camera sample, s (exposure time where the source has it,
      else the first tick that showed it). cam_x_m, cam_y_m (m,): ball centre relative to
      the pivot in the plane (x right, y up as the camera sees it), m, NaN where the source
      gives only an angle. cam_varphi_rad (m,): the ball angle the source reported with the
      sample (NaN where none).
    meta: free-form facts about the run (format, counts of skipped lines, ...).
    """

    source: str
    index: int
    kind: str
    t_s: np.ndarray
    torque_nm: np.ndarray
    vartheta_rad: np.ndarray
    dvartheta_rad_s: np.ndarray
    cam_t_s: np.ndarray
    cam_x_m: np.ndarray
    cam_y_m: np.ndarray
    cam_varphi_rad: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.t_s)
        for name in ("torque_nm", "vartheta_rad", "dvartheta_rad_s"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"segment {name} has {len(getattr(self, name))} values for {n} ticks")
        m = len(self.cam_t_s)
        for name in ("cam_x_m", "cam_y_m", "cam_varphi_rad"):
            if len(getattr(self, name)) != m:
                raise ValueError(f"segment {name} has {len(getattr(self, name))} values for {m} samples")

    @property
    def n_ticks(self) -> int:
        return len(self.t_s)

    @property
    def has_ball(self) -> bool:
        """Whether the camera saw a ball at any time of the run."""
        return len(self.cam_t_s) > 0

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0

    @property
    def label(self) -> str:
        return f"{self.source}#{self.index}"

    def camera_rate_hz(self) -> float:
        """Median rate of the new camera samples, Hz (NaN with fewer than two)."""
        if len(self.cam_t_s) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.cam_t_s)))

    def frame_at(self, t):
        """(vartheta, dvartheta) interpolated at times t (array), from the ticks."""
        t = np.asarray(t, dtype=float)
        return (np.interp(t, self.t_s, self.vartheta_rad),
                np.interp(t, self.t_s, self.dvartheta_rad_s))
