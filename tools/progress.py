"""Progress with an ETA for long commands (`bfly compare`, `report`, `fleet`, `sim`, ...).

    bar = Progress(total, "compare")      # total: any unit (jobs, simulated seconds)
    bar.update(1)  /  bar.set(12.5)       # advance by n / to a value
    bar.note("bisection ...")             # a message line that does not break the bar
    bar.close()                           # (or use it as a context manager)

On a terminal (stderr is a TTY) one line is redrawn in place, at most 10 times a second:
``compare [########------------]  40%  8/20  0:12 elapsed, ETA 0:18``. Otherwise (a log, a
pipe, CI) plain lines: one each time another 10 % is done, and the notes. The ETA is the
elapsed time scaled by what is left (constant rate). quiet=True prints nothing.
`StepProgress` is the same bar advanced one step per message (a command's named phases).
"""
from __future__ import annotations

import sys
import time


def _hms(s: float) -> str:
    s = max(0, int(round(s)))
    h, rem = divmod(s, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}" if h else f"{rem // 60}:{rem % 60:02d}"


class Progress:
    """A progress bar on a terminal, plain lines elsewhere (see the module doc)."""

    WIDTH = 24

    def __init__(self, total: float, label: str = "", stream=None, quiet: bool = False,
                 clock=time.monotonic) -> None:
        self.total = float(total) if total and total > 0 else 1.0
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.clock = clock
        self.t0 = clock()
        self.done = 0.0
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self._last_draw = -1.0
        self._next_pct = 10
        self._drawn = False
        self.closed = False

    # -- input --------------------------------------------------------------------------
    def update(self, n: float = 1) -> None:
        self.set(self.done + n)

    def set(self, value: float) -> None:
        self.done = min(max(float(value), 0.0), self.total)
        self._show()

    def __call__(self, msg: str) -> None:
        """As a `progress(msg)` callback: a note."""
        self.note(msg)

    def note(self, msg: str) -> None:
        """A message line (above the bar on a terminal)."""
        if self.quiet:
            return
        if self.tty and self._drawn:
            self.stream.write("\r\x1b[2K")
        self.stream.write(f"{self.label}: {msg}\n" if self.label else f"{msg}\n")
        self._drawn = False
        self._show(force=True)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.quiet:
            return
        if self.tty:
            self._draw(force=True)
            self.stream.write("\n")
        else:
            self.stream.write(f"{self.label} done in {_hms(self.clock() - self.t0)}\n")
        self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- output -------------------------------------------------------------------------
    def _count(self) -> str:
        f = lambda v: f"{v:.0f}" if self.total >= 10 or v == int(v) else f"{v:.1f}"  # noqa: E731
        return f"{f(self.done)}/{f(self.total)}"

    def text(self) -> str:
        """The bar's line (without the carriage return)."""
        frac = self.done / self.total
        elapsed = self.clock() - self.t0
        eta = "?" if self.done <= 0 else _hms(elapsed * (self.total - self.done) / self.done)
        fill = int(round(frac * self.WIDTH))
        bar = "#" * fill + "-" * (self.WIDTH - fill)
        return (f"{self.label} [{bar}] {100 * frac:3.0f}%  {self._count()}  "
                f"{_hms(elapsed)} elapsed, ETA {eta}")

    def _show(self, force: bool = False) -> None:
        if self.quiet or self.closed:
            return
        if self.tty:
            self._draw(force)
            return
        pct = 100.0 * self.done / self.total
        if pct >= self._next_pct and pct < 100.0:
            while self._next_pct <= pct:
                self._next_pct += 10
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def _draw(self, force: bool = False) -> None:
        now = self.clock()
        if not force and now - self._last_draw < 0.1:
            return
        self._last_draw = now
        self.stream.write("\r\x1b[2K" + self.text())
        self.stream.flush()
        self._drawn = True


class StepProgress(Progress):
    """Progress of `total` named phases: calling it with a message notes the message and
    counts one step done (for commands that already print one line per phase)."""

    _calls = 0

    def __call__(self, msg: str) -> None:
        """A phase starts: the ones before it are done."""
        self.done = min(float(self._calls), self.total)
        self._calls += 1
        self.note(msg)
