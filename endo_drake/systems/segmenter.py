"""Segmenter stage: the released frame -> tool mask (torch U-Net, the shipped weights).

With a `FrameToMeasurement` (the default loop: the shipped segmenter) the mask stays at the
localization size (`ToolMask.square`); with a plain `segment(bgr) -> mask` callable it has the
frame's size (`ToolMask.mask`).

A frame that cannot be segmented (wrong size, all black, a segmenter exception) gives a mask of
None with the reason in `status`; the loop goes on without a measurement (systems.diagnostics
counts it).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from endo_drake.systems.camera_source import StereoFrame
from endo_drake.vision.frame_to_measurement import FrameToMeasurement, SquareMask

log = logging.getLogger(__name__)

__all__ = ["ToolMask", "ToolSegmenter", "check_frame", "segment_frame"]


@dataclasses.dataclass(frozen=True)
class ToolMask:
    """The tool mask of one frame, and why there is none: `mask` (bool, the frame's size) or
    `square` (the content square's probability at the localization size), or neither."""

    frame: StereoFrame | None
    mask: np.ndarray | None
    status: str
    square: SquareMask | None = None


def check_frame(frame: StereoFrame, height: int, width: int) -> str:
    """"ok" or what is wrong with the frame ("bad frame: ...", or a frozen repeat's
    "frozen frame: ...", camera_source.frozen_reason)."""
    if frame.frozen:
        return frame.frozen
    for name, image in (("left", frame.left), ("right", frame.right)):
        if image is None:
            continue
        if image.ndim != 3 or image.shape[:2] != (height, width):
            return f"bad frame: {name} image is {image.shape}, expected ({height}, {width}, 3)"
        if image.max() < 8:
            return f"bad frame: {name} image is all black"
    return "ok"


def segment_frame(segment: Callable[[np.ndarray], np.ndarray] | FrameToMeasurement,
                  frame: StereoFrame, height: int, width: int,
                  true_masks: bool = False) -> ToolMask:
    """The ToolMask of a frame (never raises: a bad frame or a segmenter failure is the
    status; systems.diagnostics counts them). A frame that carries the simulator's tool mask
    (a loop with true masks) is segmented by it, not by the model; with `true_masks` a
    frame without one has no mask ("no true mask"), never the model's."""
    status = check_frame(frame, height, width)
    if status == "ok" and true_masks and frame.true_mask is None:
        status = "no true mask: the loop's left_true_mask input gave none"
    mask = square = None
    if status == "ok":
        try:
            if frame.true_mask is not None:  # a loop with true masks: the simulator's
                if isinstance(segment, FrameToMeasurement):
                    square = segment.square_of_mask(frame.left, frame.true_mask)
                else:
                    mask = frame.true_mask
            elif isinstance(segment, FrameToMeasurement):
                square = segment.segment_left(frame.left)
            else:
                mask = np.asarray(segment(frame.left), bool)
                if mask.shape != frame.left.shape[:2]:
                    raise ValueError(f"mask {mask.shape} for a frame {frame.left.shape[:2]}")
        except Exception as e:  # a model failure must not stop the loop
            status = f"segmenter failed: {type(e).__name__}: {e}"
            log.warning("frame %d: %s", frame.index, status)
    else:
        log.warning("frame %d: %s", frame.index, status)
    return ToolMask(frame, mask, status, square)


class ToolSegmenter(LeafSystem):
    """frame (StereoFrame or None) -> mask (ToolMask). The model is either `segment(bgr) ->
    bool mask` (e.g. `Segmenter.load().predict`) or a `FrameToMeasurement` (its
    `segment_left`). The mask is a function of the frame alone, computed when the frame
    changes (the output's only prerequisite is its input: the controller holds each
    released frame in a ZeroOrderHold). With `true_masks` the frames' own true masks are the
    masks (a loop with true masks). With `prefetch` (a systems.prefetch.FramePrefetcher
    whose work gives (ToolMask, ...) of a frame) the frame was segmented from its capture on,
    in a worker."""

    def __init__(self, segment: Callable[[np.ndarray], np.ndarray] | FrameToMeasurement,
                 height: int, width: int, prefetch=None, true_masks: bool = False) -> None:
        super().__init__()
        self.segment, self.height, self.width = segment, height, width
        self.true_masks = true_masks  # the frames' true masks only (segment_frame)
        self.prefetch = prefetch
        self._frame = self.DeclareAbstractInputPort("frame", AbstractValue.Make(None))
        self.DeclareAbstractOutputPort(
            "mask", lambda: AbstractValue.Make(ToolMask(None, None, "no frame")), self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._frame.get_index())})

    def _calc(self, context, output) -> None:
        output.set_value(self.mask(self._frame.Eval(context)))

    def mask(self, frame: StereoFrame | None) -> ToolMask:
        """The ToolMask of a frame (the prefetcher's, when there is one)."""
        if frame is None:
            return ToolMask(None, None, "no frame")
        if self.prefetch is not None:
            return self.prefetch.get(frame)[0]
        return self.compute(frame)

    def compute(self, frame: StereoFrame) -> ToolMask:
        """The ToolMask of a frame, computed here (segment_frame)."""
        return segment_frame(self.segment, frame, self.height, self.width, self.true_masks)
