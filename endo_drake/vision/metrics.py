"""The paper's tip detection protocol and a distance-based variant (the paper, "Validation of
instrument localization pipeline").

Paper: a 200 x 200 px box around each predicted and true tip at 1080p (the side scales with the
image height), Hungarian matching, IoU >= 0.5 is a true positive; precision, recall and the
fraction of frames with at least one correct tip. Variant: a match is correct when the tips are
within a distance (default 2.5 % of the image width).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["DetectionCounts", "box_iou", "box_side", "count_tips", "evaluate_frames",
           "match_frame", "merge_close_tips"]

Point = tuple[float, float]


def box_side(image_height: int) -> float:
    """The paper's box side, 200 px at 1080p, in pixels of an image `image_height` high."""
    return 200.0 * image_height / 1080.0


def box_iou(a: Point, b: Point, side: float) -> float:
    """IoU of two axis-aligned squares of `side` centred at a and b."""
    ox = max(0.0, side - abs(a[0] - b[0]))
    oy = max(0.0, side - abs(a[1] - b[1]))
    inter = ox * oy
    return inter / (2.0 * side * side - inter)


@dataclasses.dataclass
class DetectionCounts:
    """Counts over frames; precision, recall and the frame fractions derive from them."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    frames_with_tools: int = 0
    frames_with_a_correct_tip: int = 0
    two_tool_frames: int = 0
    two_tool_frames_sides_right: int = 0
    two_tool_frames_all_right: int = 0  # sides right and every true tip found

    @property
    def precision(self) -> float:
        """TP / (TP + FP); 1.0 with no predictions."""
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def recall(self) -> float:
        """TP / (TP + FN); 1.0 with no true tips."""
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def frames_correct(self) -> float:
        """Fraction of frames with tools where at least one tip is correct."""
        return (self.frames_with_a_correct_tip / self.frames_with_tools
                if self.frames_with_tools else 1.0)

    @property
    def side_accuracy(self) -> float:
        """Fraction of two-tool frames where both instruments got the right side."""
        return (self.two_tool_frames_sides_right / self.two_tool_frames
                if self.two_tool_frames else 1.0)

    @property
    def two_tool_all_right(self) -> float:
        """Fraction of two-tool frames with the sides right and every true tip found."""
        return (self.two_tool_frames_all_right / self.two_tool_frames
                if self.two_tool_frames else 1.0)

    def summary(self) -> dict[str, float]:
        """The figures as a dict."""
        return {"precision": self.precision, "recall": self.recall,
                "frames_with_a_correct_tip": self.frames_correct,
                "side_accuracy": self.side_accuracy,
                "two_tool_all_right": self.two_tool_all_right, "tp": self.tp, "fp": self.fp,
                "fn": self.fn, "frames_with_tools": self.frames_with_tools,
                "two_tool_frames": self.two_tool_frames}


def match_frame(pred: Sequence[Point], truth: Sequence[Point], image_shape: tuple[int, int],
                mode: str = "iou", distance_fraction: float = 0.025
                ) -> list[tuple[int, int]]:
    """Hungarian matching of predicted to true tips; returns the correct (pred, truth) pairs.

    mode "iou": the paper's boxes with IoU >= 0.5; "distance": within distance_fraction of the
    image width.
    """
    if not pred or not truth:
        return []
    h, w = image_shape
    P, T = np.asarray(pred, float), np.asarray(truth, float)
    if mode == "iou":
        side = box_side(h)
        score = np.array([[box_iou(p, t, side) for t in T] for p in P])
        ok = score >= 0.5
    elif mode == "distance":
        score = -np.linalg.norm(P[:, None, :] - T[None, :, :], axis=2)
        ok = -score <= distance_fraction * w
    else:
        raise ValueError(f"mode must be 'iou' or 'distance', got {mode!r}")
    rows, cols = linear_sum_assignment(-score)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if ok[r, c]]


def count_tips(counts: DetectionCounts, pred: Sequence[Point], truth: Sequence[Point],
               image_shape: tuple[int, int], mode: str = "iou",
               distance_fraction: float = 0.025) -> list[tuple[int, int]]:
    """Add one frame's tips to counts (TP, FP, FN, frames with tools / with a correct tip);
    returns the matched pairs."""
    pairs = match_frame(pred, truth, image_shape, mode, distance_fraction)
    counts.tp += len(pairs)
    counts.fp += len(pred) - len(pairs)
    counts.fn += len(truth) - len(pairs)
    if truth:
        counts.frames_with_tools += 1
        counts.frames_with_a_correct_tip += int(bool(pairs))
    return pairs


def evaluate_frames(frames: Iterable[tuple[list, list, tuple[int, int]]], mode: str = "iou",
                    distance_fraction: float = 0.025) -> DetectionCounts:
    """Count over frames of (predicted instruments, true tools, image shape).

    Instruments and tools are objects with `.side` and `.tips` (localize()'s Instrument,
    synthetic.SyntheticTool or anything alike). Side accuracy: in frames with two true tools,
    two instruments must be predicted, and pairing them with the true tools by their closest
    tips must pair equal sides (whether the tips are within the tolerance is what precision and
    recall measure).
    """
    counts = DetectionCounts()
    for pred, truth, shape in frames:
        p_tips = [tuple(t) for inst in pred for t in inst.tips]
        t_tips = [tuple(t) for tool in truth for t in tool.tips]
        pairs = count_tips(counts, p_tips, t_tips, shape, mode, distance_fraction)
        if len(truth) == 2:
            counts.two_tool_frames += 1
            sides = _sides_right(pred, truth)
            counts.two_tool_frames_sides_right += int(sides)
            counts.two_tool_frames_all_right += int(sides and len(pairs) == len(t_tips))
    return counts


def _sides_right(pred, truth) -> bool:
    """Two instruments predicted, and pairing them with the true tools by their closest tips
    (Hungarian) pairs equal sides: the left/right identification, apart from tip accuracy."""
    if len(pred) != 2 or {p.side for p in pred} != {"left", "right"}:
        return False
    cost = np.array([[min(np.hypot(a[0] - b[0], a[1] - b[1]) for a in p.tips for b in t.tips)
                      if p.tips and t.tips else 1e9 for t in truth] for p in pred])
    rows, cols = linear_sum_assignment(cost)
    return all(pred[r].side == truth[c].side for r, c in zip(rows, cols, strict=True))


def merge_close_tips(tips, radius: float) -> list[tuple[float, float]]:
    """The tips of one instrument with those closer than `radius` to each other merged into
    their mean (closed jaws are one tip), in order."""
    out: list[list[tuple[float, float]]] = []
    for t in tips:
        t = (float(t[0]), float(t[1]))
        for group in out:
            cx, cy = np.mean(group, axis=0)
            if np.hypot(t[0] - cx, t[1] - cy) < radius:
                group.append(t)
                break
        else:
            out.append([t])
    return [tuple(float(v) for v in np.mean(g, axis=0)) for g in out]
