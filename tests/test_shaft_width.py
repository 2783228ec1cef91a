"""vision.shaft_width: the shaft's width across its axis, extrapolated to the tip past narrower
jaws, on hard and soft masks, and the disparity it implies."""

import math

import cv2
import numpy as np
import pytest

from endo_drake.vision.shaft_width import (
    Optics,
    ShaftWidthParams,
    disparity_at_tip,
    disparity_disagrees,
    shaft_widths,
    tip_width,
    width_disparity,
    window_offset,
)

N = 256


def tapered_tool(tip, entry, width_tip, width_entry, jaw_px=0.0, jaw_width=0.0, blur=0.0,
                 scale=8):
    """A straight tool from entry to tip whose width grows linearly from width_tip at the tip
    to width_entry at the entry (a shaft going away from the camera towards its tip), with
    narrower jaws over its last jaw_px; drawn at `scale` times the size and area-averaged
    down (a soft edge as the loop's masks have), optionally blurred."""
    big = np.zeros((N * scale, N * scale), np.uint8)
    t, e = np.asarray(tip, float), np.asarray(entry, float)
    a = (e - t) / np.linalg.norm(e - t)
    n = np.array([-a[1], a[0]])
    start = t + jaw_px * a
    poly = np.array([start + n * width_tip / 2, e + n * width_entry / 2,
                     e - n * width_entry / 2, start - n * width_tip / 2])
    cv2.fillPoly(big, [np.round((poly + 0.5) * scale - 0.5).astype(np.int32)], 1)
    if jaw_px:
        jaws = np.array([t + n * jaw_width / 2, start + n * jaw_width / 2,
                         start - n * jaw_width / 2, t - n * jaw_width / 2])
        cv2.fillPoly(big, [np.round((jaws + 0.5) * scale - 0.5).astype(np.int32)], 1)
    mask = cv2.resize(big.astype(np.float32), (N, N), interpolation=cv2.INTER_AREA)
    if blur:
        mask = cv2.GaussianBlur(mask, (0, 0), blur)
    return mask


def projected_cylinder(tip_c, axis_c, diameter, length, f, c, scale=8):
    """The silhouette (soft 0-1 mask, N x N px) of a cylinder of `diameter` (m) from tip_c
    (m, camera frame, z forward) `length` m along axis_c, through a pinhole of focal length
    f px and principal point c: the convex hull of its projected surface points, drawn at
    `scale` times the size and area-averaged down. Returns (mask, tip px, entry px)."""
    a = np.asarray(axis_c, float) / np.linalg.norm(axis_c)
    u = np.cross(a, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    along = np.linspace(0.0, length, 200)
    pts = (np.asarray(tip_c, float)[None, None, :] + along[:, None, None] * a
           + diameter / 2 * (np.cos(ang)[None, :, None] * u + np.sin(ang)[None, :, None] * v)
           ).reshape(-1, 3)

    def project(p):
        return np.stack([f * p[..., 0] / p[..., 2] + c[0], f * p[..., 1] / p[..., 2] + c[1]],
                        -1)
    hull = cv2.convexHull(np.round((project(pts) + 0.5) * scale - 0.5).astype(np.int32))
    big = np.zeros((N * scale, N * scale), np.uint8)
    cv2.fillPoly(big, [hull], 1)
    mask = cv2.resize(big.astype(np.float32), (N, N), interpolation=cv2.INTER_AREA)
    return mask, tuple(project(np.asarray(tip_c, float))), \
        tuple(project(np.asarray(tip_c, float) + length * a))


def test_off_axis_the_width_is_corrected_for_the_wide_angle_stretch():
    """A 5 mm shaft whose tip is 6 cm deep and 35 degrees off the optical axis, its image
    across the radial direction: it looks about sqrt(1 + tan^2 35) = 1.22 times wider than
    f D / Z; with the optics given, tip_width gives f D / Z (the check's disparity w b / D
    is then the true one) to within 8 % (the drawn mask's edge adds about a quarter pixel),
    as on the optical axis, where the correction changes nothing."""
    f, c, D, Z = 74.0, (128.0, 128.0), 0.005, 0.06
    optics = Optics(c[0], c[1], f)
    expected = f * D / Z  # 6.2 px
    off, tip, entry = projected_cylinder((Z * math.tan(math.radians(35)), 0.0, Z),
                                         (0.0, -1.0, -0.3), D, 0.1, f, c)
    assert tip_width(off, tip, entry) > 1.15 * expected
    assert tip_width(off, tip, entry, optics=optics) == pytest.approx(expected, rel=0.08)
    on, tip, entry = projected_cylinder((0.0, 0.0, Z), (0.0, -1.0, -0.3), D, 0.1, f, c)
    assert tip_width(on, tip, entry, optics=optics) == pytest.approx(expected, rel=0.08)
    assert tip_width(on, tip, entry, optics=optics) == pytest.approx(
        tip_width(on, tip, entry), rel=0.01)
    with pytest.raises(ValueError, match="Optics"):
        Optics(0.0, 0.0, 0.0)


def test_a_straight_shaft_has_its_width_everywhere():
    mask = tapered_tool((150.0, 120.0), (10.0, 200.0), 9.0, 9.0)
    s, w = shaft_widths(mask, (150.0, 120.0), (10.0, 200.0))
    assert len(s) > 15 and s.min() >= 14.0 and s.max() <= 57.0
    assert np.all(np.abs(w - 9.0) < 0.25), w
    assert tip_width(mask, (150.0, 120.0), (10.0, 200.0)) == pytest.approx(9.0, abs=0.2)


def test_the_width_at_the_tip_is_extrapolated_past_narrower_jaws():
    # a shaft that grows from 6 px, 19 px behind the tip, to 16 px at the entry (nearer the
    # camera), with jaws 3 px wide over those last 19 px, into the first widths measured
    # (from 14 px): the shaft's line, extrapolated to the tip, gives 6 - 19 * slope px
    # there; the jaws do not pull it down
    tip, entry = (180.0, 100.0), (30.0, 210.0)
    slope = (16.0 - 6.0) / (math.dist(tip, entry) - 19.0)
    mask = tapered_tool(tip, entry, 6.0, 16.0, jaw_px=19.0, jaw_width=3.0)
    assert shaft_widths(mask, tip, entry)[1][0] < 4.0  # the jaws are among the samples
    assert tip_width(mask, tip, entry) == pytest.approx(6.0 - 19.0 * slope, abs=0.3)
    s, w = shaft_widths(mask, tip, entry)
    shaft = s > 19.0
    assert np.polyfit(s[shaft], w[shaft], 1)[0] == pytest.approx(slope, rel=0.1)


def test_a_blurred_edge_keeps_the_width_at_its_half_level():
    tip, entry = (200.0, 60.0), (40.0, 230.0)
    mask = tapered_tool(tip, entry, 8.0, 8.0, blur=1.5)
    assert tip_width(mask, tip, entry) == pytest.approx(8.0, abs=0.3)


def test_a_blob_beside_the_shaft_is_not_counted():
    tip, entry = (180.0, 128.0), (20.0, 128.0)
    mask = tapered_tool(tip, entry, 8.0, 8.0)
    mask[128 + 8: 128 + 16, 60:180] = 1.0  # another structure 4 px beside the shaft's edge
    assert tip_width(mask, tip, entry) == pytest.approx(8.0, abs=0.25)
    touching = mask.copy()
    touching[128 + 4: 128 + 8, 60:180] = 1.0  # the same, merged with the shaft: wider
    assert tip_width(touching, tip, entry) > 12.0


def test_a_shaft_cut_by_the_views_edge_is_measured_inside_it():
    # an 8 px shaft leaving the content disc (radius 100 px) obliquely within the window: the
    # lines the disc's edge cuts look narrower and would tilt the line up at the tip; given
    # the content area, they are not measured, and the width is the shaft's
    yy, xx = np.mgrid[0:N, 0:N]
    content = (xx - 127.5) ** 2 + (yy - 127.5) ** 2 <= 100.0 ** 2
    for tip_x in (130.0, 140.0):
        tip, entry = (tip_x, 215.0), (250.0, 215.0)
        mask = tapered_tool(tip, entry, 8.0, 8.0) * content
        assert tip_width(mask, tip, entry) > 9.5
        assert tip_width(mask, tip, entry, content=content) == pytest.approx(8.0, abs=0.3)
    with pytest.raises(ValueError, match="content area"):
        shaft_widths(mask, tip, entry, content=content[:100])


def test_no_width_without_enough_shaft():
    tip, entry = (60.0, 128.0), (40.0, 128.0)  # 20 px of tool: a few normal lines only
    mask = tapered_tool(tip, entry, 8.0, 8.0)
    assert tip_width(mask, tip, entry) is None
    assert tip_width(np.zeros((N, N), np.float32), (150.0, 128.0), (10.0, 128.0)) is None
    # a tool wider than the normal lines reach has no edges to measure
    wide = tapered_tool((180.0, 128.0), (10.0, 128.0), 60.0, 60.0)
    assert tip_width(wide, (180.0, 128.0), (10.0, 128.0)) is None


def test_width_disparity_and_the_check():
    # 5 mm shaft 11.6 px wide, 1.6 mm baseline: 3.71 px, whatever the focal length
    assert width_disparity(11.6, 0.0016, 0.005) == pytest.approx(3.712)
    with pytest.raises(ValueError, match="diameter"):
        width_disparity(10.0, 0.0016, 0.0)
    assert not disparity_disagrees(3.7, 3.71, 0.3)
    assert not disparity_disagrees(4.8, 3.71, 0.3)  # log 1.29 = 0.26
    assert disparity_disagrees(1.85, 3.71, 0.3)      # the NCC's half-disparity peak
    assert disparity_disagrees(0.0, 3.71, 0.3)
    with pytest.raises(ValueError, match="start_px"):
        ShaftWidthParams(start_px=60.0, end_px=57.0)
    with pytest.raises(ValueError, match="threshold"):
        ShaftWidthParams(threshold=1.0)


def test_the_window_measures_where_its_texture_is():
    # a tool from the tip (x = 4) to the right across a 32 px window; its horizontal
    # gradients (vertical stripes) only 16-20 px behind the tip: the NCC's shift is set there
    gray = np.full((32, 32), 100.0, np.float32)
    mask = np.zeros((32, 32), bool)
    mask[12:20, 4:] = True
    gray[12:20, 20:25:2] = 200.0
    offset = window_offset(gray, mask, (4.0, 16.0), (1.0, 0.0))
    assert offset == pytest.approx(18.0, abs=1.5)
    # texture all along it: the middle of the tool pixels and their rim (columns 3-31),
    # 13.5 px behind the tip
    stripes = np.where((np.arange(32) // 2 % 2)[None, :].repeat(32, 0) == 1, 200.0, 100.0)
    assert window_offset(stripes, mask, (4.0, 16.0), (1.0, 0.0)) == pytest.approx(13.5, abs=1.5)
    # reversed axis: in front of the tip is negative
    assert window_offset(stripes, mask, (4.0, 16.0), (-1.0, 0.0)) < -10.0
    assert window_offset(stripes[..., None], mask, (4.0, 16.0), (1.0, 0.0)) == pytest.approx(
        13.5, abs=1.5)  # (H, W, 1), as stereo takes
    # a tool that fills too little of the window (stereo then matches all of it): none
    assert window_offset(stripes, mask, (4.0, 16.0), (1.0, 0.0), min_fraction=0.5) is None
    assert window_offset(gray * 0 + 50, mask, (4.0, 16.0), (1.0, 0.0)) is None  # no gradient
    assert window_offset(gray, np.zeros_like(mask), (4.0, 16.0), (1.0, 0.0)) is None
    with pytest.raises(ValueError, match="window"):
        window_offset(gray, mask[:10], (4.0, 16.0), (1.0, 0.0))


def test_the_disparity_is_carried_from_the_window_to_the_tip():
    # width 5 px at the tip growing 0.05 px per px: 10 px behind it, 1.1 times the tip's
    assert disparity_at_tip(3.3, (5.0, 0.05), 10.0) == pytest.approx(3.0)
    assert disparity_at_tip(3.0, (5.0, 0.0), 10.0) == 3.0  # a shaft parallel to the image
    # a correction beyond the check's tolerance (factor 1.35) is not the shaft's: as measured
    assert disparity_at_tip(3.0, (5.0, 0.5), 10.0) == 3.0
    assert disparity_at_tip(3.0, (5.0, -0.6), 10.0) == 3.0  # factor <= 0
    assert disparity_at_tip(3.0, (0.0, 0.1), 10.0) == 3.0  # no width, no line
