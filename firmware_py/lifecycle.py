"""The run-time lifecycle: CONFIGURED -> ARMED -> ACTIVE -> STOPPED (ros2_control style).

- CONFIGURED: built and checked, devices untouched by the loop.
- ARMED: the drive is in torque control at zero torque; the loop reads the encoder and
  the ball and waits for `controller.ready(...)`. Torque is *not* allowed.
- ACTIVE: torque allowed (after the safety checks).
- STOPPED: terminal; the loop has written zero torque and disarmed the drive.

Every error is a transition to STOPPED carrying a reason and an `ExitCode`; only ACTIVE
allows torque. Allowed transitions are explicit (`ALLOWED`); anything else raises
`IllegalTransition`. A Lifecycle holds no clock: callers pass the time of each event.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class LifecycleState(enum.IntEnum):
    """Loop states (the int value is what telemetry records in column `state`)."""

    CONFIGURED = 0
    ARMED = 1
    ACTIVE = 2
    STOPPED = 3


class ExitCode(enum.IntEnum):
    """Why a run ended; the process exit status of `bfly run`.

    1 and 2 are left to Python (uncaught exception) and argparse (usage).
    128 + signal number follows the shell convention for signals.
    """

    OK = 0                  #: duration reached (normal end)
    CONTROLLER_STOP = 3     #: the controller asked to stop (e.g. "left the tube")
    DRIVE_FAULT = 4         #: driver/ball-sensor exception or the drive reports an error
    CONTROLLER_ERROR = 5    #: an exception inside the controller (or bad telemetry fields)
    WATCHDOG = 6            #: encoder stale or ball lost
    ARM_TIMEOUT = 7         #: never ready within arm_timeout_s
    UNSAFE_OUTPUT = 8       #: the controller produced a non-finite torque
    INTERNAL_ERROR = 9      #: an exception in the loop itself (e.g. telemetry write failed)
    INTERRUPTED = 130       #: SIGINT (or KeyboardInterrupt)
    TERMINATED = 143        #: SIGTERM


ALLOWED: dict[LifecycleState, frozenset[LifecycleState]] = {
    LifecycleState.CONFIGURED: frozenset({LifecycleState.ARMED, LifecycleState.STOPPED}),
    LifecycleState.ARMED: frozenset({LifecycleState.ACTIVE, LifecycleState.STOPPED}),
    LifecycleState.ACTIVE: frozenset({LifecycleState.STOPPED}),
    LifecycleState.STOPPED: frozenset(),
}


class IllegalTransition(RuntimeError):
    """A lifecycle transition that `ALLOWED` does not list."""


@dataclass(frozen=True, slots=True)
class Transition:
    """One lifecycle event: at t_s (loop clock, s) from -> to, with a reason."""

    t_s: float
    from_state: LifecycleState
    to_state: LifecycleState
    reason: str


class Lifecycle:
    """The loop's state machine. Not thread-safe (owned by the loop thread)."""

    def __init__(self) -> None:
        self.state = LifecycleState.CONFIGURED
        self.transitions: list[Transition] = []
        self.stop_reason: str | None = None
        self.exit_code: ExitCode | None = None

    @property
    def torque_allowed(self) -> bool:
        """True only in ACTIVE."""
        return self.state is LifecycleState.ACTIVE

    @property
    def stopped(self) -> bool:
        return self.state is LifecycleState.STOPPED

    def _go(self, to: LifecycleState, t_s: float, reason: str) -> None:
        if to not in ALLOWED[self.state]:
            raise IllegalTransition(f"{self.state.name} -> {to.name} is not allowed ({reason})")
        self.transitions.append(Transition(float(t_s), self.state, to, reason))
        self.state = to

    def arm(self, t_s: float, reason: str = "drive armed, zero torque") -> None:
        """CONFIGURED -> ARMED."""
        self._go(LifecycleState.ARMED, t_s, reason)

    def activate(self, t_s: float, reason: str = "ready") -> None:
        """ARMED -> ACTIVE (torque allowed)."""
        self._go(LifecycleState.ACTIVE, t_s, reason)

    def stop(self, t_s: float, reason: str, code: ExitCode) -> bool:
        """Any state -> STOPPED with a reason and exit code.

        Returns True if this call stopped it; False if it was already STOPPED (the first
        reason and code are kept: the first error is the cause).
        """
        if self.state is LifecycleState.STOPPED:
            return False
        self._go(LifecycleState.STOPPED, t_s, reason)
        self.stop_reason = reason
        self.exit_code = ExitCode(code)
        return True
