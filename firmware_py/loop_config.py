"""`LoopConfig`: the run-time loop's settings (SI units in the names), validated on creation;
`gc_frozen`: its `gc_freeze` setting applied around a run."""
from __future__ import annotations

import contextlib
import gc
import math
import time
from dataclasses import dataclass
from typing import Literal

from firmware_py import safety
from gains.config_validation import ConfigError

__all__ = ["LoopConfig", "gc_frozen"]


@dataclass(frozen=True)
class LoopConfig:
    """Run-time loop settings (SI units in the names). Invalid values raise ConfigError.

    rate_hz: tick rate (> 0). duration_s: total run time from the first tick (inf = until
    stopped). torque_limit_nm: symmetric clip, must be <= hardware_torque_max_nm.
    encoder_stale_periods: encoder age limit in tick periods. ball_timeout_s: no valid ball
    sample for this long -> stop. arm_timeout_s: max wait in ARMED. overrun_policy: "skip".
    gc_freeze: collect once and `gc.freeze()` everything alive before the first tick
    (unfrozen when the loop ends), so the cyclic garbage collector's full passes scan only
    what the run allocates, not the libraries' ~10^5-10^6 objects: unfrozen, one such pass
    took 13-38 ms in a `bfly run` over slcan (measured with gc.callbacks), 7-19 periods at
    500 Hz with the interpreter held.
    """

    rate_hz: float = 500.0
    duration_s: float = math.inf
    torque_limit_nm: float = 0.1
    hardware_torque_max_nm: float = 0.5
    encoder_stale_periods: float = 3.0
    ball_timeout_s: float = 0.5
    arm_timeout_s: float = 5.0
    overrun_policy: Literal["skip"] = "skip"
    gc_freeze: bool = True

    def __post_init__(self) -> None:
        def positive(name: str, allow_inf: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) \
                    or v <= 0 or (math.isinf(v) and not allow_inf):
                raise ConfigError(f"{name} must be {'> 0' if allow_inf else 'finite and > 0'}, got {v!r}")
        positive("rate_hz")
        positive("duration_s", allow_inf=True)
        positive("encoder_stale_periods")
        positive("ball_timeout_s", allow_inf=True)
        positive("arm_timeout_s", allow_inf=True)
        safety.check_torque_limit(self.torque_limit_nm, self.hardware_torque_max_nm)
        if self.overrun_policy != "skip":
            raise ConfigError(f"overrun_policy must be 'skip', got {self.overrun_policy!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


#: how long the I/O threads get to catch up after the collection (s)
_CATCH_UP_S = 0.02


@contextlib.contextmanager
def gc_frozen(enabled: bool):
    """gc.collect() + gc.freeze() for the duration (see LoopConfig.gc_freeze), then a
    short sleep: the collection holds the interpreter (50-250 ms in a process with a large
    heap: numba, Zenoh, a test session), so a receive thread that is already running (an
    open CAN driver's) could not take the frames that arrived meanwhile, and the first tick
    would see its newest sample that old ("encoder stale"); the sleep lets it catch up."""
    if not enabled:
        yield
        return
    gc.collect()
    gc.freeze()
    time.sleep(_CATCH_UP_S)
    try:
        yield
    finally:
        gc.unfreeze()
