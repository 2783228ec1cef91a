"""Segmenter stage: the released frame -> tool mask (torch U-Net, the shipped weights).

With a `FrameToMeasurement` (the default loop: the shipped segmenter) the mask stays at the
localization size (`ToolMask.square`); with a plain `segment(bgr) -> mask` callable it has the
frame's size (`ToolMask.mask`).

A frame that cannot be segmented (wrong size, all black, a segmenter exception) gives a mask of
None with the reason in `status`; the loop goes on without a measurement and counts it.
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

__all__ = ["ToolMask", "ToolSegmenter", "check_frame"]


@dataclasses.dataclass(frozen=True)
class ToolMask:
    """The tool mask of one frame, and why there is none: `mask` (bool, the frame's size) or
    `square` (the content square's probability at the localization size), or neither."""

    frame: StereoFrame | None
    mask: np.ndarray | None
    status: str
    square: SquareMask | None = None


def check_frame(frame: StereoFrame, height: int, width: int) -> str:
    """"ok" or what is wrong with the frame ("bad frame: ...")."""
    for name, image in (("left", frame.left), ("right", frame.right)):
        if image is None:
            continue
        if image.ndim != 3 or image.shape[:2] != (height, width):
            return f"bad frame: {name} image is {image.shape}, expected ({height}, {width}, 3)"
        if image.max() < 8:
            return f"bad frame: {name} image is all black"
    return "ok"


class ToolSegmenter(LeafSystem):
    """frame (StereoFrame or None) -> mask (ToolMask). The model is either `segment(bgr) ->
    bool mask` (e.g. `Segmenter.load().predict`) or a `FrameToMeasurement` (its
    `segment_left`); each frame is segmented once (by its index)."""

    def __init__(self, segment: Callable[[np.ndarray], np.ndarray] | FrameToMeasurement,
                 height: int, width: int) -> None:
        super().__init__()
        self.segment, self.height, self.width = segment, height, width
        self.counts = {"segmented": 0, "bad frame": 0, "segmenter failed": 0}
        self._memo: tuple[int, ToolMask] | None = None
        #: a FramePrefetcher whose work gives (ToolMask, ...) of a frame: frames segmented
        #: from their capture on, in its worker
        self.prefetch = None
        self._frame = self.DeclareAbstractInputPort("frame", AbstractValue.Make(None))
        self.DeclareAbstractOutputPort("mask", lambda: AbstractValue.Make(
            ToolMask(None, None, "no frame")), self._calc)

    def _calc(self, context, output) -> None:
        frame = self._frame.Eval(context)
        output.set_value(self.mask(frame))

    def mask(self, frame: StereoFrame | None) -> ToolMask:
        """The ToolMask of a frame (memoized on the frame's index and capture time)."""
        if frame is None:
            return ToolMask(None, None, "no frame")
        key = (frame.index, frame.time)
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        result = self.prefetch.get(frame)[0] if self.prefetch is not None else \
            self.compute(frame)
        self._memo = (key, result)
        return result

    def compute(self, frame: StereoFrame) -> ToolMask:
        """The ToolMask of a frame, computed (counted in `counts`; never raises)."""
        status = check_frame(frame, self.height, self.width)
        mask = square = None
        if status == "ok":
            try:
                if isinstance(self.segment, FrameToMeasurement):
                    square = self.segment.segment_left(frame.left)
                else:
                    mask = np.asarray(self.segment(frame.left), bool)
                    if mask.shape != frame.left.shape[:2]:
                        raise ValueError(f"mask {mask.shape} for a frame "
                                         f"{frame.left.shape[:2]}")
                self.counts["segmented"] += 1
            except Exception as e:  # a model failure must not stop the loop
                status = f"segmenter failed: {type(e).__name__}: {e}"
                log.warning("frame %d: %s", frame.index, status)
                self.counts["segmenter failed"] += 1
        else:
            log.warning("frame %d: %s", frame.index, status)
            self.counts["bad frame"] += 1
        return ToolMask(frame, mask, status, square)
