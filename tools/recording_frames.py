"""Camera frames into a recording: `FrameFollower` picks up the JPEG files a
`vision.frame_tap.FrameTap` writes (`<exposure ns on the loop clock>.jpg`) and records
each as a `foxglove.CompressedImage` (JSON; the JPEG base64-encoded) on the robot's
/bfly/<fleet>/<robot>/camera channel, its time the exposure on the Unix clock (the same
offset as the robot's ticks). Files are removed once recorded."""
from __future__ import annotations

import base64
import json
from pathlib import Path

from tools.recording import topic

__all__ = ["FrameFollower", "COMPRESSED_IMAGE_SCHEMA"]

#: foxglove.CompressedImage (JSON): Foxglove's Image panel shows it
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string", "description": "jpeg"}}}


class FrameFollower:
    """Frames of one robot (directory), recorded once its CSV follower knows the clock
    offset (the robot's header or first tick). `frames`: how many were recorded."""

    def __init__(self, directory, writer, csv_follower) -> None:
        self.dir, self.w, self.csv = Path(directory), writer, csv_follower
        self._ch = None
        self.frames = 0

    def poll(self) -> int:
        rec = self.csv._rec
        offset = getattr(rec, "_offset", None) if rec is not None else None
        if offset is None or not self.dir.is_dir():
            return 0
        if self._ch is None:
            self._ch = self.w.channel(topic(self.csv.fleet, self.csv.robot, "camera"), COMPRESSED_IMAGE_SCHEMA)
        n = 0
        for f in sorted(self.dir.glob("*.jpg")):
            try:
                t_loop_ns = int(f.stem)
                data = f.read_bytes()
            except (ValueError, OSError):
                continue
            ns = max(0, t_loop_ns + int(round(offset * 1e9)))
            text = json.dumps({"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
                               "frame_id": f"bfly/{self.csv.fleet}/{self.csv.robot}/camera",
                               "data": base64.b64encode(data).decode("ascii"), "format": "jpeg"})
            self.w.write(self._ch, ns, text)
            f.unlink(missing_ok=True)
            n += 1
        self.frames += n
        return n
