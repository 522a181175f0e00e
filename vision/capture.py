"""A real camera behind `BallSensor`: cv2.VideoCapture + the tracker, in its own threads.

Source (`CaptureConfig.source`): a device index ("0"), a video file path, or a GStreamer
pipeline (any string containing "!", needs OpenCV built with GStreamer).

Threads: a reader grabs frames as fast as the source delivers them and keeps only the
newest (a frame overwritten before it was processed counts as dropped: no queue of stale
frames); a processor tracks the newest frame and publishes the newest BallSample.
`latest()` never blocks.

Timestamps (on the injected monotonic `Clock`), `CaptureConfig.timestamps`:
- "auto": the driver timestamp (CAP_PROP_POS_MSEC, seconds on the same monotonic base as
  the clock, e.g. V4L2) when it is valid (positive, increasing, and 0 <= arrival - it
  <= max_driver_age_s), else arrival - latency_s;
- "driver" / "arrival": only that one (driver falls back to arrival when invalid);
- "media": open time + CAP_PROP_POS_MSEC (for video files: their own time line).
Statistics (`stats()`): frames read/processed/dropped, fps, latency mean/max,
processing time, timestamp source counts.

Settings (`CaptureConfig`: backend, fourcc, size, fps, exposure, buffer size) are applied
with `cap.set()` in that order and every one is read back (`apply_settings`; backends
ignore some): a mismatch is a warning in `settings_warnings`, a frame rate read back below
`min_fps_hz` an error (HalError: the estimator cannot work with it).
"""
from __future__ import annotations

import math
import os
import stat
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2

from hal.interfaces import BallSample, BallSensor, Clock, HalError, MonotonicClock
from vision.capture_config import BACKEND_NAMES, CaptureConfig  # noqa: F401  (re-exported)
from vision.geometry import CameraCalibration
from vision.pipeline import FrameProcessor
from vision.tracker import BallTracker, TrackerConfig


#: CaptureConfig.backend -> OpenCV API preference
BACKENDS = {"auto": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "gstreamer": cv2.CAP_GSTREAMER,
            "ffmpeg": cv2.CAP_FFMPEG}


@dataclass(frozen=True)
class Setting:
    """One `cap.set()` and its read-back: name, wanted, got (None: unreadable), ok."""

    name: str
    wanted: float | str
    got: float | str | None
    ok: bool


def _fourcc_text(code: float) -> str:
    c = int(code)
    return "".join(chr((c >> 8 * i) & 0xFF) for i in range(4)) if c > 0 else ""


def apply_settings(cap, cfg: "CaptureConfig", kind: str = "device") -> list[Setting]:
    """Set what `cfg` asks (fourcc, size, fps, buffer size, exposure) and read each back.

    The buffer size is a device setting (not applied to files and pipelines)."""
    out: list[Setting] = []

    def put(name, prop, wanted, tol=0.0, conv=float, value=None):
        cap.set(prop, float(wanted if value is None else value))
        raw = cap.get(prop)
        got = conv(raw) if raw is not None and raw == raw else None
        if isinstance(wanted, str):
            ok = got == wanted
        else:
            ok = got is not None and abs(got - wanted) <= tol * max(abs(wanted), 1e-12)
        out.append(Setting(name, wanted, got, ok))
    if cfg.fourcc:
        put("fourcc", cv2.CAP_PROP_FOURCC, cfg.fourcc, conv=_fourcc_text,
            value=cv2.VideoWriter_fourcc(*cfg.fourcc))
    if cfg.width_px:
        put("width_px", cv2.CAP_PROP_FRAME_WIDTH, cfg.width_px)
    if cfg.height_px:
        put("height_px", cv2.CAP_PROP_FRAME_HEIGHT, cfg.height_px)
    if cfg.fps_hz:
        put("fps_hz", cv2.CAP_PROP_FPS, cfg.fps_hz, tol=0.01)
    if cfg.buffer_size_frames and kind == "device":
        put("buffer_size_frames", cv2.CAP_PROP_BUFFERSIZE, cfg.buffer_size_frames)
    if cfg.exposure_s:
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)          # V4L2: 1 = manual, 3 = auto
        scale = 1e4 if cfg.backend in ("v4l2", "auto") else 1.0
        put("exposure_s", cv2.CAP_PROP_EXPOSURE, cfg.exposure_s, tol=0.05,
            conv=lambda v: v / scale, value=cfg.exposure_s * scale)
    return out


def settings_problems(settings: list[Setting], cfg: "CaptureConfig") -> tuple[list[str], str | None]:
    """(warnings for settings the camera did not take, the error if the rate read back is
    below cfg.min_fps_hz)."""
    warn = [f"camera {st.name}: asked {st.wanted}, the camera reports "
            f"{'nothing' if st.got is None else st.got}" for st in settings if not st.ok]
    err = None
    for st in settings:
        if st.name == "fps_hz" and cfg.min_fps_hz and st.got and st.got < cfg.min_fps_hz:
            err = (f"camera delivers {st.got:g} fps, below the {cfg.min_fps_hz:g} fps the "
                   f"estimator needs (asked {st.wanted:g}): set a smaller size, fourcc MJPG "
                   f"or a shorter manual exposure")
    return warn, err


def file_source_problem(path: str) -> str | None:
    """Why a video file or device path cannot be a capture source without blocking, or
    None: missing, a directory, a FIFO or socket (OpenCV's open blocks on a FIFO until a
    writer comes). Regular files and character devices (/dev/video0) are fine."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return f"video source not found: {path}"
    for test, what in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISDIR, "a directory")):
        if test(mode):
            return (f"video source {path} is {what}, not a video file or camera device "
                    "(for a live stream use a device index or a GStreamer pipeline)")
    return None


def open_capture(source: str, backend: str = "auto") -> tuple[cv2.VideoCapture, str]:
    """Open a VideoCapture for a device index, file or GStreamer pipeline.

    backend: CaptureConfig.backend (used for devices and files; pipelines are GStreamer).
    Returns (capture, kind) with kind "device" | "file" | "gstreamer"; raises HalError
    with the reason when it cannot be opened.
    """
    s = source.strip()
    api = BACKENDS.get(backend)
    if api is None:
        raise HalError(f"unknown camera backend {backend!r}; known: {sorted(BACKENDS)}")
    if s.isdigit():
        cap, kind = cv2.VideoCapture(int(s), api), "device"
    elif "!" in s:
        if not re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()):
            raise HalError("GStreamer pipeline given but this OpenCV has no GStreamer support")
        cap, kind = cv2.VideoCapture(s, cv2.CAP_GSTREAMER), "gstreamer"
    else:
        problem = file_source_problem(s)
        if problem:
            raise HalError(problem)
        cap, kind = cv2.VideoCapture(s, api if backend in ("auto", "ffmpeg") else cv2.CAP_ANY), "file"
    if not cap.isOpened():
        cap.release()
        raise HalError(f"cannot open video source {source!r} ({kind})")
    return cap, kind


class CameraBallSensor(BallSensor):
    """BallSensor over a cv2.VideoCapture source.

    config: CaptureConfig; calibration: CameraCalibration for this camera (its size must
    match the frames); clock: monotonic Clock (default MonotonicClock);
    vartheta_at(t) -> float | None: optional frame angle at exposure, so samples carry
    varphi; path: optional CentrePath for the on-path prior.
    """

    def __init__(self, config: CaptureConfig, calibration: CameraCalibration,
                 clock: Clock | None = None, *,
                 vartheta_at: Callable[[float], float | None] | None = None,
                 path=None, tracker_config: TrackerConfig | None = None) -> None:
        self.config = config
        self.calibration = calibration
        self.clock = clock or MonotonicClock()
        self.vartheta_at = vartheta_at
        tc = tracker_config or TrackerConfig.for_camera(calibration, config.ball_radius_m)
        self.processor = FrameProcessor(BallTracker(tc), calibration, path=path)
        self._cap = None
        self._kind = None
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._slot = None            # newest unprocessed (frame, t_exposure, t_arrival)
        self._latest: BallSample | None = None
        self._eof = False
        self._error: BaseException | None = None
        self._processing = False
        self.settings: list[Setting] = []
        self.settings_warnings: list[str] = []
        self.frame_size: tuple[int, int] | None = None     # (width, height) of the first frame
        self._reset_stats()

    def _reset_stats(self):
        self._n_read = self._n_processed = self._n_dropped = self._n_samples = 0
        self._n_driver_ts = self._n_arrival_ts = 0
        self._lat_sum = self._lat_max = 0.0
        self._proc_sum = self._proc_max = 0.0
        self._t_first = self._t_last = None
        self._last_ts = None

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        if self._threads:
            return
        cap, kind = open_capture(self.config.source, self.config.backend)
        c = self.config
        self.settings = apply_settings(cap, c, kind)
        self.settings_warnings, err = settings_problems(self.settings, c)
        if err is not None:
            cap.release()
            raise HalError(err)
        self._cap, self._kind = cap, kind
        self._file_fps = cap.get(cv2.CAP_PROP_FPS) if kind == "file" else 0.0
        self._t_open = self.clock.now()
        self._stop.clear()
        self._eof = False
        self._threads = [threading.Thread(target=self._reader, name="bfly-cam-read", daemon=True),
                         threading.Thread(target=self._processor, name="bfly-cam-track",
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def io_threads(self) -> list[tuple[str, int]]:
        return [(t.name, t.native_id) for t in self._threads if t.is_alive()]

    def close(self) -> None:
        """Stop both threads and release the device. Idempotent."""
        self._stop.set()
        with self._new:
            self._new.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads = []
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # -- BallSensor ------------------------------------------------------------------------
    def latest(self) -> BallSample | None:
        """The newest sample (t = exposure) or None. Raises HalError if the capture failed."""
        with self._lock:
            if self._error is not None:
                raise HalError(f"camera capture failed: {self._error}") from self._error
            return self._latest

    @property
    def t_open(self) -> float | None:
        """Clock time at open() (the origin of "media" timestamps), or None."""
        return getattr(self, "_t_open", None)

    @property
    def finished(self) -> bool:
        """True when a file source reached its end and its last frame was processed."""
        with self._lock:
            return self._eof and self._slot is None and not self._processing

    def stats(self) -> dict:
        """Counters and timing: frames_read, frames_processed, frames_dropped, samples,
        fps (read rate over the run), latency_mean_s / latency_max_s (arrival - exposure),
        processing_mean_s / processing_max_s, driver_timestamps, arrival_timestamps."""
        with self._lock:
            span = (self._t_last - self._t_first) if self._t_first is not None else 0.0
            n = max(self._n_read, 1)
            return {
                "frames_read": self._n_read, "frames_processed": self._n_processed,
                "frames_dropped": self._n_dropped, "samples": self._n_samples,
                "fps": (self._n_read - 1) / span if span > 0 else 0.0,
                "latency_mean_s": self._lat_sum / n, "latency_max_s": self._lat_max,
                "processing_mean_s": self._proc_sum / max(self._n_processed, 1),
                "processing_max_s": self._proc_max,
                "driver_timestamps": self._n_driver_ts, "arrival_timestamps": self._n_arrival_ts,
            }

    # -- threads ---------------------------------------------------------------------------
    def _exposure_time(self, arrival: float) -> float:
        c = self.config
        pos_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        if c.timestamps == "media":
            self._n_driver_ts += 1
            return self._t_open + pos_ms / 1000.0
        if c.timestamps in ("auto", "driver") and math.isfinite(pos_ms) and pos_ms > 0:
            t = pos_ms / 1000.0
            if 0.0 <= arrival - t <= c.max_driver_age_s and (self._last_ts is None
                                                            or t > self._last_ts):
                self._n_driver_ts += 1
                return t
        self._n_arrival_ts += 1
        return arrival - c.latency_s

    def _reader(self) -> None:
        k = 0
        try:
            while not self._stop.is_set():
                if self._kind == "file" and self.config.pace_file and self._file_fps > 0:
                    self.clock.sleep_until(self._t_open + k / self._file_fps)
                ok, frame = self._cap.read()
                arrival = self.clock.now()
                if not ok:
                    if self._kind == "file":
                        break
                    raise HalError("the camera stopped delivering frames")
                k += 1
                if self.frame_size is None:
                    self.frame_size = (int(frame.shape[1]), int(frame.shape[0]))
                t_exp = self._exposure_time(arrival)
                self._last_ts = t_exp
                with self._new:
                    if self._slot is not None:
                        self._n_dropped += 1           # overwritten before processing
                    self._slot = (frame, t_exp, arrival)
                    self._n_read += 1
                    lat = arrival - t_exp
                    self._lat_sum += lat
                    self._lat_max = max(self._lat_max, lat)
                    self._t_first = arrival if self._t_first is None else self._t_first
                    self._t_last = arrival
                    self._new.notify()
        except BaseException as exc:  # reported through latest()
            with self._lock:
                self._error = exc
        finally:
            with self._new:
                self._eof = True
                self._new.notify_all()

    def _processor(self) -> None:
        try:
            while True:
                with self._new:
                    while self._slot is None and not self._stop.is_set() and not self._eof:
                        self._new.wait(0.1)
                    if self._stop.is_set() or (self._slot is None and self._eof):
                        return
                    frame, t_exp, _ = self._slot
                    self._slot = None
                    self._processing = True
                t0 = time.perf_counter()
                th = self.vartheta_at(t_exp) if self.vartheta_at is not None else None
                sample = self.processor.process(frame, t_exp, th)
                dt = time.perf_counter() - t0
                with self._lock:
                    self._processing = False
                    self._n_processed += 1
                    self._proc_sum += dt
                    self._proc_max = max(self._proc_max, dt)
                    if sample is not None:
                        self._n_samples += 1
                        self._latest = sample
        except BaseException as exc:
            with self._lock:
                self._processing = False
                self._error = exc


def write_video(path: str, frames, fps: float, fourcc: str = "MJPG") -> None:
    """Write grey or BGR uint8 frames to a video file (cv2.VideoWriter). For tests/tools."""
    frames = iter(frames)
    first = next(frames)
    h, w = first.shape[:2]
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), fps, (w, h), True)
    if not vw.isOpened():
        raise HalError(f"cannot open video writer for {path} ({fourcc})")
    try:
        for f in _chain(first, frames):
            vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else f)
    finally:
        vw.release()


def _chain(first, rest):
    yield first
    yield from rest
