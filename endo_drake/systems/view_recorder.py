"""Keeps what the endoscope showed: each captured frame's left image, scaled down and JPEG
coded, with the segmenter's tool mask of it (vision loops; `endo-drake simulate` draws the
run's overlay video from it, endo_drake.loop_view).

Like the LoopRecorder, it keeps its record in the Context (an immutable chain in abstract
state): `views(context)`.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from endo_drake.loop_view import View
from endo_drake.report import LogChain
from endo_drake.systems.segmenter import ToolMask

__all__ = ["ViewRecorder"]


class ViewRecorder(LeafSystem):
    """Input: mask (the segmenter's ToolMask, its frame included). Every `period` s it keeps
    a frame it has not kept yet (`views(context)`, in capture order): the left image scaled
    to `width` px and JPEG coded at `quality`, and the tool mask (the content square's
    probability at the localization size with its crop, or the frame's bool mask)."""

    def __init__(self, period: float, width: int = 480, quality: int = 85) -> None:
        super().__init__()
        if not (width >= 16 and 1 <= quality <= 100 and period > 0.0):
            raise ValueError(f"ViewRecorder: need width >= 16 px, quality in 1..100 and "
                             f"period > 0, got {width}, {quality}, {period}")
        self.width, self.quality = int(width), int(quality)
        self._mask = self.DeclareAbstractInputPort("mask", AbstractValue.Make(
            ToolMask(None, None, "no frame yet")))
        # (the frame index last kept, the views)
        self._kept = self.DeclareAbstractState(AbstractValue.Make((-1, LogChain())))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._keep)

    def views(self, root_context) -> list[View]:
        """The views kept in a (root) context, in capture order."""
        return self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._kept).get_value()[1].items()

    def _keep(self, context, state) -> None:
        last, views = context.get_abstract_state(self._kept).get_value()
        tool: ToolMask = self._mask.Eval(context)
        frame = tool.frame
        if frame is None or frame.index == last or frame.left is None:
            return
        h, w = frame.left.shape[:2]
        scale = min(1.0, self.width / w)
        small = cv2.resize(frame.left, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA) if scale < 1.0 else frame.left
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(small[..., :3]),
                                [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            state.get_mutable_abstract_state(self._kept).set_value((frame.index, views))
            return
        probability = crop = None
        if tool.square is not None:
            probability = np.round(255.0 * np.clip(tool.square.probability, 0.0, 1.0)
                                   ).astype(np.uint8)
            crop = tool.square.crop
        elif tool.mask is not None:
            probability = tool.mask.astype(np.uint8) * 255
        view = View(frame.index, float(frame.time), jpeg.tobytes(), (h, w), probability, crop,
                    tool.status)
        state.get_mutable_abstract_state(self._kept).set_value((frame.index,
                                                                views.appended(view)))
