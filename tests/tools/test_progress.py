"""tools.progress: a bar with an ETA on a terminal, plain lines elsewhere."""
from __future__ import annotations

import io

from tools.progress import Progress, StepProgress


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_plain_lines_every_ten_percent_with_eta():
    out, clock = io.StringIO(), _Clock()
    bar = Progress(20, "compare", stream=out, clock=clock)
    for _ in range(20):
        clock.t += 1.5
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 10                       # 10 %, 20 %, ..., 90 %, then "done"
    assert lines[0] == "compare [##----------------------]  10%  2/20  0:03 elapsed, ETA 0:27"
    assert lines[4].startswith("compare [############------------]  50%  10/20  0:15 elapsed, ETA 0:15")
    assert lines[-1] == "compare done in 0:30"


def test_terminal_redraws_one_line_and_notes_go_above():
    out, clock = _Tty(), _Clock()
    bar = Progress(10.0, "sim", stream=out, clock=clock)
    clock.t += 2
    bar.set(5.0)
    bar.note("halfway")
    clock.t += 2
    bar.set(10.0)
    bar.close()
    text = out.getvalue()
    assert "\n" not in text.split("sim: halfway\n")[0]          # the bar is redrawn with \r
    assert "sim: halfway\n" in text
    assert text.endswith("sim [########################] 100%  10/10  0:04 elapsed, ETA 0:00\n")


def test_steps_count_phases_before_the_current_one_and_quiet_prints_nothing():
    out = io.StringIO()
    steps = StepProgress(3, "report", stream=out, clock=_Clock())
    steps("one")
    assert steps.done == 0
    steps("two")
    steps("three")
    assert steps.done == 2
    assert "report: one" in out.getvalue()
    q = io.StringIO()
    bar = Progress(5, "x", stream=q, quiet=True)
    bar.update(5)
    bar("note")
    bar.close()
    assert q.getvalue() == ""
