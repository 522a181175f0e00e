"""Safety checks for the run-time loop: torque limiting and measurement watchdogs.

Pure functions of their arguments (no clock, no I/O, no state); they run in the control
loop on every tick and must stay cheap (a few hundred nanoseconds each).

- `limit_torque`: refuse non-finite torques (replaced by zero) and clip to the limit.
- `encoder_problem` / `ball_problem`: why a measurement is not usable *now* (missing,
  non-finite, stale), or None when it is.
- `drive_error`: the drive's own error report carried in an encoder sample.
- `check_torque_limit`: the configuration rule `0 <= limit <= hardware max`.
"""
from __future__ import annotations

import math

from gains.strict import ConfigError
from hal.interfaces import BallSample, DriveStatus, EncoderSample

_isfinite = math.isfinite

#: slack on age comparisons, s: an age of exactly the limit (up to float rounding) is OK
AGE_SLACK_S = 1e-9


def limit_torque(torque_nm: float, limit_nm: float) -> tuple[float, bool, bool]:
    """Make a requested torque safe to write.

    torque_nm: the controller's request, N*m (any float, possibly NaN/inf).
    limit_nm: the symmetric limit, N*m, finite and >= 0 (checked at configuration).
    Returns (torque_to_write_nm, clipped, non_finite): a non-finite request gives
    (0.0, False, True); a request beyond +-limit gives (+-limit, True, False).
    """
    if not _isfinite(torque_nm):
        return 0.0, False, True
    if torque_nm > limit_nm:
        return limit_nm, True, False
    if torque_nm < -limit_nm:
        return -limit_nm, True, False
    return float(torque_nm), False, False


def check_torque_limit(torque_limit_nm: float, hardware_torque_max_nm: float) -> None:
    """Raise ConfigError unless 0 <= torque_limit_nm <= hardware_torque_max_nm (both finite)."""
    if not (_isfinite(hardware_torque_max_nm) and hardware_torque_max_nm > 0):
        raise ConfigError(f"hardware_torque_max_nm must be finite and > 0, got {hardware_torque_max_nm!r}")
    if not (_isfinite(torque_limit_nm) and torque_limit_nm >= 0):
        raise ConfigError(f"torque_limit_nm must be finite and >= 0, got {torque_limit_nm!r}")
    if torque_limit_nm > hardware_torque_max_nm:
        raise ConfigError(f"torque_limit_nm = {torque_limit_nm} N*m is above the hardware maximum "
                          f"hardware_torque_max_nm = {hardware_torque_max_nm} N*m")


def sample_age_s(t_sample_s: float, now_s: float) -> float:
    """Age of a measurement taken at t_sample_s, seen at now_s (s; inf if t is not finite)."""
    if not _isfinite(t_sample_s):
        return math.inf
    return now_s - t_sample_s


def encoder_problem(sample: EncoderSample | None, now_s: float, max_age_s: float) -> str | None:
    """Why the encoder sample is not usable at now_s, or None if it is.

    Usable: present, finite timestamp/angle/velocity, age <= max_age_s. The drive's
    status is judged separately (`drive_error`, `drive_not_armed`).
    """
    if sample is None:
        return "no encoder sample"
    if not (_isfinite(sample.angle_rad) and _isfinite(sample.velocity_rad_s)):
        return f"encoder sample not finite (angle {sample.angle_rad!r}, velocity {sample.velocity_rad_s!r})"
    age = sample_age_s(sample.t, now_s)
    if age > max_age_s + AGE_SLACK_S:
        return f"encoder stale (age {age * 1e3:.3g} ms > {max_age_s * 1e3:.3g} ms)"
    return None


def drive_error(sample: EncoderSample | None) -> str | None:
    """The drive's error report in a sample (status ERROR or non-zero error bits), or None."""
    if sample is None:
        return None
    if sample.status == DriveStatus.ERROR or sample.error_code:
        return f"drive reports {sample.status.name} (error code 0x{sample.error_code:x})"
    return None


def drive_not_armed(sample: EncoderSample | None) -> str | None:
    """Why the drive is not yet accepting torque per its own report, or None.

    A drive that says IDLE is not ready; UNKNOWN (no heartbeat concept) is accepted.
    """
    if sample is not None and sample.status == DriveStatus.IDLE:
        return "drive reports IDLE (not in torque control yet)"
    return None


def ball_valid(sample: BallSample | None) -> bool:
    """True if the sample is present, finitely timestamped, has quality > 0 and a finite
    position: varphi_rad, or both x_m and y_m."""
    if sample is None or not _isfinite(sample.t) or not sample.quality > 0:
        return False
    if sample.varphi_rad is not None and _isfinite(sample.varphi_rad):
        return True
    return _isfinite(sample.x_m) and _isfinite(sample.y_m)


def ball_problem(last_valid_t_s: float | None, now_s: float, timeout_s: float) -> str | None:
    """Why the ball is considered lost at now_s, or None.

    last_valid_t_s: exposure time of the newest *valid* ball sample seen so far (s), or
    None if there has been none. Lost when there is none or it is older than timeout_s.
    """
    if last_valid_t_s is None:
        return "no ball sample"
    age = sample_age_s(last_valid_t_s, now_s)
    if age > timeout_s + AGE_SLACK_S:
        return f"ball lost (no valid sample for {age * 1e3:.4g} ms > {timeout_s * 1e3:.4g} ms)"
    return None
