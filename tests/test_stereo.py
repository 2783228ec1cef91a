"""NCC stereo matching: known shifts of synthetic textures, edges, no texture, real pairs."""

import numpy as np
import pytest

from endo_drake.analysis import stereo_dvrk
from endo_drake.vision.stereo import match_disparity, triangulate


def texture(h=240, w=400, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.random((h // 4 + 2, w // 4 + 2))
    import cv2
    img = cv2.resize(base, (w + 8, h + 8), interpolation=cv2.INTER_CUBIC)[4:-4, 4:-4]
    return (255 * (img - img.min()) / np.ptp(img)).astype(np.float32)


def shifted(img, d):
    """The right view of a fronto-parallel plane: right(x) = left(x + d), sub-pixel."""
    import cv2
    M = np.float32([[1, 0, -d], [0, 1, 0]])  # forward map: x_right = x_left - d
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("d", [0.0, 3.25, 17.5, 40.8, 101.4])
def test_known_subpixel_disparity(d):
    left = texture()
    right = shifted(left, d)
    for xy in [(200, 120), (250.0, 60.0), (330, 200)]:
        r = match_disparity(left, right, xy, window=32)
        assert r.ok and r.score > 0.95
        assert abs(r.value - d) < 0.15


def test_several_points_and_colour_images():
    left = np.repeat(texture()[..., None], 3, axis=2).astype(np.uint8)
    right = np.repeat(shifted(texture(), 12.0)[..., None], 3, axis=2).astype(np.uint8)
    out = match_disparity(left, right, np.array([[150, 100], [300, 150]]), window=32)
    assert len(out) == 2 and all(abs(o.value - 12.0) < 0.3 for o in out)


def test_window_at_the_image_edge_shrinks_and_still_matches():
    left = texture()
    right = shifted(left, 10.0)
    r = match_disparity(left, right, (395, 5), window=32)  # corner: window cut
    assert r.ok and abs(r.value - 10.0) < 0.3
    assert match_disparity(left, right, (399, 239), window=64).reason == "window cut too small"
    assert match_disparity(left, right, (500, 10)).reason == "outside the image"
    assert match_disparity(left, right, (np.nan, 10)).reason == "outside the image"


def test_untextured_window_and_empty_search_give_nan_with_a_reason():
    flat = np.full((100, 200), 128, np.float32)
    r = match_disparity(flat, flat, (100, 50), window=32)
    assert np.isnan(r.value) and r.reason == "untextured"
    left = texture(100, 200)
    r = match_disparity(left, left, (20, 50), window=32, min_disparity=30)
    assert np.isnan(r.value) and r.reason == "search range empty"
    noise = np.random.default_rng(1).random((100, 200)).astype(np.float32) * 255
    r = match_disparity(left, noise, (100, 50), window=32, min_score=0.8)
    assert np.isnan(r.value) and r.reason == "no clear match"


def test_max_disparity_limits_the_search():
    left = texture()
    right = shifted(left, 50.0)
    r = match_disparity(left, right, (250, 120), window=32, max_disparity=20)
    assert not (r.ok and abs(r.value - 50.0) < 1.0)


def test_triangulate():
    p = triangulate((700.0, 300.0), 28.0, 1400.0, 1400.0, 960.0, 540.0, 0.0016)
    np.testing.assert_allclose(p, [(700 - 960) * 0.08 / 1400, (300 - 540) * 0.08 / 1400, 0.08])
    assert np.all(np.isnan(triangulate((1, 1), 0.0, 1, 1, 0, 0, 1)))
    assert np.all(np.isnan(triangulate((1, 1), np.nan, 1, 1, 0, 0, 1)))


def test_bad_arguments():
    with pytest.raises(ValueError, match="differ in size"):
        match_disparity(np.zeros((10, 10)), np.zeros((10, 12)), (5, 5))
    with pytest.raises(ValueError, match="window"):
        match_disparity(np.zeros((10, 10)), np.zeros((10, 10)), (5, 5), window=2)


@pytest.mark.skipif(not (stereo_dvrk.DVRK_DIR / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is absent")
def test_real_dvrk_pairs_meet_the_targets():
    result = stereo_dvrk.evaluate()
    assert result["matched"] >= 48
    assert result["median_abs_disparity_error_px"] <= 1.5
    assert result["rms_3d_ours_m"] <= 0.003
    assert result["rms_3d_ours_m"] < result["rms_3d_hand_clicks_m"]


@pytest.mark.skipif(not (stereo_dvrk.DVRK_DIR / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is absent")
def test_the_dvrk_shafts_width_agrees_with_its_stereo():
    """vision.shaft_width on real da Vinci frames (set on the simulated loop's frames, never
    on these): the diameter that makes each tip's shaft width and NCC disparity agree is the
    instrument's 8 mm, within the check's factor 1.35 for every tip."""
    from endo_drake.analysis.shaft_check import dvrk_diameters
    diameters = np.array([r["diameter_mm"] for r in dvrk_diameters()])
    assert len(diameters) >= 45
    assert 7.0 <= np.median(diameters) <= 9.0
    assert np.all(np.abs(np.log(diameters / 8.0)) <= 0.3)


def test_tool_mask_keeps_the_background_out_of_the_window():
    # A textured tool (disparity 6 px) in front of a textured background (disparity 2 px); the
    # window around the tool's tip holds mostly background.
    rng = np.random.default_rng(4)
    h, w = 80, 200
    back = rng.uniform(0, 255, (h, w + 20)).astype(np.float32)
    tool = rng.uniform(0, 255, (h, w + 20)).astype(np.float32)
    inside = np.zeros((h, w), bool)
    inside[36:44, 60:101] = True  # a bar ending at x = 100
    left = np.where(inside, tool[:, 10:10 + w], back[:, 10:10 + w])
    right_inside = np.zeros((h, w), bool)
    right_inside[36:44, 54:95] = True  # the bar 6 px to the left in the right image
    right = np.where(right_inside, tool[:, 16:16 + w], back[:, 12:12 + w])
    left, right = left.astype(np.uint8), right.astype(np.uint8)
    masked = match_disparity(left, right, (98, 40), window=32, mask=inside)
    assert masked.ok and abs(masked.value - 6.0) < 0.3
    plain = match_disparity(left, right, (98, 40), window=32)
    assert not plain.ok or abs(plain.value - 6.0) > 1.0  # the background wins
    with pytest.raises(ValueError, match="mask"):
        match_disparity(left, right, (98, 40), mask=np.zeros((3, 3), bool))


def bar_before_a_background(seed, rows, tool):
    """A horizontal bar (the given rows, x 60-100, its tip at x = 100) of texture `tool`
    (h, w + 20) at 6 px of disparity before a random texture at 2 px: (left, right, the
    bar's left mask, its right mask)."""
    h, w = 80, 200
    back = np.random.default_rng(seed).uniform(0, 255, (h, w + 20)).astype(np.float32)
    inside, right_inside = np.zeros((h, w), bool), np.zeros((h, w), bool)
    inside[rows, 60:101] = True
    right_inside[rows, 54:95] = True
    left = np.where(inside, tool[:, 10:10 + w], back[:, 10:10 + w]).astype(np.uint8)
    right = np.where(right_inside, tool[:, 16:16 + w], back[:, 12:12 + w]).astype(np.uint8)
    return left, right, inside, right_inside


def test_a_silhouette_that_shows_the_background_is_refused():
    """A pale, hardly textured tool (disparity 6 px) before a strongly textured background
    (2 px): the template's rim around the tool holds the background's texture and matches
    it; the tool's pixels alone match the tool. Where the two disagree the disparity is
    NaN with `consistency`, not the background's (a pale jaw over the white board in the
    loop's scene)."""
    rng = np.random.default_rng(4)
    pale = 128 + rng.normal(0, 6, (80, 220)).astype(np.float32)
    left, right, inside, right_inside = bar_before_a_background(4, slice(34, 46), pale)
    d = match_disparity(left, right, (98, 40), window=32, mask=inside, consistency=0.2)
    assert not d.ok and d.reason == "silhouette and tool disagree"
    unchecked = match_disparity(left, right, (98, 40), window=32, mask=inside)
    assert unchecked.ok and abs(unchecked.value - 2.0) < 0.5  # the background's
    with pytest.raises(ValueError, match="consistency"):
        match_disparity(left, right, (98, 40), mask=inside, consistency=-1.0)
    # the same tool with texture of its own: both agree on its disparity
    textured = np.where(inside, rng.uniform(0, 255, inside.shape), left).astype(np.uint8)
    shifted_tool = np.roll(np.where(inside, textured, 0), -6, axis=1)
    right2 = np.where(right_inside, shifted_tool, right).astype(np.uint8)
    d2 = match_disparity(textured, right2, (98, 40), window=32, mask=inside, consistency=0.2)
    assert d2.ok and abs(d2.value - 6.0) < 0.3


def test_a_window_the_tool_fills_too_little_of_shrinks_about_the_tip():
    """A thin textured bar (4 px) ending at the tip fills under 15 % of a 32 px window even
    with its rim: with `shrink` the window shrinks about the tip until the tool fills
    enough, and the match is the tool's (6 px), not the background's (2 px)."""
    tool = np.random.default_rng(6).uniform(0, 255, (80, 220)).astype(np.float32)
    left, right, inside, _ = bar_before_a_background(5, slice(38, 42), tool)
    d = match_disparity(left, right, (99, 40), window=32, mask=inside, shrink=True)
    assert d.ok and abs(d.value - 6.0) < 0.3
    whole = match_disparity(left, right, (99, 40), window=32, mask=inside)
    assert not whole.ok or abs(whole.value - 6.0) > 1.0  # the background's


def test_images_of_other_channel_counts_are_clear_errors():
    """Issue 29, item 6: 1- or 2-channel input gave a raw OpenCV error."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (60, 80), dtype=np.uint8)
    assert match_disparity(img[..., None], img[..., None], (40, 30), window=16).ok
    two = np.stack([img, img], axis=2)
    with pytest.raises(ValueError, match="left image: expected gray"):
        match_disparity(two, two, (40, 30), window=16)
