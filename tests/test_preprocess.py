"""Preprocessing: interleaved split, calibration from chessboards, rectification, crop."""

import cv2
import numpy as np
import pytest

from endo_drake.kinematics import rot_x, rot_y, rot_z
from endo_drake.vision.content import content_from_circle
from endo_drake.vision.preprocess import (
    CalibrationError,
    StereoCalibration,
    calibrate_stereo,
    content_crop,
    find_corners,
    split_interleaved,
)

W, H, F, BASELINE, SQUARE = 640, 480, 600.0, 0.05, 0.02
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
PATTERN = (9, 6)


def board_texture(px=40):
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    tex = np.full(((rows + 2) * px, (cols + 2) * px), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                tex[(r + 1) * px:(r + 2) * px, (c + 1) * px:(c + 2) * px] = 0
    # texture px -> board metres; the first inner corner at the origin
    A = np.array([[SQUARE / px, 0, -2 * SQUARE], [0, SQUARE / px, -2 * SQUARE], [0, 0, 1]])
    return tex, A


def render(R, t, offset_x=0.0):
    """The board seen by a camera at x = offset_x (m) from the left one."""
    tex, A = board_texture()
    Hm = K @ np.column_stack([R[:, 0], R[:, 1], t - np.array([offset_x, 0, 0])])
    img = cv2.warpPerspective(tex, Hm @ A, (W, H), borderValue=128)
    return cv2.GaussianBlur(img, (3, 3), 0)


def views(n=8, seed=0):
    rng = np.random.default_rng(seed)
    lefts, rights = [], []
    for _ in range(n):
        R = rot_x(rng.uniform(-0.4, 0.4)) @ rot_y(rng.uniform(-0.4, 0.4)) @ rot_z(
            rng.uniform(-0.3, 0.3))
        t = np.array([rng.uniform(-0.08, -0.04), rng.uniform(-0.06, -0.03), rng.uniform(0.4, 0.5)])
        lefts.append(render(R, t))
        rights.append(render(R, t, BASELINE))
    return lefts, rights


@pytest.fixture(scope="module")
def calibration():
    return calibrate_stereo(*views(), pattern=PATTERN, square_m=SQUARE)


def test_split_interleaved_rows():
    frame = np.zeros((540, 1920, 3), np.uint8)
    frame[0::2] = 50
    frame[1::2] = 200
    left, right = split_interleaved(frame, height=1080)
    assert left.shape == right.shape == (1080, 1920, 3)
    assert split_interleaved(frame)[0].shape == (540, 1920, 3)
    assert np.all(left == 50) and np.all(right == 200)
    l2, r2 = split_interleaved(frame, upsample=False)
    assert l2.shape == r2.shape == (270, 1920, 3)
    with pytest.raises(ValueError):
        split_interleaved(np.zeros((1, 5)))


def test_calibration_recovers_the_rig(calibration):
    c = calibration
    assert c.rms_px < 0.5
    assert abs(c.baseline - BASELINE) < 0.02 * BASELINE
    assert abs(c.K1[0, 0] - F) < 0.02 * F and abs(c.K2[1, 1] - F) < 0.02 * F


def test_rectified_corners_share_rows_and_disparity_gives_depth(calibration, tmp_path):
    c = StereoCalibration.load(calibration.save(tmp_path / "calib.json"))
    assert abs(c.baseline - calibration.baseline) < 1e-12
    R, t = rot_y(0.2) @ rot_x(-0.1), np.array([-0.06, -0.04, 0.45])
    left, right = c.rectify(render(R, t), render(R, t, BASELINE))
    cl, cr = find_corners(left, PATTERN), find_corners(right, PATTERN)
    assert cl is not None and cr is not None
    assert np.median(np.abs(cl[:, 1] - cr[:, 1])) < 0.3
    z = c.fx * c.baseline / (cl[:, 0] - cr[:, 0])
    # the board is 0.41-0.5 m away
    assert 0.35 < z.min() and z.max() < 0.55


def test_calibration_errors_name_the_problem(tmp_path):
    blank = [np.full((H, W), 128, np.uint8)] * 3
    with pytest.raises(CalibrationError, match="only 0 pairs"):
        calibrate_stereo(blank, blank, pattern=PATTERN)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        StereoCalibration.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"image_size": [640, 480], "K1": [[1]]}')
    with pytest.raises(CalibrationError, match="missing field"):
        StereoCalibration.load(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        StereoCalibration.load(tmp_path / "bad2.json")


def test_content_crop_and_mapping_back():
    img = np.zeros((1080, 1920, 3), np.uint8)
    content = content_from_circle((1080, 1920), 1000, 560, 500)
    cv2.circle(img, (1000, 560), 500, (200, 150, 100), -1)
    cv2.circle(img, (1200, 400), 10, (0, 255, 0), -1)
    small, tf = content_crop(img, content, 256)
    assert small.shape == (256, 256, 3)
    x, y = tf.to_crop((1200, 400))
    assert small[int(round(y)), int(round(x)), 1] > 200
    back = tf.to_full((x, y))
    assert abs(back[0] - 1200) < 1e-9 and abs(back[1] - 400) < 1e-9
    # a circle cut by the frame pads with black
    cut = content_from_circle((1080, 1920), 960, 540, 700)
    small, tf = content_crop(img, cut, 256)
    assert small.shape == (256, 256, 3) and tf.side == 1400
