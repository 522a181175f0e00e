"""What a test may leave behind: threads, file descriptors, child processes (Linux /proc)."""
from __future__ import annotations

import os
import threading
import time


def open_fds() -> set[str]:
    """This process's open file descriptors (empty where /proc is absent)."""
    return set(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else set()


def leaked_fds(before: set[str]) -> set[str]:
    """Descriptors opened since `before` that are still open."""
    return {fd for fd in open_fds() - before if os.path.exists(f"/proc/self/fd/{fd}")}


def children() -> set[str]:
    """Pids of this process's children."""
    path = f"/proc/{os.getpid()}/task/{os.getpid()}/children"
    try:
        with open(path) as fh:
            return set(fh.read().split())
    except OSError:
        return set()


def new_threads(before, timeout_s: float, poll_s: float = 0.02) -> list:
    """Threads alive now that were not in `before`, after waiting up to timeout_s for
    them to finish (closing a bus or a server ends its threads a moment later)."""
    deadline = time.monotonic() + timeout_s
    while True:
        extra = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not extra or time.monotonic() >= deadline:
            return extra
        time.sleep(poll_s)
