"""Calibration from rendered checkerboard images, and `bfly calibrate`."""
import cv2
import numpy as np
import pytest

from sim_hal.checkerboard import board_corners_true, board_pose_in_plane, render_checkerboard
from vision.calibration import BoardSpec, calibrate, find_board, plane_pose
from vision.cli import calibrate_main
from vision.geometry import CalibrationError, CameraCalibration, CameraModel, \
    default_sim_calibration

BOARD = BoardSpec(9, 6, 0.02)
OFFSET = (-0.09, 0.05)        # the board's first inner corner, from the pivot (m)


def _views(cam, n=12, seed=1):
    rng = np.random.default_rng(seed)
    centre = np.array([4 * 0.02, 2.5 * 0.02, 0.0])
    out = []
    for i in range(n):
        ang = np.radians([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 15)])
        R, _ = cv2.Rodrigues(ang)
        t = -R @ centre + np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06),
                                    rng.uniform(0.45, 0.7)])
        rv, _ = cv2.Rodrigues(R)
        out.append(render_checkerboard(cam, 9, 6, 0.02, rv.ravel(), t, seed=i))
    return out


@pytest.fixture(scope="module")
def truth():
    return default_sim_calibration()           # with barrel distortion


@pytest.fixture(scope="module")
def images(truth):
    rv, tv = board_pose_in_plane(truth, OFFSET, 0.0)
    return _views(truth), render_checkerboard(truth, 9, 6, 0.02, rv, tv, seed=99)


def test_corners_found_subpixel(truth, images):
    _, plane = images
    rv, tv = board_pose_in_plane(truth, OFFSET, 0.0)
    c = find_board(plane, BOARD)
    true = board_corners_true(truth, 9, 6, 0.02, rv, tv)
    err = np.min(np.hypot(*(c[:, None, :] - true[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.3


def test_calibration_recovers_camera_and_plane(truth, images):
    views, plane = images
    res = calibrate(views, BOARD, plane_image=plane, pivot_offset_xy_m=OFFSET)
    c = res.calibration
    assert res.intrinsics_rms_px <= 0.5 and res.plane_rms_px <= 0.5
    assert c.fx_px == pytest.approx(truth.fx_px, rel=5e-3)
    assert c.fy_px == pytest.approx(truth.fy_px, rel=5e-3)
    assert abs(c.cx_px - truth.cx_px) < 3 and abs(c.cy_px - truth.cy_px) < 3
    assert c.dist_coeffs[0] == pytest.approx(truth.dist_coeffs[0], abs=0.01)
    assert np.allclose(c.tvec_m, truth.tvec_m, atol=3e-3)
    Rt, _ = cv2.Rodrigues(np.array(truth.rvec_rad))
    Rc, _ = cv2.Rodrigues(np.array(c.rvec_rad))
    angle = np.degrees(np.arccos(np.clip((np.trace(Rt.T @ Rc) - 1) / 2, -1, 1)))
    assert angle < 0.3
    # what matters: the robot plane points the tracker will measure
    p = np.array([[0.0, 0.12], [0.07, 0.15], [-0.07, 0.09], [0.0, -0.16]])
    back = CameraModel(c).pixel_to_plane(CameraModel(truth).plane_to_pixel(p))
    assert np.max(np.abs(back - p)) < 5e-4


def test_missing_board_is_named(truth, images):
    views, _ = images
    blank = np.full_like(views[0], 80)
    with pytest.raises(CalibrationError, match="no 9x6 board found in image.*blank.png"):
        calibrate(views[:4] + [blank], BOARD, names=[f"v{i}" for i in range(4)] + ["blank.png"])
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate(views[:2], BOARD)


def test_plane_board_must_be_upright(truth, images):
    views, plane = images
    rot = cv2.rotate(plane, cv2.ROTATE_90_CLOCKWISE)
    cam = CameraCalibration(width_px=480, height_px=640, fx_px=640.0, fy_px=640.0,
                            cx_px=239.5, cy_px=319.5)
    with pytest.raises(CalibrationError, match="not upright"):
        plane_pose(rot, BOARD, cam.camera_matrix(), cam.dist_array(), OFFSET)


def test_bfly_calibrate_cli(tmp_path, truth, images, capsys):
    views, plane = images
    names = []
    for i, v in enumerate(views):
        names.append(str(tmp_path / f"view{i}.png"))
        cv2.imwrite(names[-1], v)
    cv2.imwrite(str(tmp_path / "plane.png"), plane)
    out = tmp_path / "cam.json"
    rc = calibrate_main(names + ["--board", "9x6", "--square-m", "0.02", "--plane-image",
                                 str(tmp_path / "plane.png"), "--pivot-offset", "-0.09,0.05",
                                 "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "RMS reprojection error" in text
    c = CameraCalibration.load(out)
    assert c.rms_reprojection_px <= 0.5
    assert np.allclose(c.tvec_m, truth.tvec_m, atol=3e-3)
    # errors: an image without the board, an unreadable file, bad arguments
    cv2.imwrite(str(tmp_path / "empty.png"), np.full((480, 640), 90, np.uint8))
    rc = calibrate_main(names[:4] + [str(tmp_path / "empty.png"), "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "no 9x6 board found" in err and "empty.png" in err
    assert not (tmp_path / "x.json").exists()
    rc = calibrate_main([str(tmp_path / "nope.png")] * 3 + ["--out", str(tmp_path / "x.json")])
    assert rc == 1 and "cannot read image" in capsys.readouterr().err
    with pytest.raises(SystemExit) as ei:
        calibrate_main(names + ["--board", "9by6", "--out", str(out)])
    assert ei.value.code == 2
