"""The paper's detection protocol and the distance variant."""

import dataclasses

import numpy as np
import pytest

from endo_drake.vision.metrics import box_iou, box_side, evaluate_frames, match_frame


@dataclasses.dataclass
class T:
    side: str
    tips: list


def test_box_side_scales_with_the_image_height():
    assert box_side(1080) == 200.0 and box_side(540) == 100.0


def test_box_iou():
    assert box_iou((0, 0), (0, 0), 10) == 1.0
    assert box_iou((0, 0), (20, 0), 10) == 0.0
    assert np.isclose(box_iou((0, 0), (5, 0), 10), 50 / 150)
    # IoU >= 0.5 for a shift of up to a third of the side
    assert box_iou((0, 0), (200 / 3 - 1e-6, 0), 200) >= 0.5 > box_iou((0, 0), (68, 0), 200)


def test_hungarian_matching_and_modes():
    pred = [(100, 100), (500, 500), (900, 100)]
    truth = [(505, 495), (110, 95)]
    pairs = match_frame(pred, truth, (1080, 1920), "iou")
    assert sorted(pairs) == [(0, 1), (1, 0)]
    assert match_frame(pred, truth, (1080, 1920), "distance", 0.005) == [(1, 0)]
    assert match_frame([], truth, (1080, 1920)) == []
    with pytest.raises(ValueError, match="mode"):
        match_frame(pred, truth, (1080, 1920), "area")


def test_counts_precision_recall_frames_and_sides():
    shape = (256, 256)
    frames = [
        ([T("left", [(50, 50)]), T("right", [(200, 60)])],
         [T("left", [(52, 51)]), T("right", [(198, 62)])], shape),       # all right
        ([T("right", [(50, 50)]), T("left", [(200, 60)])],
         [T("left", [(52, 51)]), T("right", [(198, 62)])], shape),       # sides swapped
        ([T("left", [(20, 200)])], [T("left", [(120, 120)])], shape),    # wrong tip
        ([], [], shape),                                                 # no tool
        ([T("left", [(50, 50)])], [], shape),                            # false alarm
    ]
    c = evaluate_frames(frames, "distance")
    assert (c.tp, c.fp, c.fn) == (4, 2, 1)
    assert np.isclose(c.precision, 4 / 6) and np.isclose(c.recall, 4 / 5)
    assert c.frames_with_tools == 3 and np.isclose(c.frames_correct, 2 / 3)
    assert c.two_tool_frames == 2 and c.side_accuracy == 0.5 and c.two_tool_all_right == 0.5
    empty = evaluate_frames([])
    assert empty.precision == empty.recall == empty.frames_correct == 1.0
