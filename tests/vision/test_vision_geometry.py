"""Camera geometry, varphi convention and the calibration file (strict loading)."""
import json
import math

import numpy as np
import pytest

from gains.models.centre_path import CentrePath
from vision.geometry import (CalibrationError, CameraCalibration, CameraModel,
                             ball_centre_plane, default_sim_calibration, path_deviation_m,
                             unwrap_near, varphi_from_plane)


@pytest.fixture(scope="module")
def model():
    return CameraModel(default_sim_calibration())


def test_pixel_plane_round_trip_with_distortion(model):
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.2, 0.2, (500, 2))
    px = model.plane_to_pixel(p)
    assert np.all((px >= 0) & (px <= [639, 479]))
    back = model.pixel_to_plane(px)
    assert np.max(np.abs(back - p)) < 1e-9


def test_face_on_camera_orientation(model):
    pivot = model.pivot_pixel()
    assert np.allclose(pivot, [319.5, 239.5], atol=1e-9)
    up, right = model.plane_to_pixel([[0.0, 0.1], [0.1, 0.0]])
    assert up[1] < pivot[1] - 100 and abs(up[0] - pivot[0]) < 1e-9      # +y is up
    assert right[0] > pivot[0] + 100 and abs(right[1] - pivot[1]) < 1e-9  # +x is right
    # distortion is applied: barrel (k1 < 0) pulls a far point towards the centre
    ideal = 640.0 * 0.18 / 0.6
    assert 0 < ideal - (pivot[1] - model.plane_to_pixel([[0.0, 0.18]])[0][1]) < 5


def test_point_off_the_plane_projects_larger(model):
    # the front plate (z = +d, towards the camera) appears larger than the mid plane
    a = model.plane_to_pixel([[0.0, 0.1, 0.0]])[0]
    b = model.plane_to_pixel([[0.0, 0.1, 0.0135]])[0]
    pivot = model.pivot_pixel()
    assert (pivot[1] - b[1]) / (pivot[1] - a[1]) == pytest.approx(0.6 / (0.6 - 0.0135), rel=2e-3)


def test_varphi_convention_round_trip():
    path = CentrePath.default()
    rng = np.random.default_rng(1)
    for _ in range(200):
        th, ph = rng.uniform(-20, 20), 0.0
        ph = th + rng.uniform(-3.0, 3.0)
        x, y = ball_centre_plane(path, th, ph)
        assert varphi_from_plane(x, y, th, reference_rad=ph + 0.4) == pytest.approx(ph, abs=1e-12)
        assert varphi_from_plane(x, y, th) == pytest.approx(ph, abs=1e-12)
        assert abs(float(path_deviation_m(path, th, x, y))) < 1e-12


def test_varphi_examples_and_branch():
    # ball straight above the pivot: a = 0, varphi = vartheta
    assert varphi_from_plane(0.0, 0.1, 1.0) == pytest.approx(1.0)
    # ball to the right of the pivot: a = +pi/2 (from +y towards +x)
    assert varphi_from_plane(0.1, 0.0, 0.0) == pytest.approx(math.pi / 2)
    # branch nearest the reference, several turns on
    assert varphi_from_plane(0.0, 0.1, 1.0, reference_rad=1.0 + 6 * math.pi + 0.5) == \
        pytest.approx(1.0 + 6 * math.pi)
    assert unwrap_near(0.1, -2 * math.pi) == pytest.approx(0.1 - 2 * math.pi)


def test_calibration_save_load_round_trip(tmp_path):
    c = default_sim_calibration(1280, 720)
    f = tmp_path / "cam.json"
    c.save(f)
    assert CameraCalibration.load(f) == c
    assert c.fx_px == pytest.approx(960.0)


def _write(tmp_path, data, text=None):
    f = tmp_path / "bad.json"
    f.write_text(text if text is not None else json.dumps(data))
    return f


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d.pop("fx_px"), "missing key"),
    (lambda d: d.update(focal=1.0), "unknown key 'focal'"),
    (lambda d: d.update(format="something"), "not a bfly camera calibration"),
    (lambda d: d.update(version=99), "unsupported calibration version 99"),
    (lambda d: d.update(fx_px=-5.0), "focal lengths must be > 0"),
    (lambda d: d.update(fy_px="640"), "expected a number"),
    (lambda d: d.update(dist_coeffs=[0.1, 0.0]), "expected 5 values"),
    (lambda d: d.update(tvec_m=[0.0, 0.0, -0.6]), "in front of the camera"),
    (lambda d: d.update(rvec_rad=[0.0, 0.0, 0.0]), "faces away"),
    (lambda d: d.update(cx_px=5000.0), "outside"),
    (lambda d: d.update(width_px=640.5), "expected an integer"),
])
def test_bad_calibration_refused(tmp_path, mutate, words):
    d = default_sim_calibration().to_json_dict()
    mutate(d)
    f = _write(tmp_path, d)
    with pytest.raises(CalibrationError) as ei:
        CameraCalibration.load(f)
    assert words in str(ei.value) and str(f) in str(ei.value)


def test_bad_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        CameraCalibration.load(tmp_path / "nope.json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        CameraCalibration.load(_write(tmp_path, None, "{ fx: 1"))
    text = json.dumps(default_sim_calibration().to_json_dict()).replace("640.0", "NaN", 1)
    with pytest.raises(CalibrationError, match="NaN"):
        CameraCalibration.load(_write(tmp_path, None, text))
    with pytest.raises(CalibrationError, match="JSON object"):
        CameraCalibration.load(_write(tmp_path, [1, 2]))
