"""Real-time set-up of the control loop and the threads that feed it: SCHED_FIFO, CPU
affinity, locked memory.

    RealtimeConfig -> apply_realtime(cfg, io_threads, transport_threads) -> RealtimeReport

Each step is tried on its own; one that is not permitted (no CAP_SYS_NICE / rtprio limit,
no memlock limit) or not available is skipped with a warning saying how to allow it, and
the loop runs without it. Linux schedules threads, not processes: the policy is set per
thread id (`sched_setscheduler(tid, ...)`), for

- the *calling thread* - the loop's - at `priority` (and the CPU affinity);
- the *I/O threads* that hand the loop its samples (`io_threads`: the CAN receive thread,
  a camera's capture threads) at `io_priority` (default one above the loop's): they wake
  for a frame, stamp and queue it and sleep again, so above the loop they never wait for
  its computation, and above everything at normal policy a busy host does not age them;
- the *fleet transport's* threads (`transport_threads`: Zenoh's runtime threads, which
  carry the peers' self-times the reference stage reads) at `transport_priority`
  (default one below the loop's: a peer message can wait for the tick, a tick not for it).

Call it once those threads exist and after the heavy start-up (imports, gain table,
sessions): a process at FIFO from its start starves the host's other real-time work for a
second. Threads created later inherit the policy of the thread that creates them (Zenoh's
runtime grows its pools from its own threads). `mlockall` is process-wide. The report
holds what the kernel says each thread now runs at (read back, not assumed); `restore()`
puts every thread's policy and the affinity back (for benchmarks that compare both).

`host_realtime_facts()` reports the kernel (PREEMPT_RT or not) and the user's limits for
`bfly check`. Linux only; elsewhere every step is a warning.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import resource
import threading
from dataclasses import dataclass, field
from typing import Literal

MCL_CURRENT, MCL_FUTURE = 1, 2
_POLICIES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR", "other": "SCHED_OTHER"}


@dataclass(frozen=True)
class RealtimeConfig:
    """[realtime]: how the loop thread and the threads feeding it are scheduled.

    enabled: apply anything at all (false: the loop runs as any process).
    sched_policy: "fifo" (SCHED_FIFO), "rr" or "other". priority: 1..99 for fifo/rr, the
      loop thread's (ros2_control uses 50; above the kernel's threaded IRQs at 50 is not
      advised). io_priority: the I/O threads' (CAN receive, camera capture); 0: priority + 1
      (at most 99). transport_priority: the fleet transport's threads (Zenoh); 0: priority
      - 1 (at least 1). cpu_affinity: CPUs the loop thread may run on (empty: leave).
      lock_memory: mlockall (no page faults in the loop).
    """

    enabled: bool = False
    sched_policy: Literal["fifo", "rr", "other"] = "fifo"
    priority: int = 50
    io_priority: int = 0
    transport_priority: int = 0
    cpu_affinity: tuple[int, ...] = ()
    lock_memory: bool = True

    def __post_init__(self) -> None:
        if self.sched_policy not in _POLICIES:
            raise ValueError(f"sched_policy must be one of {sorted(_POLICIES)}, got {self.sched_policy!r}")
        if isinstance(self.priority, bool) or not 1 <= self.priority <= 99:
            raise ValueError(f"priority must be 1..99, got {self.priority!r}")
        for k in ("io_priority", "transport_priority"):
            v = getattr(self, k)
            if isinstance(v, bool) or not 0 <= v <= 99:
                raise ValueError(f"{k} must be 1..99 (0: derived from priority), got {v!r}")
        if any(isinstance(c, bool) or c < 0 for c in self.cpu_affinity):
            raise ValueError(f"cpu_affinity must list CPU numbers >= 0, got {self.cpu_affinity!r}")


@dataclass
class RealtimeReport:
    """What apply_realtime did: applied (name -> value), warnings (one line each)."""

    applied: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _saved: tuple | None = None

    _saved_threads: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"applied": dict(self.applied), "warnings": list(self.warnings)}

    def restore(self) -> None:
        """Back to the policy and affinity the threads had before (mlockall stays)."""
        for tid, (policy, param) in self._saved_threads.items():
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(param))
            except OSError:                 # the thread has ended
                pass
        self._saved_threads = {}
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


def io_priority(cfg: RealtimeConfig) -> int:
    """The I/O threads' priority: cfg.io_priority, or one above the loop's (<= 99)."""
    return cfg.io_priority or min(99, cfg.priority + 1)


def transport_priority(cfg: RealtimeConfig) -> int:
    """The fleet transport's priority: cfg.transport_priority, or one below the loop's."""
    return cfg.transport_priority or max(1, cfg.priority - 1)


def thread_policy(tid: int) -> tuple[str, int] | None:
    """(policy name, priority) the kernel runs thread `tid` at, None if it is gone."""
    try:
        pol, prio = os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority
    except OSError:
        return None
    names = {getattr(os, v): v for v in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH",
                                        "SCHED_IDLE") if hasattr(os, v)}
    return names.get(pol, str(pol)), prio


def native_threads(names: str = "") -> list[tuple[str, int]]:
    """(name, thread id) of this process's threads from /proc/self/task (Linux), those whose
    name (comm) matches the regular expression `names` in full ("" = all)."""
    import re
    out = []
    try:
        tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as fh:
                comm = fh.read().strip()
        except OSError:
            continue
        if not names or re.fullmatch(names, comm):
            out.append((comm, tid))
    return out


def _apply_threads(cfg: RealtimeConfig, rep: RealtimeReport, roles) -> None:
    """Each (role, priority, [(name, tid)]) of `roles` at cfg's policy; the loop thread's
    entry is recorded too. applied["threads"]: name -> {tid, role, policy, priority} as the
    kernel reports it afterwards; refusals are one warning line."""
    name = _POLICIES[cfg.sched_policy]
    threads = {"loop": {"tid": threading.get_native_id(), "role": "loop"}}
    refused = []
    for role, prio, members in roles:
        for tname, tid in members:
            key = tname if tname not in threads else f"{tname} ({tid})"
            threads[key] = {"tid": tid, "role": role}
            if cfg.sched_policy == "other":
                continue
            before = thread_policy(tid)
            try:
                os.sched_setscheduler(tid, getattr(os, name), os.sched_param(prio))
            except (OSError, AttributeError) as exc:
                refused.append(f"{tname} ({exc})")
                continue
            if before is not None:
                rep._saved_threads.setdefault(tid, (getattr(os, before[0], os.SCHED_OTHER),
                                                    before[1]))
    for rec in threads.values():
        now = thread_policy(rec["tid"])
        rec["policy"], rec["priority"] = now if now else ("gone", 0)
    rep.applied["threads"] = threads
    if refused:
        rep.warnings.append(f"{name} not applied to the threads feeding the loop: "
                            f"{', '.join(refused)}; they run with the normal scheduler")


def lock_memory(cfg: RealtimeConfig) -> RealtimeReport:
    """mlockall now, if cfg asks for it (the report to continue with apply_realtime's
    `locked=`): before the I/O threads start - locking a Python process's pages holds its
    address space for tens of ms (36-60 ms measured with numba and Zenoh loaded), and a
    receive thread that faults meanwhile hands the loop's first tick an old sample."""
    rep = RealtimeReport()
    if cfg.enabled and platform.system() == "Linux":
        _apply_mlock(cfg, rep)
    return rep


def apply_realtime(cfg: RealtimeConfig, io_threads=(), transport_threads=(),
                   locked: RealtimeReport | None = None) -> RealtimeReport:
    """Apply cfg to the calling thread (the loop's) and the given threads, each a
    sequence of (name, native thread id) (see module doc); never raises for a refusal.
    locked: the report of an earlier `lock_memory(cfg)` (memory is not locked again)."""
    rep = RealtimeReport() if locked is None else locked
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
    if io_threads or transport_threads:
        _apply_threads(cfg, rep, (("io", io_priority(cfg), list(io_threads)),
                                  ("transport", transport_priority(cfg), list(transport_threads))))
    _apply_affinity(cfg, rep)
    if locked is None:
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
