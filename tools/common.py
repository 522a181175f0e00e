"""Helpers shared by the sub-commands: parsing option values, progress output."""
from __future__ import annotations

import math
import sys
import time

from gains.strict import ConfigError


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
    with open(dest, "w") as fh:
        fh.write(text)
    return False
