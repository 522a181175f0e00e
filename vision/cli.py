"""`bfly calibrate` and `bfly track`: `calibrate_main(argv) -> int`, `track_main(argv) -> int`.

Exit codes: 0 success, 1 failure (message on stderr), 2 bad usage: argparse, an option out
of range, an output path that must not be written (`gains.files`: not a regular file or
new name, or one of the inputs) - all checked before anything is read or written.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys

import cv2
import numpy as np

from gains.files import check_distinct, check_output_path
from gains.config_validation import ConfigError
from vision.geometry import CalibrationError, CameraCalibration, CameraModel, varphi_from_plane


def _in_range(option: str, value, lo: float, hi: float) -> None:
    """Option bound (lo, hi], one line naming the option (exit 2)."""
    if value is not None and not (lo < value <= hi):
        raise ConfigError(f"{option}: must be in ({lo:g}, {hi:g}], got {value!r}")


def _usage_error(prog: str, exc: Exception) -> int:
    print(f"{prog}: error: {exc}", file=sys.stderr)
    return 2


def _board(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"board must be COLSxROWS (inner corners), got {text!r}") from None


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = text.split(",")
        x, y = float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"non-finite offset {text!r}")
    return x, y


def _glue_negative_values(argv, options):
    """`--opt -0.1,0.2` -> `--opt=-0.1,0.2` (argparse takes "-0.1,0.2" for an option)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    out, i = [], 0
    while i < len(argv):
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] in options and nxt[:1] == "-" and (nxt[1:2].isdigit() or nxt[1:2] == "."):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _read_gray(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"cannot read image {path}")
    return img


def calibrate_main(argv=None) -> int:
    """bfly calibrate IMAGES... [--board COLSxROWS] [--square-m S] [--plane-image IMG]
    [--pivot-offset X,Y] [--board-z-m Z] [--free-k3] --out FILE"""
    from vision.calibration import BoardSpec, calibrate

    ap = argparse.ArgumentParser(prog="bfly calibrate",
                                 description="Camera intrinsics + robot-plane pose from "
                                             "checkerboard images.")
    ap.add_argument("images", nargs="+", help="checkerboard images at various poses")
    ap.add_argument("--board", type=_board, default=(9, 6), help="inner corners COLSxROWS")
    ap.add_argument("--square-m", type=float, default=0.02, help="square side, m")
    ap.add_argument("--plane-image", help="the board lying in the robot plane, upright "
                                          "(default: the first image)")
    ap.add_argument("--pivot-offset", type=_pair, default=(0.0, 0.0),
                    help="plane position X,Y (m, x right, y up) of the board's first inner "
                         "corner relative to the pivot")
    ap.add_argument("--board-z-m", type=float, default=0.0,
                    help="board surface depth from the ball-centre plane, towards the camera")
    ap.add_argument("--free-k3", action="store_true", help="also estimate k3")
    ap.add_argument("--out", required=True, help="calibration JSON to write")
    args = ap.parse_args(_glue_negative_values(argv, ("--pivot-offset", "--board-z-m")))
    try:
        _in_range("--square-m", args.square_m, 0.0, 1.0)
        if not abs(args.board_z_m) <= 1.0:
            raise ConfigError(f"--board-z-m: must be in [-1, 1] m, got {args.board_z_m!r}")
        if not (2 <= min(args.board) and max(args.board) <= 100):
            raise ConfigError(f"--board: 2..100 inner corners per side, got {args.board}")
        check_output_path(args.out, "--out")
        check_distinct({f"image {p}": p for p in args.images} | {"--plane-image": args.plane_image},
                       {"--out": args.out})
    except ConfigError as exc:
        return _usage_error("bfly calibrate", exc)
    try:
        board = BoardSpec(args.board[0], args.board[1], args.square_m)
        images = [_read_gray(p) for p in args.images]
        plane = _read_gray(args.plane_image) if args.plane_image else None
        res = calibrate(images, board, plane_image=plane, pivot_offset_xy_m=args.pivot_offset,
                        board_z_m=args.board_z_m, names=args.images,
                        plane_name=args.plane_image or "plane image",
                        fix_k3=not args.free_k3)
        res.calibration.save(args.out)
    except (CalibrationError, ValueError, OSError) as exc:
        print(f"bfly calibrate: error: {exc}", file=sys.stderr)
        return 1
    c = res.calibration
    print(f"intrinsics: fx={c.fx_px:.2f} fy={c.fy_px:.2f} cx={c.cx_px:.2f} cy={c.cy_px:.2f} px, "
          f"dist={', '.join(f'{d:.5f}' for d in c.dist_coeffs)}")
    print(f"plane pose: rvec={np.round(c.rvec_rad, 5).tolist()} rad, "
          f"tvec={np.round(c.tvec_m, 5).tolist()} m")
    print(f"RMS reprojection error: {res.intrinsics_rms_px:.3f} px over {res.n_views} views; "
          f"plane pose {res.plane_rms_px:.3f} px")
    print(f"wrote {args.out}")
    return 0


def read_encoder_log(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, vartheta_rad) arrays from a CSV with a header naming columns `t` or `t_s`
    and `vartheta` or `vartheta_rad`; sorted by time. Raises ValueError naming the file."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path}: empty encoder log")
    keys = rows[0].keys()
    tk = next((k for k in ("t_s", "t") if k in keys), None)
    vk = next((k for k in ("vartheta_rad", "vartheta") if k in keys), None)
    if tk is None or vk is None:
        raise ValueError(f"{path}: need columns t (or t_s) and vartheta (or vartheta_rad), "
                         f"got {list(keys)}")
    try:
        t = np.array([float(r[tk]) for r in rows])
        v = np.array([float(r[vk]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad number in encoder log: {exc}") from None
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError(f"{path}: non-finite values in encoder log")
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


CSV_COLUMNS = ("frame", "t_s", "u_px", "v_px", "radius_px", "quality", "x_m", "y_m",
               "vartheta_rad", "varphi_rad")


def track_main(argv=None) -> int:
    """bfly track VIDEO [--calib FILE] --csv OUT [--encoder-log CSV] [--annotate OUT.mp4]
    [--ball-radius-px R] [--ball-radius-m M]"""
    from vision.tracker import BallTracker, TrackerConfig

    ap = argparse.ArgumentParser(prog="bfly track",
                                 description="Track the ball in a video file offline.")
    ap.add_argument("video")
    ap.add_argument("--calib", help="camera calibration JSON (for plane positions, varphi)")
    ap.add_argument("--csv", required=True, help="output CSV, one row per frame")
    ap.add_argument("--encoder-log", help="CSV with t (s, video time) and vartheta (rad)")
    ap.add_argument("--annotate", help="write a video with the detections drawn")
    ap.add_argument("--ball-radius-px", type=float, help="expected ball radius (no --calib)")
    ap.add_argument("--ball-radius-m", type=float, default=0.017)
    args = ap.parse_args(argv)
    try:
        _in_range("--ball-radius-px", args.ball_radius_px, 0.0, 10000.0)
        _in_range("--ball-radius-m", args.ball_radius_m, 0.0, 1.0)
        for opt in ("--csv", "--annotate"):
            v = getattr(args, opt[2:])
            if v:
                check_output_path(v, opt)
        check_distinct({"VIDEO": args.video, "--calib": args.calib, "--encoder-log": args.encoder_log},
                       {"--csv": args.csv, "--annotate": args.annotate})
    except ConfigError as exc:
        return _usage_error("bfly track", exc)
    try:
        return _track(args, BallTracker, TrackerConfig)
    except (CalibrationError, ValueError, OSError) as exc:
        print(f"bfly track: error: {exc}", file=sys.stderr)
        return 1


def _track(args, BallTracker, TrackerConfig) -> int:
    calib = CameraCalibration.load(args.calib) if args.calib else None
    if calib is None and args.ball_radius_px is None:
        raise ValueError("need --calib or --ball-radius-px (the ball's image radius)")
    if args.encoder_log and calib is None:
        raise ValueError("--encoder-log needs --calib (varphi needs plane positions)")
    enc = read_encoder_log(args.encoder_log) if args.encoder_log else None
    from vision.capture import file_source_problem
    problem = file_source_problem(args.video)
    if problem:
        raise ValueError(problem)
    cap = cv2.VideoCapture(args.video)
    if not cap.isOpened():
        raise ValueError(f"cannot open video {args.video}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    model = CameraModel(calib) if calib else None
    cfg = (TrackerConfig(ball_radius_px=args.ball_radius_px) if args.ball_radius_px
           else TrackerConfig.for_camera(calib, args.ball_radius_m))
    tracker = BallTracker(cfg)
    writer = None
    n = n_found = 0
    prev_phi = None
    try:
        with open(args.csv, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(CSV_COLUMNS)
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                t = _frame_time(cap, n, fps)
                if calib and (frame.shape[1], frame.shape[0]) != (calib.width_px, calib.height_px):
                    raise ValueError(f"video is {frame.shape[1]}x{frame.shape[0]}, calibration "
                                     f"is {calib.width_px}x{calib.height_px}")
                det = tracker.track(frame, t)
                n_found += det is not None
                row, prev_phi = _csv_row(n, t, det, model, enc, prev_phi)
                out.writerow(row)
                if args.annotate:
                    writer = writer or _open_writer(args.annotate, frame, fps)
                    writer.write(annotate(frame, det, t))
                n += 1
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    if n == 0:
        raise ValueError(f"{args.video}: no frames could be read")
    print(f"{n} frames, ball found in {n_found} ({100.0 * n_found / n:.1f} %); wrote {args.csv}")
    return 0


def _frame_time(cap, n: int, fps: float) -> float:
    """Frame n's time, s: the video's position if it has one, else n / fps (else n)."""
    pos = cap.get(cv2.CAP_PROP_POS_MSEC)
    return pos / 1000.0 if math.isfinite(pos) and (pos > 0 or n == 0) else \
        (n / fps if fps > 0 else float(n))


def _csv_row(n: int, t: float, det, model, enc, prev_phi):
    """(CSV row of frame n at t s, the varphi to unwrap the next one from): the detection
    (pixels), its plane position (with a camera model) and theta / varphi (with an encoder
    log covering t); empty fields where there is none."""
    row = [n, f"{t:.6f}"] + [""] * (len(CSV_COLUMNS) - 2)
    if det is None:
        return row, prev_phi
    row[2:6] = [f"{det.u_px:.4f}", f"{det.v_px:.4f}", f"{det.radius_px:.3f}",
                f"{det.quality:.3f}"]
    if model is not None:
        x, y = model.pixel_to_plane([[det.u_px, det.v_px]])[0]
        row[6:8] = [f"{x:.6f}", f"{y:.6f}"]
        if enc is not None and enc[0][0] <= t <= enc[0][-1]:
            th = float(np.interp(t, enc[0], enc[1]))
            prev_phi = varphi_from_plane(x, y, th, prev_phi)
            row[8:10] = [f"{th:.6f}", f"{prev_phi:.6f}"]
    return row, prev_phi


def _open_writer(path: str, frame, fps: float):
    fourcc = "mp4v" if path.lower().endswith((".mp4", ".m4v", ".mov")) else "MJPG"
    h, w = frame.shape[:2]
    wr = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), fps or 30.0, (w, h), True)
    if not wr.isOpened():
        raise OSError(f"cannot write annotated video {path}")
    return wr


def annotate(frame: np.ndarray, det, t: float) -> np.ndarray:
    """A BGR copy of the frame with the detection (circle, centre cross, quality) drawn."""
    img = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    if det is not None:
        c = (int(round(det.u_px * 16)), int(round(det.v_px * 16)))
        cv2.circle(img, c, int(round(det.radius_px * 16)), (0, 255, 0), 1, cv2.LINE_AA, 4)
        u, v = int(round(det.u_px)), int(round(det.v_px))
        cv2.line(img, (u - 4, v), (u + 4, v), (0, 0, 255), 1)
        cv2.line(img, (u, v - 4), (u, v + 4), (0, 0, 255), 1)
        text = f"t={t:.3f}s q={det.quality:.2f} {det.mode}"
    else:
        text = f"t={t:.3f}s no ball"
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return img
