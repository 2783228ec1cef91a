"""The fast frame -> measurement path: the interleaved rectifier's lookups against the full-frame
steps, tips and 3D positions of a synthetic stereo frame, the bounded stereo search, the
prefetcher, and the fixture's one-decomposition damping."""

import threading

import cv2
import numpy as np
import pytest

from endo_drake.stations.fixture import critical_damping, damped_task_inertia, task_inertia
from endo_drake.systems.prefetch import FramePrefetcher
from endo_drake.vision.content import content_from_circle
from endo_drake.vision.frame_to_measurement import (
    FrameToMeasurement,
    RectifiedPair,
    StereoIntrinsics,
)
from endo_drake.vision.preprocess import (
    InterleavedRectifier,
    StereoCalibration,
    content_crop,
    split_interleaved,
)

W, H, F, BASELINE, DISPARITY = 960, 540, 300.0, 0.0016, 8.0


def textured(h, w, seed=0, cell=6):
    rng = np.random.default_rng(seed)
    small = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w]
    return cv2.cvtColor((np.clip(img, 0, 1) * 200 + 30).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def calibration(tilt=0.0, k1=0.0):
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    R = cv2.Rodrigues(np.array([0.0, tilt, 0.0]))[0]
    return StereoCalibration((W, H), K, [k1, 0, 0, 0, 0], K, [k1, 0, 0, 0, 0], R,
                             [-BASELINE, 0, 0])


def interleave(left, right):
    grab = np.empty((H, W, 3), np.uint8)  # each view's H / 2 rows, left on even rows
    grab[0::2] = cv2.resize(left, (W, H // 2), interpolation=cv2.INTER_AREA)
    grab[1::2] = cv2.resize(right, (W, H // 2), interpolation=cv2.INTER_AREA)
    return grab


def test_content_square_and_windows_match_the_full_frame_steps():
    calib = calibration(tilt=0.01, k1=-0.05)
    grab = interleave(textured(H, W, 0, 24), textured(H, W, 1, 24))
    left, right = calib.rectify(*split_interleaved(grab, height=H))
    content = content_from_circle((H, W), (W - 1) / 2, (H - 1) / 2, H / 2)
    slow, crop = content_crop(left, content, 256)
    rect = InterleavedRectifier(calib, (W, H), H // 2)
    fast = rect.content_square(grab, crop)
    assert fast.shape == slow.shape == (256, 256, 3)
    diff = np.abs(fast.astype(int) - slow)
    assert diff.mean() < 1.0 and np.percentile(diff, 99) < 4  # (measured 0.3 and 1)
    for view, full in ((0, left), (1, right)):
        window = rect.window(grab, view, 400, 200, 464, 264)
        assert window.shape == (64, 64, 3)
        assert np.abs(window.astype(int) - full[200:264, 400:464]).mean() < 0.6
    with pytest.raises(ValueError, match="interleaved frame"):
        rect.content_square(grab[:100], crop)


class RedlessSegmenter:
    """A segmenter for the tool scene: the tools are the pixels without red."""

    def __init__(self):
        self.calls = 0

    def probabilities_square(self, square):
        assert square.shape == (256, 256, 3)
        self.calls += 1
        return (square[..., 2] < 15).astype(np.float32)


def tool_scene():
    """Two straight tools entering the content disc from left and right; the right view sees
    the whole scene shifted by DISPARITY px. Returns left, right, content, the tool mask at
    full resolution and the two tip points."""
    content = content_from_circle((H, W), (W - 1) / 2, (H - 1) / 2, H / 2)
    mask = np.zeros((H, W), np.uint8)
    tips = [(430.0, 300.0), (540.0, 290.0)]
    cv2.line(mask, (260, 380), (int(tips[0][0]), int(tips[0][1])), 1, 24)
    cv2.line(mask, (700, 370), (int(tips[1][0]), int(tips[1][1])), 1, 24)
    mask &= content.mask.astype(np.uint8)
    left = textured(H, W, 3, 6)
    left[mask > 0] = textured(H, W, 4, 3)[mask > 0]
    left[mask > 0, 2] = 0  # no red in the tools (RedlessSegmenter)
    left[~content.mask] = 0
    right = cv2.warpAffine(left, np.float32([[1, 0, -DISPARITY], [0, 1, 0]]), (W, H))
    return left, right, content, mask, tips


def pipeline(content, rectifier=None):
    seg = RedlessSegmenter()
    return seg, FrameToMeasurement(seg, content, StereoIntrinsics(F, F, (W - 1) / 2,
                                                                  (H - 1) / 2, BASELINE),
                                   rectifier, window=32)


def test_tips_disparity_and_3d_of_a_rectified_pair():
    left, right, content, _, tips = tool_scene()
    seg, f2m = pipeline(content)
    result = f2m.pair(left, right)
    assert seg.calls == 1 and {i.side for i in result.instruments} == {"left", "right"}
    found = [t.xy for t in result.tips]
    for truth in tips:
        assert min(np.hypot(x - truth[0], y - truth[1]) for x, y in found) < 15
    for t in result.tips:
        assert t.disparity.ok and abs(t.disparity.value - DISPARITY) < 0.3, t.disparity
        assert t.position_m[2] == pytest.approx(F * BASELINE / t.disparity.value)
    # The search range is the caller's (the EKF's prediction): one without the disparity
    # finds no match there.
    far = f2m.pair(left, right, disparity_ranges={"left": (20.0, 30.0)})
    assert all(not t.disparity.ok or abs(t.disparity.value - DISPARITY) > 5
               for t in far.tips if t.side == "left")
    assert all(t.disparity.ok for t in far.tips if t.side == "right")
    # Without the right view: tips, no stereo.
    mono = f2m.pair(left, None)
    assert mono.tips and all(t.disparity is None for t in mono.tips)


def test_a_match_below_the_minimum_score_is_refused():
    """camera.stereo_min_score: the same pair, its right view's texture noised so that the
    matches score about 0.8, gives disparities at the default 0.5 and none at 0.95."""
    left, right, content, _, _ = tool_scene()
    rng = np.random.default_rng(0)
    noisy = np.clip(right.astype(int) + rng.normal(0, 40, right.shape), 0, 255).astype(np.uint8)
    scores = {}
    for min_score in (0.5, 0.95):
        f2m = FrameToMeasurement(RedlessSegmenter(), content, StereoIntrinsics(
            F, F, (W - 1) / 2, (H - 1) / 2, BASELINE), window=32, stereo_min_score=min_score)
        scores[min_score] = [t.disparity for t in f2m.pair(left, noisy).tips]
    assert all(d.ok and abs(d.value - DISPARITY) < 0.5 and d.score < 0.95 for d in scores[0.5])
    assert all(not d.ok and d.reason == "no clear match" for d in scores[0.95])
    with pytest.raises(ValueError, match="stereo_min_score"):
        FrameToMeasurement(RedlessSegmenter(), content, stereo_min_score=1.5)


def test_a_disparity_the_shafts_width_contradicts_is_refused():
    """camera.stereo_shaft_diameter_mm: the scene's tools are 24 px wide and 8 px of disparity
    apart, as 4.8 mm shafts are (d = w b / D); told they are 9.6 mm thick (so twice as far, 4
    px), the pipeline refuses their disparity; told 4.8 mm, it keeps it."""
    left, right, content, _, _ = tool_scene()
    found = {}
    for diameter in (None, 0.0048, 0.0096):
        f2m = FrameToMeasurement(RedlessSegmenter(), content, StereoIntrinsics(
            F, F, (W - 1) / 2, (H - 1) / 2, BASELINE), window=32, shaft_diameter_m=diameter)
        found[diameter] = [t.disparity for t in f2m.pair(left, right).tips]
    for diameter in (None, 0.0048):
        assert found[diameter] and all(d.ok and abs(d.value - DISPARITY) < 0.3
                                       for d in found[diameter])
    assert found[0.0096] and all(not d.ok and d.reason == FrameToMeasurement.SHAFT_DISAGREES
                                 for d in found[0.0096])
    with pytest.raises(ValueError, match="shaft_diameter_m"):
        FrameToMeasurement(RedlessSegmenter(), content, shaft_diameter_m=0.0)
    with pytest.raises(ValueError, match="shaft_tolerance"):
        FrameToMeasurement(RedlessSegmenter(), content, shaft_tolerance=0.0)


def inclined_scene(k, d0=DISPARITY, w0=12.0, tip=(400.0, 270.0)):
    """One tool from `tip` to the right past the content disc, inclined in depth: its width
    w0 (1 + k s) and its disparity d0 (1 + k s) grow with the distance s (px) behind the tip
    (1 / Z is affine along its image), and the right view is the left one warped by that
    disparity. Returns left, right, content."""
    content = content_from_circle((H, W), (W - 1) / 2, (H - 1) / 2, H / 2)
    scale, (tx, ty), ex = 8, tip, 800.0
    we = w0 * (1 + k * (ex - tx))
    big = np.zeros((H * scale, W * scale), np.uint8)
    poly = np.array([[tx, ty - w0 / 2], [ex, ty - we / 2], [ex, ty + we / 2],
                     [tx, ty + w0 / 2]])
    cv2.fillPoly(big, [np.round((poly + 0.5) * scale - 0.5).astype(np.int32)], 1)
    mask = (cv2.resize(big.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA) > 0.5) \
        & content.mask
    left = textured(H, W, 3, 6)
    left[mask] = textured(H, W, 4, 3)[mask]
    left[mask, 2] = 0  # no red in the tool (RedlessSegmenter)
    left[~content.mask] = 0
    # x_r = x_l - d0 (1 + k (x_l - tx)), solved for x_l
    xr = np.tile(np.arange(W, dtype=np.float32), (H, 1))
    yr = np.tile(np.arange(H, dtype=np.float32)[:, None], (1, W))
    right = cv2.remap(left, (xr + d0 - d0 * k * tx) / (1 - d0 * k), yr, cv2.INTER_LINEAR)
    return left, right, content


def test_the_disparity_is_corrected_for_the_tool_behind_the_tip():
    """camera.stereo_shaft_correction: on a tool inclined in depth, the masked window about
    the tip also holds the nearer tool behind it and measures too large a disparity; the
    correction takes that excess (beyond the NCC's own bias on the same tool parallel to the
    image, which it leaves unchanged) down on every incline tried, to under a third on a
    20 px wide tool; it rests on the width line's slope, which a 12 px tool (6 px of the
    square) gives less well: at k = 0.008 it over-corrects, yet by less than the excess."""
    tx = 400.0

    def measured(k, w0, correction):
        left, right, content = inclined_scene(k, w0=w0, tip=(tx, 270.0))
        f2m = FrameToMeasurement(RedlessSegmenter(), content, StereoIntrinsics(
            F, F, (W - 1) / 2, (H - 1) / 2, BASELINE), window=32, shaft_correction=correction)
        (tip,) = f2m.pair(left, right).tips
        assert tip.disparity.ok
        return tip, DISPARITY * (1 + k * (tip.xy[0] - tx))

    for w0, share in ((20.0, 0.3), (12.0, 1.0)):
        flat, _ = measured(0.0, w0, False)
        assert measured(0.0, w0, True)[0].disparity.value == pytest.approx(
            flat.disparity.value, abs=0.01)
        bias = flat.disparity.value - DISPARITY  # the NCC's own, on this tool
        for k in (0.002, 0.004, 0.006, 0.008):
            (raw, truth), (corrected, _) = measured(k, w0, False), measured(k, w0, True)
            excess = raw.disparity.value - truth - bias
            assert excess > 0.05  # the window's tool behind the tip
            assert abs(corrected.disparity.value - truth - bias) < share * excess, (w0, k)
            assert corrected.position_m[2] == pytest.approx(
                F * BASELINE / corrected.disparity.value)


def test_interleaved_frame_gives_the_pairs_measurement():
    left, right, content, _, _ = tool_scene()
    rect = InterleavedRectifier(None, (W, H), H // 2)
    grab = interleave(left, right)
    _, f2m = pipeline(content, rect)
    from_grab = f2m.interleaved(grab)
    from_pair = f2m.pair(*split_interleaved(grab, height=H))
    assert len(from_grab.tips) == len(from_pair.tips) >= 2
    for a, b in zip(from_grab.tips, from_pair.tips, strict=True):
        # the squares differ by the lookup's resampling only
        assert np.hypot(a.xy[0] - b.xy[0], a.xy[1] - b.xy[1]) < 2.0
        assert a.disparity.ok and abs(a.disparity.value - b.disparity.value) < 0.1
    _, no_rect = pipeline(content)
    with pytest.raises(ValueError, match="rectifier"):
        no_rect.interleaved(grab)
    with pytest.raises(ValueError, match="depth_range_m"):
        FrameToMeasurement(None, content, depth_range_m=(0.1, 0.05))


def test_segmenter_batch_equals_single_squares_and_cuda_is_checked():
    import torch

    from endo_drake.vision.segmentation import Segmenter
    seg = Segmenter.load()
    rng = np.random.default_rng(0)
    squares = [rng.integers(0, 255, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    batch = seg.probabilities_squares(squares)
    assert batch.shape == (2, 256, 256)
    for p, sq in zip(batch, squares, strict=True):  # float32 sums in another order: ~1e-5
        np.testing.assert_allclose(p, seg.probabilities_square(sq), atol=1e-4)
    with pytest.raises(ValueError, match="square 1"):
        seg.probabilities_squares([squares[0], squares[1][:100]])
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            Segmenter.load(device="cuda")


class Frame:
    def __init__(self, index):
        self.index, self.time = index, index / 9.0


def test_prefetcher_returns_the_works_results_once_per_frame():
    release = threading.Event()
    seen = []

    def work(frame):
        release.wait(5.0)
        seen.append(frame.index)
        return frame.index * 10

    pre = FramePrefetcher(work, keep=4)
    for i in range(3):
        pre.submit(Frame(i))
    pre.submit(Frame(0))  # again: not twice
    release.set()
    assert [pre.get(Frame(i)) for i in range(3)] == [0, 10, 20]
    assert pre.get(Frame(1)) == 10  # asked again: the same result, counted once
    assert pre.get(Frame(7)) == 70  # never submitted: computed here
    assert sorted(seen) == [0, 1, 2, 7]
    assert pre.counts["submitted"] == 3 and pre.counts["computed in line"] == 1
    assert pre.counts["done in time"] + pre.counts["waited"] == 3
    for i in range(10, 20):  # only the newest `keep` are kept
        pre.submit(Frame(i))
    assert pre.get(Frame(19)) == 190 and len(pre._futures) <= 4
    pre.close()


def test_prefetcher_drops_a_frame_over_its_budget_for_every_stage():
    """Issue 29: a frame whose vision overruns its wall-clock budget is dropped and counted,
    the same way for every stage that asks (even once the worker has finished it); the
    frames after it are served as usual."""
    slow = threading.Event()

    def work(frame):
        if frame.index == 1:
            slow.wait(5.0)  # a pathological frame
        return frame.index * 10

    dropped = []

    def overrun(frame, waited_s):
        dropped.append((frame.index, waited_s))
        return -1

    pre = FramePrefetcher(work, budget_s=0.2, overrun=overrun)
    for i in range(2):
        pre.submit(Frame(i))
    assert pre.get(Frame(0)) == 0
    assert pre.get(Frame(1)) == -1
    slow.set()  # the worker finishes it after all ...
    assert pre.get(Frame(1)) == -1  # ... still dropped: the localizer agrees with the segmenter
    pre.submit(Frame(2))
    assert pre.get(Frame(2)) == 20
    assert pre.counts["over budget"] == 1 and len(dropped) == 1
    assert 0.15 < dropped[0][1] < 2.0
    pre.close()
    with pytest.raises(ValueError, match="budget_s"):
        FramePrefetcher(work, budget_s=0.0, overrun=overrun)
    with pytest.raises(ValueError, match="overrun"):
        FramePrefetcher(work, budget_s=1.0)


def test_damped_task_inertia_is_the_two_step_computation():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((6, 6))
    M_inv = np.linalg.inv(A @ A.T + 6 * np.eye(6))
    for rows, K in ((6, np.diag([5e3, 5e3, 300, 300, 300, 2.0])), (2, np.diag([5e3, 5e3]))):
        J = rng.standard_normal((rows, 6))
        Lam, D = damped_task_inertia(J, M_inv, K, 0.8)
        Lam2 = task_inertia(J, M_inv)
        np.testing.assert_allclose(Lam, Lam2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(D, critical_damping(Lam2, K, 0.8), rtol=1e-6, atol=1e-9)
    # A task with a dependent row (rank 2 of 3): the pseudo-inverse's inertia, finite damping.
    J = rng.standard_normal((2, 6))
    J = np.vstack([J, J[0] + J[1]])
    Lam, D = damped_task_inertia(J, M_inv, np.diag([1e3, 1e3, 1e3]), 1.0)
    np.testing.assert_allclose(Lam, task_inertia(J, M_inv), rtol=1e-6, atol=1e-9)
    assert np.all(np.isfinite(D)) and np.allclose(D, D.T)


def test_the_segmenter_sees_the_square_it_was_trained_on():
    """The fast path finds the segmentation area at 480 px wide, as the training renders are:
    its square is the one Segmenter.probabilities takes at full resolution, within pixels."""
    from endo_drake.vision.content import segmentation_area
    left, _, content, _, _ = tool_scene()
    left = (left * 0.8).astype(np.uint8)  # a dimmer rim than the known disc's
    _, f2m = pipeline(content)
    _, crop, disc = f2m.left_square(left)
    _, full = content_crop(left, segmentation_area(left), 256)
    assert disc and abs(crop.x0 - full.x0) <= 3 and abs(crop.y0 - full.y0) <= 3
    assert abs(crop.side - full.side) <= 4


def test_an_unknown_content_disc_is_found_in_the_frames():
    """content=None (an uncalibrated endoscope, the hardware station's calibration file):
    the disc is found in the shrunk frame and the tips are those of the known disc."""
    left, right, content, _, _ = tool_scene()
    _, known = pipeline(content)
    found = FrameToMeasurement(RedlessSegmenter(), None, StereoIntrinsics(
        F, F, (W - 1) / 2, (H - 1) / 2, BASELINE), window=32)
    a, b = known.pair(left, right), found.pair(left, right)
    assert found.content.circle is not None
    assert abs(found.content.circle[2] - content.circle[2]) < 4
    assert len(a.tips) == len(b.tips) >= 2
    for ta, tb in zip(a.tips, b.tips, strict=True):
        assert np.hypot(ta.xy[0] - tb.xy[0], ta.xy[1] - tb.xy[1]) < 3
        assert tb.disparity.ok and abs(tb.disparity.value - DISPARITY) < 0.3


def test_a_given_true_mask_takes_the_segmenters_place_on_the_fast_path():
    """square_of_mask: a full-resolution tool mask as the segmenter's square (area-averaged),
    so that the tips are the loop's; segment_frame uses a frame's true mask (a loop with
    true masks) and never calls the model."""
    from endo_drake.systems.camera_source import StereoFrame
    from endo_drake.systems.segmenter import segment_frame
    left, right, content, mask, tips = tool_scene()
    seg, f2m = pipeline(content)
    square = f2m.square_of_mask(left, mask > 0)
    assert seg.calls == 0
    from_model = f2m.segment_left(left)
    assert np.mean(square.mask != from_model.mask) < 0.01
    result = f2m.localize(RectifiedPair(left, right), square)
    for truth in tips:
        assert min(np.hypot(t.xy[0] - truth[0], t.xy[1] - truth[1]) for t in result.tips) < 15
    with pytest.raises(ValueError, match="mask"):
        f2m.square_of_mask(left, mask[:100])
    seg.calls = 0
    frame = StereoFrame(0, 0.0, left, right, true_mask=mask > 0)
    tool = segment_frame(f2m, frame, H, W)
    assert tool.status == "ok" and seg.calls == 0
    assert np.array_equal(tool.square.mask, square.mask)
    blind = segment_frame(lambda bgr: np.zeros(bgr.shape[:2], bool), frame, H, W)
    assert np.array_equal(blind.mask, mask > 0)
    # a loop with true masks whose frame came without one: no mask, never the model's
    missing = segment_frame(f2m, StereoFrame(1, 0.1, left, right), H, W, true_masks=True)
    assert missing.status.startswith("no true mask") and missing.square is None
    assert seg.calls == 0


def test_the_localizers_opt_in_rules_reach_the_fast_path():
    """FrameToMeasurement's localizer_params reach the localizer (camera.entering_tips in
    the loop): a jaw's end just inside the rim is a tip only with entering_tips."""
    from endo_drake.vision.tooltips import LocalizerParams
    left, right, content, mask, _ = tool_scene()
    mask = mask.copy()
    mask[:, : W // 2] = 0  # the right tool alone, and
    cx, cy, r = (W - 1) / 2, (H - 1) / 2, H / 2
    # a jaw's end 12 px inside the rim at 9 o'clock (5.7 px in the 256 px square)
    cv2.circle(mask, (round(cx - r - 10), round(cy)), 22, 255, -1)
    counts = []
    for params in (None, LocalizerParams(entering_tips=True)):
        seg = RedlessSegmenter()
        f2m = FrameToMeasurement(seg, content, StereoIntrinsics(F, F, (W - 1) / 2, (H - 1) / 2,
                                                                BASELINE),
                                 window=32, extend_jaws=False,  # (the textured background
                                 # would carry the tip on)
                                 **({} if params is None else {"localizer_params": params}))
        result = f2m.localize(RectifiedPair(left, right), f2m.square_of_mask(left, mask > 0))
        counts.append(sum(np.hypot(t.xy[0] - (cx - r + 12), t.xy[1] - cy) < 6
                          for t in result.tips))
    assert counts == [0, 1]


class LargerSquareSegmenter(RedlessSegmenter):
    """RedlessSegmenter working at 320 px, as a file trained with `--input-size 320`: the
    256 px square resized up, its probability at 320."""

    def probabilities_square(self, square):
        self.calls += 1
        big = cv2.resize(square, (320, 320), interpolation=cv2.INTER_LINEAR)
        return (big[..., 2] < 15).astype(np.float32)


def test_a_segmenter_of_another_input_size_gives_the_same_tips():
    """The loop localizes at its own size (256): a segmenter whose probability comes at
    another size (a 320 px file in the simulated loop) is resized to it, not refused."""
    left, right, content, _, _ = tool_scene()
    _, f2m = pipeline(content)
    big = FrameToMeasurement(LargerSquareSegmenter(), content, StereoIntrinsics(
        F, F, (W - 1) / 2, (H - 1) / 2, BASELINE), window=32)
    a, b = f2m.pair(left, right), big.pair(left, right)
    assert len(a.tips) == len(b.tips) >= 2
    for ta, tb in zip(a.tips, b.tips, strict=True):
        assert np.hypot(ta.xy[0] - tb.xy[0], ta.xy[1] - tb.xy[1]) < 3
