"""Tool parts the segmenter left out, filled from the frame's colours (vision.mask_completion),
and the loop's fast path with it (FrameToMeasurement(complete_masks=True))."""

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from endo_drake.vision.frame_to_measurement import FrameToMeasurement
from endo_drake.vision.mask_completion import CompletionParams, complete_mask


def khaki(h=256, w=256, seed=0):
    """A textured khaki background (the dVRK pairs' board), BGR uint8."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 6, (h, w, 3)), (0, 0), 1.2)
    return np.clip(np.array([90, 150, 160], float) + noise, 0, 255).astype(np.uint8)


def wide_shaft(seed=0):
    """A wide black shaft from the top edge (x 100-130) down to y = 180 on khaki, and the
    strip of it along its right edge that a segmenter tuned on thin shafts marks."""
    img = khaki(seed=seed)
    rng = np.random.default_rng(seed + 1)
    shaft = np.zeros(img.shape[:2], bool)
    shaft[:180, 100:131] = True
    img[shaft] = np.clip(28 + rng.normal(0, 4, (shaft.sum(), 3)), 0, 255).astype(np.uint8)
    strip = np.zeros_like(shaft)
    strip[60:150, 124:131] = True
    return img, shaft, strip


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_a_shaft_marked_in_a_strip_is_filled_and_the_background_is_not():
    img, shaft, strip = wide_shaft()
    assert iou(strip, shaft) < 0.15
    done = complete_mask(img, strip)
    assert iou(done, shaft) > 0.9
    assert (done & ~shaft).sum() < 0.02 * shaft.sum()
    assert done[0:5, 100:131].mean() > 0.9  # it reaches the frame's edge where it enters
    assert (done & strip).sum() == strip.sum()  # nothing of the mask is taken away


def test_nothing_is_added_when_the_part_looks_like_its_surround():
    """A pale jaw over a white board: the two colour models are not told apart."""
    rng = np.random.default_rng(4)
    board = 225 + cv2.GaussianBlur(rng.normal(0, 6, (256, 256, 3)), (0, 0), 1.0)
    board[100:160, 100:120] -= 4  # the jaw: a little darker than the board
    img = np.clip(board, 0, 255).astype(np.uint8)
    mask = np.zeros(img.shape[:2], bool)
    mask[100:160, 116:120] = True
    assert np.array_equal(complete_mask(img, mask), mask)


def test_a_growth_that_runs_away_is_refused():
    """The strip's colour goes on into a large dark region beyond its ring (a dark wall):
    more than max_growth times the part, so the part is left as it was."""
    img, _shaft, strip = wide_shaft()
    img[180:, :] = 30  # the shaft runs into a dark region filling the lower part
    done = complete_mask(img, strip, params=CompletionParams(reach_length_fraction=4.0))
    assert np.array_equal(done, strip)


def test_a_growth_into_a_board_of_the_tools_colour_is_refused():
    """A pale steel shaft marked where it lies over a white board of its own colour (the
    loop's LASTT trainer), pink walls round both: the board is like the shaft and the walls
    are the surround, so the growth fills the board; the result is no straight bar, so the
    part is left as it was."""
    rng = np.random.default_rng(5)
    img = np.clip(np.array([120, 110, 200], float)
                  + cv2.GaussianBlur(rng.normal(0, 5, (256, 256, 3)), (0, 0), 1.0),
                  0, 255).astype(np.uint8)  # pink walls
    board = np.zeros(img.shape[:2], bool)
    board[90:200, 60:200] = True
    img[board] = np.clip(225 + rng.normal(0, 3, (board.sum(), 3)), 0, 255).astype(np.uint8)
    shaft = np.zeros_like(board)
    cv2.line(shaft.view(np.uint8), (20, 20), (120, 140), 1, 9)
    img[shaft] = np.clip(222 + rng.normal(0, 3, (shaft.sum(), 3)), 0, 255).astype(np.uint8)
    part = shaft & ~board
    part[:40] = False  # the segmenter marked the shaft's stretch over the walls, in part
    grown = complete_mask(img, part, params=CompletionParams(min_elongation=0.0,
                                                             max_spread_thickness=1e9))
    assert (grown & board).sum() > 0.25 * board.sum()  # without the shape check: the board
    assert np.array_equal(complete_mask(img, part), part)


def test_a_ragged_blob_is_no_bar():
    """A region 2.4 times as long as wide, holed every 40 px (what a part grows into on
    textured tissue of its colour: CholecSeg8k video01 frame 6, the liver): its largest
    inscribed circle is small for its area, but its area over its length, its mean width,
    is not, so it is no straight bar; a solid bar of the same length is one."""
    from endo_drake.vision.mask_completion import _straight_bar
    blob = np.zeros((256, 256), bool)
    blob[40:208, 90:160] = True  # 168 x 70 px
    for y in range(60, 208, 40):
        for x in range(110, 160, 40):
            blob[y - 1:y + 2, x - 1:x + 2] = False
    inscribed = cv2.distanceTransform(np.pad(blob, 1).astype(np.uint8), cv2.DIST_L2, 3)
    assert 168 >= 3 * 2 * inscribed.max()  # by its inscribed circle alone: a bar
    assert not _straight_bar(blob, 3.0, 1.5)
    bar = np.zeros_like(blob)
    bar[40:208, 110:134] = True  # 168 x 24 px
    assert _straight_bar(bar, 3.0, 1.5)


def test_specks_and_parts_outside_the_allowed_area():
    img, shaft, strip = wide_shaft()
    speck = np.zeros_like(strip)
    speck[100:103, 120:123] = True  # 9 px: below min_part_px
    assert np.array_equal(complete_mask(img, speck), speck)
    allowed = np.ones_like(strip)
    allowed[:30] = False  # a black letterbox bar: no tool there
    done = complete_mask(img, strip, allowed)
    assert not (done & ~allowed).any()
    assert iou(done, shaft & allowed) > 0.9


def test_bad_inputs_are_refused_by_name():
    img, _, strip = wide_shaft()
    with pytest.raises(ValueError, match="uint8"):
        complete_mask(img.astype(np.float32), strip)
    with pytest.raises(ValueError, match="mask"):
        complete_mask(img, strip[:100])
    with pytest.raises(ValueError, match="allowed"):
        complete_mask(img, strip, strip[:100])
    assert not complete_mask(img, np.zeros_like(strip)).any()


class StripSegmenter:
    """Tool = the right edge of the dark shaft only (what a loop-tuned file marks of a wide,
    near shaft)."""

    model = SimpleNamespace(config=SimpleNamespace(input_size=256))

    def probabilities_square(self, square_bgr):
        dark = square_bgr.max(axis=2) < 60
        right_edge = dark & ~np.roll(dark, -7, axis=1)
        right_edge[:60] = False
        right_edge[150:] = False
        return right_edge.astype(np.float32)

def test_frame_to_measurement_with_completion_finds_the_wide_shafts_tip():
    """Over a strip of a wide shaft the localizer finds a short tool, or none; completed,
    the shaft enters at the frame's edge and its tip is at its end (y = 180)."""
    img, _, _ = wide_shaft()
    frame = cv2.resize(img, (512, 512), interpolation=cv2.INTER_LINEAR)
    with_rule = FrameToMeasurement(StripSegmenter(), None, extend_jaws=False,
                                   complete_masks=True).pair(frame, None)
    without = FrameToMeasurement(StripSegmenter(), None, extend_jaws=False).pair(frame, None)
    (inst,) = with_rule.instruments
    assert min(math.dist(t, (230, 359)) for t in inst.tips) < 12.0
    assert all(min(math.dist(t, (230, 359)) for t in i.tips) > 30.0
               for i in without.instruments)
