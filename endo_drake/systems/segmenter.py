"""Segmenter stage: the released frame -> tool mask (torch U-Net, the shipped weights).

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

log = logging.getLogger(__name__)

__all__ = ["ToolMask", "ToolSegmenter", "check_frame"]


@dataclasses.dataclass(frozen=True)
class ToolMask:
    """The tool mask of one frame (bool, the frame's size) or None, and why."""

    frame: StereoFrame | None
    mask: np.ndarray | None
    status: str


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
    """frame (StereoFrame or None) -> mask (ToolMask). `segment(bgr) -> bool mask` is the
    model (e.g. `Segmenter.load().predict`); each frame is segmented once (by its index)."""

    def __init__(self, segment: Callable[[np.ndarray], np.ndarray], height: int,
                 width: int) -> None:
        super().__init__()
        self.segment, self.height, self.width = segment, height, width
        self.counts = {"segmented": 0, "bad frame": 0, "segmenter failed": 0}
        self._memo: tuple[int, ToolMask] | None = None
        self.DeclareAbstractInputPort("frame", AbstractValue.Make(None))
        self.DeclareAbstractOutputPort("mask", lambda: AbstractValue.Make(
            ToolMask(None, None, "no frame")), self._calc)

    def _calc(self, context, output) -> None:
        frame = self.get_input_port(0).Eval(context)
        output.set_value(self.mask(frame))

    def mask(self, frame: StereoFrame | None) -> ToolMask:
        """The ToolMask of a frame (memoized on the frame's index and capture time)."""
        if frame is None:
            return ToolMask(None, None, "no frame")
        key = (frame.index, frame.time)
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        status = check_frame(frame, self.height, self.width)
        mask = None
        if status == "ok":
            try:
                mask = np.asarray(self.segment(frame.left), bool)
                if mask.shape != frame.left.shape[:2]:
                    raise ValueError(f"mask {mask.shape} for a frame {frame.left.shape[:2]}")
                self.counts["segmented"] += 1
            except Exception as e:  # a model failure must not stop the loop
                status = f"segmenter failed: {type(e).__name__}: {e}"
                log.warning("frame %d: %s", frame.index, status)
                self.counts["segmenter failed"] += 1
        else:
            log.warning("frame %d: %s", frame.index, status)
            self.counts["bad frame"] += 1
        result = ToolMask(frame, mask, status)
        self._memo = (key, result)
        return result
