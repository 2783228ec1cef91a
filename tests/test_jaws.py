"""Jaws the segmenter lost (vision.jaws): the tool goes on beyond its mask where the image
is unlike the tissue round it."""

import math
from types import SimpleNamespace

import cv2
import numpy as np

from endo_drake.vision.frame_to_measurement import FrameToMeasurement
from endo_drake.vision.jaws import extend_tip, half_width_near


def tissue(h=240, w=320, seed=0):
    """Textured tissue-coloured BGR with a few small specular highlights."""
    rng = np.random.default_rng(seed)
    base = np.array([110, 120, 190], float)  # pinkish
    noise = cv2.GaussianBlur(rng.normal(0, 8, (h, w, 3)), (0, 0), 1.5)
    img = np.clip(base + noise, 0, 255).astype(np.uint8)
    for _ in range(6):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.circle(img, (x, y), 2, (255, 255, 255), -1)
    return img


def tool_frame(jaw_colour=(40, 40, 200), jaw_length=40, seed=0):
    """A dark shaft from the right edge along y = 120, ending at x = 150, and jaws of
    another colour (red metal) beyond it to x = 150 - jaw_length; the mask has the shaft
    only (what a segmenter trained on other instruments sees)."""
    img = tissue(seed=seed)
    mask = np.zeros(img.shape[:2], bool)
    mask[111:130, 150:] = True
    img[mask] = (30, 30, 30)
    jaws = np.zeros_like(mask)
    cv2.fillPoly(jaws.view(np.uint8), [np.array([(150, 113), (150, 127),
                                                 (150 - jaw_length, 121),
                                                 (150 - jaw_length, 119)], np.int32)], 1)
    img[jaws] = jaw_colour
    return img, mask, (150.0 - jaw_length, 120.0)


def test_the_tip_moves_to_the_end_of_jaws_the_mask_lost():
    img, mask, end = tool_frame()
    hw = half_width_near(mask, (150, 120), (319, 120))
    assert 8 <= hw <= 11
    new = extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), hw)
    assert new is not None and math.dist(new, end) < 3.0


def test_no_extension_on_tissue_or_when_the_mask_has_the_jaws():
    img, mask, end = tool_frame()
    img[:, :150] = tissue(seed=3)[:, :150]  # no jaws: tissue (and highlights) beyond
    assert extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), 9.5) is None
    img, mask, end = tool_frame()
    whole = mask | (np.abs(img.astype(int) - (40, 40, 200)).sum(axis=2) < 10)
    tip = (end[0], end[1])
    assert extend_tip(img, whole, tip, (-1.0, 0.0), 9.5) is None


def test_the_reach_is_a_few_half_widths_not_the_frame():
    """A jaw-coloured blob far in front of the tip is not the tool."""
    img, mask, _ = tool_frame(jaw_length=0)
    cv2.circle(img, (40, 120), 8, (40, 40, 200), -1)
    assert extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), 9.5) is None


def test_no_extension_where_a_broad_structure_begins_at_the_tip():
    """A light shaft whose (correct) mask ends where a white board begins: the board is
    unlike the tissue round the tip, but it is as unlike beside the tip as ahead of it, so it
    is not jaws (the simulated trainer's light tools over the LASTT board)."""
    img = tissue()
    img[:, :150] = (235, 235, 235)  # the board: everything left of the tip
    mask = np.zeros(img.shape[:2], bool)
    mask[111:130, 150:] = True
    img[mask] = (200, 200, 205)
    hw = half_width_near(mask, (150, 120), (319, 120))
    assert extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), hw) is None
    # the same jaws as in the first test, on the tissue, still extend
    img, mask, end = tool_frame()
    new = extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), hw)
    assert new is not None and math.dist(new, end) < 3.0


def test_jaws_lying_on_a_board_edge_still_extend():
    """Jaws over tissue with a board on one flank only: still jaws."""
    img, mask, end = tool_frame()
    img[:95, :150] = (235, 235, 235)  # the board above the jaws' flank
    hw = half_width_near(mask, (150, 120), (319, 120))
    new = extend_tip(img, mask, (150.0, 120.0), (-1.0, 0.0), hw)
    assert new is not None and math.dist(new, end) < 3.0


class DarkSegmenter:
    """Tool = dark pixels (the shaft, not the red jaws)."""

    model = SimpleNamespace(config=SimpleNamespace(input_size=256))

    def probabilities_square(self, square_bgr):
        return (square_bgr.max(axis=2) < 60).astype(np.float32)


def test_frame_to_measurement_extends_the_tips_it_finds():
    img, _, end = tool_frame()
    with_rule = FrameToMeasurement(DarkSegmenter(), None).pair(img, None)
    without = FrameToMeasurement(DarkSegmenter(), None, extend_jaws=False).pair(img, None)
    (inst,), (plain,) = with_rule.instruments, without.instruments
    assert math.dist(inst.tips[0], end) < 4.0
    assert math.dist(plain.tips[0], (150, 120)) < 4.0
