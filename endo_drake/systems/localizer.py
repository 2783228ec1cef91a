"""Tooltip localizer stage: tool mask -> instrument tips (skeleton graph) -> disparity on the
full-resolution stereo pair -> `TipMeasurements` (the paper, Fig. 3)."""

from __future__ import annotations

import logging

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from endo_drake.measurement import TipMeasurements
from endo_drake.systems.segmenter import ToolMask
from endo_drake.vision.content import ContentArea
from endo_drake.vision.frame_to_measurement import (
    FrameToMeasurement,
    RectifiedPair,
    tip_measurements,
)
from endo_drake.vision.pipeline import localize_frame

log = logging.getLogger(__name__)

__all__ = ["OVER_BUDGET_STATUS", "TooltipLocalizer", "dropped_frame", "measure"]

#: the status of a frame whose vision overran its wall-clock budget (systems.prefetch)
OVER_BUDGET_STATUS = "vision over budget"


def dropped_frame(frame, waited_s: float) -> tuple[ToolMask, TipMeasurements]:
    """What the segmenter and the localizer give for a frame dropped because its vision took
    longer than its budget (`waited_s` since capture): no mask, no tips, and why."""
    status = f"{OVER_BUDGET_STATUS}: {waited_s:.2f} s since capture"
    log.warning("frame %d: %s", frame.index, status)
    return (ToolMask(frame, None, status),
            TipMeasurements(frame.time, frame.index, (), status, frame.left.shape[:2]))


def measure(tool_mask: ToolMask, size: int | None = 256, window: int = 64,
            content: ContentArea | None = None, pipeline: FrameToMeasurement | None = None
            ) -> TipMeasurements:
    """The TipMeasurements of a segmented frame (one ToolTip per instrument side, at the mean
    of its jaw tips, with the mean of their disparities). A mask at the localization size
    (`ToolMask.square`) goes through `pipeline`. Never raises: a localizer failure is the
    status."""
    frame = tool_mask.frame
    if frame is None:
        return TipMeasurements(status=tool_mask.status)
    shape = frame.left.shape[:2]
    if tool_mask.mask is None and (tool_mask.square is None or pipeline is None):
        return TipMeasurements(frame.time, frame.index, (), tool_mask.status, shape)
    try:
        if tool_mask.square is not None and pipeline is not None:
            result = pipeline.localize(RectifiedPair(frame.left, frame.right),
                                       tool_mask.square)
        else:
            result = localize_frame(frame.left, tool_mask.mask, size, right=frame.right,
                                    window=window, content=content)
    except Exception as e:  # never stop the loop on one frame
        status = f"localizer failed: {type(e).__name__}: {e}"
        log.warning("frame %d: %s", frame.index, status)
        return TipMeasurements(frame.time, frame.index, (), status, shape)
    return tip_measurements(result, frame.time, frame.index, shape)


class TooltipLocalizer(LeafSystem):
    """mask (ToolMask) -> tip_measurements (TipMeasurements), a function of the mask alone
    (computed when it changes: the output's only prerequisite is its input).

    Args:
        size: side of the localization image (the content square resized), px.
        window: NCC window for the disparity, px of the frame (64 at 1080p in the paper).
        content: the endoscope's content area in the frames (None: found in each frame).
        pipeline: localizes masks at the localization size (`ToolMask.square`).
        prefetch: a systems.prefetch.FramePrefetcher whose work gives (..., TipMeasurements)
            of a frame (its vision started at capture, in a worker).
    """

    def __init__(self, size: int = 256, window: int = 64, content: ContentArea | None = None,
                 pipeline: FrameToMeasurement | None = None, prefetch=None) -> None:
        super().__init__()
        self.size, self.window, self.content = size, window, content
        self.pipeline, self.prefetch = pipeline, prefetch
        self._mask = self.DeclareAbstractInputPort("mask", AbstractValue.Make(
            ToolMask(None, None, "no frame")))
        self.DeclareAbstractOutputPort(
            "tip_measurements", lambda: AbstractValue.Make(TipMeasurements()), self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._mask.get_index())})

    def compute(self, tool_mask: ToolMask) -> TipMeasurements:
        """The TipMeasurements of a segmented frame (`measure` with this stage's settings)."""
        return measure(tool_mask, self.size, self.window, self.content, self.pipeline)

    def _calc(self, context, output) -> None:
        tool_mask = self._mask.Eval(context)
        if self.prefetch is not None and tool_mask.frame is not None:
            output.set_value(self.prefetch.get(tool_mask.frame)[1])
        else:
            output.set_value(self.compute(tool_mask))
