"""Helpers shared by the sub-commands: parsing option values, progress output, JSON
output, SIGTERM as an exception."""
from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time

from gains.config_validation import ConfigError


def floats(text: str, n: int | None = None, name: str = "value") -> tuple[float, ...]:
    """'20,1,1' -> (20.0, 1.0, 1.0); checks count and finiteness."""
    try:
        vals = tuple(float(t) for t in text.split(","))
    except ValueError:
        raise ConfigError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{name}: expected {n} numbers, got {len(vals)} ({text!r})")
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{name}: values must be finite, got {text!r}")
    return vals


class Progress:
    """Progress lines on stderr with elapsed time (quiet=True silences them)."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:6.2f} s] {msg}", file=sys.stderr, flush=True)


def emit_json(obj, dest: str | None, default=None) -> bool:
    """Write obj as JSON to file `dest`, or to stdout when dest is '-'.

    Returns True when it went to stdout (so the caller prints no human summary there).
    """
    import json
    if not dest:
        return False
    text = json.dumps(obj, indent=1, default=default)
    if dest == "-":
        print(text)
        return True
    from gains.files import atomic_write
    atomic_write(dest, text + "\n", "--json")
    return False


class Terminated(BaseException):
    """SIGTERM arrived: raised in the main thread by `sigterm_raises` so that `finally`
    blocks and context managers (child processes, pools, files) clean up. A
    BaseException, like KeyboardInterrupt, so `except Exception` does not swallow it."""


@contextlib.contextmanager
def sigterm_raises():
    """While inside, SIGTERM raises `Terminated` in the main thread (no-op elsewhere).
    `firmware_py.loop.ControlLoop` installs its own handler while it runs (a clean stop
    at the next tick, exit 143) and restores this one afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, frame):
        raise Terminated()
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def ignore_sigterm() -> None:
    """After a Terminated: let the clean-up (reaping children) finish undisturbed; the
    handler of `sigterm_raises` is restored when its block exits."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda signum, frame: None)
