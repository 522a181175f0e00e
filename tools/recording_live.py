"""Record a run to MCAP while it runs: a separate process follows the telemetry CSV(s).

The control loop already writes its CSV (`firmware_py.telemetry`: whole lines, one write per
`flush_every_rows` rows); `LiveRecording` starts `python -m tools.recording_live`, which
polls those files every `POLL_S`, turns each new complete line into MCAP messages
(`tools.recording.RobotRecorder`) and ends a chunk every `chunk_s`. The loop's process
does no recording work at all: no formatting, no compression, no GIL held for it (the
cost measured by `bfly bench control`, with and without `--record`). The recorder runs
at nice +10 so that it yields the CPU to the robot.

Endings: the recorder finishes the file (summary, fsync) and exits when every CSV has its
trailer; when the run's process is gone without one (SIGKILL, a crash: the recorder's
parent changes), it records what reached the CSV, logs "recording cut" and finishes;
SIGTERM gives the runs `TERM_GRACE_S` to write their trailers, then finishes; SIGINT is
ignored (Ctrl-C stops the run, whose trailer then ends the recording). A recorder killed
itself leaves the chunks it completed (`tools.recording_read` reports the cut).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tools.recording import RecordingWriter

__all__ = ["CsvFollower", "LiveRecording", "main", "POLL_S", "TERM_GRACE_S"]

POLL_S = 0.05
TERM_GRACE_S = 3.0


class CsvFollower:
    """Follows one telemetry CSV that may still grow, into a robot's channels.

    `poll(final=False)` reads what was appended since the last call (complete lines only;
    a file not there yet is waited for); `done` once the trailer line was read; `rows`.
    """

    def __init__(self, path, writer: RecordingWriter, fleet: str, robot) -> None:
        self.path, self.w, self.fleet, self.robot = Path(path), writer, fleet, robot
        self._fd: int | None = None
        self._rest = b""
        self._rec = None
        self._have_cols = False
        self.done = False
        self.skipped = 0

    @property
    def rows(self) -> int:
        return self._rec.rows if self._rec is not None else 0

    def poll(self, final: bool = False) -> int:
        """Record the new complete lines; returns how many were read."""
        if self.done:
            return 0
        if self._fd is None:
            try:
                self._fd = os.open(self.path, os.O_RDONLY)
            except FileNotFoundError:
                return 0
        n = 0
        while True:
            data = os.read(self._fd, 1 << 20)
            if not data:
                break
            lines = (self._rest + data).split(b"\n")
            self._rest = lines.pop()
            for raw in lines:
                n += 1
                self._line(raw.decode("ascii", "replace"))
                self.w.maybe_flush()
                if self.done:
                    return n
        return n

    def _line(self, line: str) -> None:
        if line.startswith("#"):
            try:
                obj = json.loads(line[1:])
            except (ValueError, RecursionError):      # not JSON, or nested too deep to read
                return
            if self._rec is None and isinstance(obj, dict) and "trailer" not in obj:
                self._rec = self.w.robot(self.fleet, self.robot, obj)
            elif isinstance(obj, dict) and "trailer" in obj and self._rec is not None:
                self._rec.trailer(obj["trailer"] if isinstance(obj["trailer"], dict) else {})
                self.done = True
            return
        if self._rec is None:
            self._rec = self.w.robot(self.fleet, self.robot, {})
        if not self._have_cols:
            self._rec.columns(line.split(","))
            self._have_cols = True
        elif line and not self._rec.add_line(line):
            self.skipped += 1

    def rec_cut(self, reason: str) -> None:
        if self._rec is None:
            self._rec = self.w.robot(self.fleet, self.robot, {})
        self._rec.cut(reason)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _record(out: str, sources, metadata: dict, chunk_s: float, parent: int | None,
            frames=()) -> dict:
    """The recorder process's work (see module doc); returns its summary."""
    from tools.recording_frames import FrameFollower
    term = []
    signal.signal(signal.SIGTERM, lambda *_: term.append(time.monotonic()))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cut = None
    with RecordingWriter(out, metadata, chunk_s=chunk_s) as w:
        followers = [CsvFollower(p, w, f, r) for p, f, r in sources]
        by_robot = {(f.fleet, f.robot): f for f in followers}
        cams = [FrameFollower(d, w, by_robot[(fl, r)]) for d, fl, r in frames if (fl, r) in by_robot]
        while True:
            for f in followers:
                f.poll()
            for c in cams:
                c.poll()
            w.maybe_flush()
            if all(f.done for f in followers):
                break
            if parent is not None and os.getppid() != parent:
                cut = "the run's process ended without closing its telemetry (killed?)"
            elif term and time.monotonic() - term[0] > TERM_GRACE_S:
                cut = f"the recorder was stopped (SIGTERM) and the run did not end within {TERM_GRACE_S:g} s"
            if cut:
                for f in followers:
                    f.poll(final=True)
                    if not f.done:
                        f.rec_cut(cut)
                break
            time.sleep(POLL_S)
        for c in cams:
            c.poll()
        for f in followers:
            f.close()
        summary = {"path": out, "messages": w.messages, "cut": cut,
                   "rows": {f"/bfly/{f.fleet}/{f.robot}": f.rows for f in followers}}
        if cams:
            summary["frames"] = {f"/bfly/{c.csv.fleet}/{c.csv.robot}": c.frames for c in cams}
    return summary


class LiveRecording:
    """The recorder process of one run (or fleet): `start()`, and after the run(s) closed
    their telemetry `finish()` (waits for the file, returns the recorder's summary dict).

    out: the .mcap path; sources: [(csv path, fleet, robot id)]; metadata: {name: dict};
    frames: [(directory, fleet, robot id)] of camera frames (`vision.frame_tap.FrameTap`)
    recorded on that robot's camera channel.
    """

    def __init__(self, out, sources, metadata: dict | None = None, chunk_s: float = 0.5,
                 frames=()) -> None:
        self.frames = [(str(d), str(f), str(r)) for d, f, r in frames]
        self.out = str(out)
        self.sources = [(str(p), str(f), str(r)) for p, f, r in sources]
        self.metadata = metadata or {}
        self.chunk_s = float(chunk_s)
        self._proc: subprocess.Popen | None = None

    def start(self) -> "LiveRecording":
        spec = json.dumps({"out": self.out, "sources": self.sources, "metadata": self.metadata,
                           "chunk_s": self.chunk_s, "parent": os.getpid(), "frames": self.frames},
                          default=str)
        self._proc = subprocess.Popen([sys.executable, "-m", "tools.recording_live"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._proc.stdin.write(spec)
        self._proc.stdin.close()
        self._proc.stdin = None
        return self

    def finish(self, timeout_s: float = 30.0, ended: bool = False) -> dict:
        """Wait for the recorder (it ends once every CSV has its trailer); past timeout_s
        it is sent SIGTERM (it records what there is, marks the cut). ended: the runs'
        processes are all gone: SIGTERM at once (it still reads every CSV to its end,
        then waits at most TERM_GRACE_S for a trailer that is not there)."""
        p = self._proc
        if p is None:
            return {}
        if ended:
            p.terminate()
        try:
            out, _ = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.terminate()
            out, _ = p.communicate(timeout=TERM_GRACE_S + 10.0)
        self._proc = None
        for d, _, _ in self.frames:      # the frame files are removed once recorded
            for leftover in Path(d).glob("*.part"):
                leftover.unlink(missing_ok=True)
            try:
                Path(d).rmdir()
            except OSError:
                pass
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return {"path": self.out, "error": f"the recorder exited {p.returncode} without a summary"}


def main() -> int:
    argparse.ArgumentParser(description="bfly's MCAP recorder (started by --record)").parse_args()
    spec = json.loads(sys.stdin.read())
    sys.stdin.close()
    try:
        os.nice(10)
    except OSError:
        pass
    summary = _record(spec["out"], spec["sources"], spec.get("metadata") or {},
                      float(spec.get("chunk_s", 0.5)), spec.get("parent"), spec.get("frames") or ())
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
