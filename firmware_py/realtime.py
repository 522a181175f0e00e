"""Real-time set-up of the control loop's thread: SCHED_FIFO, CPU affinity, locked memory.

    RealtimeConfig -> apply_realtime(cfg) -> RealtimeReport (what was applied, warnings)

Each step is tried on its own; one that is not permitted (no CAP_SYS_NICE / rtprio limit,
no memlock limit) or not available is skipped with a warning saying how to allow it, and
the loop runs without it. Scheduling policy and affinity are set for the *calling thread*
(Linux applies `sched_setscheduler(0, ...)` / `sched_setaffinity(0, ...)` to the thread,
not the process): call it from the loop's thread after the helper threads (CAN receive,
camera) were started, so they keep the normal policy. `mlockall` is process-wide.
`restore()` puts policy and affinity back (for benchmarks that compare both).

`host_realtime_facts()` reports the kernel (PREEMPT_RT or not) and the user's limits for
`bfly check`. Linux only; elsewhere every step is a warning.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import resource
from dataclasses import dataclass, field
from typing import Literal

MCL_CURRENT, MCL_FUTURE = 1, 2
_POLICIES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR", "other": "SCHED_OTHER"}


@dataclass(frozen=True)
class RealtimeConfig:
    """[realtime]: how the loop thread is scheduled.

    enabled: apply anything at all (false: the loop runs as any process).
    sched_policy: "fifo" (SCHED_FIFO), "rr" or "other". priority: 1..99 for fifo/rr
      (ros2_control uses 50; above the kernel's threaded IRQs at 50 is not advised).
    cpu_affinity: CPUs the loop thread may run on (empty: leave). lock_memory: mlockall
      (no page faults in the loop).
    """

    enabled: bool = False
    sched_policy: Literal["fifo", "rr", "other"] = "fifo"
    priority: int = 50
    cpu_affinity: tuple[int, ...] = ()
    lock_memory: bool = True

    def __post_init__(self) -> None:
        if self.sched_policy not in _POLICIES:
            raise ValueError(f"sched_policy must be one of {sorted(_POLICIES)}, got {self.sched_policy!r}")
        if isinstance(self.priority, bool) or not 1 <= self.priority <= 99:
            raise ValueError(f"priority must be 1..99, got {self.priority!r}")
        if any(isinstance(c, bool) or c < 0 for c in self.cpu_affinity):
            raise ValueError(f"cpu_affinity must list CPU numbers >= 0, got {self.cpu_affinity!r}")


@dataclass
class RealtimeReport:
    """What apply_realtime did: applied (name -> value), warnings (one line each)."""

    applied: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _saved: tuple | None = None

    def as_dict(self) -> dict:
        return {"applied": dict(self.applied), "warnings": list(self.warnings)}

    def restore(self) -> None:
        """Back to the policy and affinity the thread had before (mlockall stays)."""
        if self._saved is None:
            return
        policy, param, cpus = self._saved
        try:
            os.sched_setscheduler(0, policy, os.sched_param(param))
        except OSError:
            pass
        if cpus is not None:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError:
                pass
        self._saved = None


def _mlockall() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _apply_policy(cfg: RealtimeConfig, rep: RealtimeReport) -> None:
    name = _POLICIES[cfg.sched_policy]
    if cfg.sched_policy == "other":
        rep.applied["sched_policy"] = name
        return
    try:
        os.sched_setscheduler(0, getattr(os, name), os.sched_param(cfg.priority))
    except (OSError, AttributeError) as exc:
        rep.warnings.append(
            f"{name} priority {cfg.priority} not applied ({exc}): the loop runs with the normal "
            "scheduler. Allow it: run as root, or add `@realtime - rtprio 99` to "
            "/etc/security/limits.conf and the user to group realtime (log in again)")
        return
    rep.applied["sched_policy"] = name
    rep.applied["priority"] = cfg.priority


def _apply_affinity(cfg: RealtimeConfig, rep: RealtimeReport) -> None:
    if not cfg.cpu_affinity:
        return
    try:
        os.sched_setaffinity(0, set(cfg.cpu_affinity))
    except (OSError, AttributeError, ValueError) as exc:
        rep.warnings.append(f"CPU affinity {list(cfg.cpu_affinity)} not applied ({exc}); "
                            f"CPUs here: {sorted(os.sched_getaffinity(0))}")
        return
    rep.applied["cpu_affinity"] = sorted(cfg.cpu_affinity)


def _apply_mlock(cfg: RealtimeConfig, rep: RealtimeReport) -> None:
    if not cfg.lock_memory:
        return
    try:
        _mlockall()
    except (OSError, AttributeError) as exc:
        rep.warnings.append(
            f"mlockall not applied ({exc}): pages may fault in the loop. Allow it: root, or "
            "`@realtime - memlock unlimited` in /etc/security/limits.conf")
        return
    rep.applied["lock_memory"] = True


def apply_realtime(cfg: RealtimeConfig) -> RealtimeReport:
    """Apply cfg to the calling thread (see module doc); never raises for a refusal."""
    rep = RealtimeReport()
    if not cfg.enabled:
        return rep
    if platform.system() != "Linux":
        rep.warnings.append(f"real-time set-up is Linux only (this is {platform.system()})")
        return rep
    try:
        cpus = os.sched_getaffinity(0)
    except OSError:
        cpus = None
    rep._saved = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, cpus)
    _apply_policy(cfg, rep)
    _apply_affinity(cfg, rep)
    _apply_mlock(cfg, rep)
    return rep


def _limit(which) -> str:
    soft, _ = resource.getrlimit(which)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


def host_realtime_facts() -> dict:
    """Kernel and limits: kernel (uname -v), preempt_rt (bool), preempt (the model the
    version string names), root, rtprio / memlock limits (soft; 'unlimited' or a number)."""
    version = platform.version()
    try:
        with open("/sys/kernel/realtime") as fh:
            rt = fh.read().strip() == "1"
    except OSError:
        rt = "PREEMPT_RT" in version
    model = next((m for m in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT") if m in version), "none")
    return {"kernel": f"{platform.release()} {version}", "preempt_rt": rt, "preempt": model,
            "root": os.geteuid() == 0, "rtprio_limit": _limit(resource.RLIMIT_RTPRIO),
            "memlock_limit": _limit(resource.RLIMIT_MEMLOCK)}
