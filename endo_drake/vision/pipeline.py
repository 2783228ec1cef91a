"""One frame through the vision pipeline: content area -> crop to the localization size ->
tips from the mask -> tips at full resolution -> stereo disparity -> 3D (the paper, Fig. 3).

The segmenter is a later stage: until then the tool mask comes with the frame.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from endo_drake.vision.content import ContentArea, visible_area
from endo_drake.vision.overlay import draw_localization
from endo_drake.vision.preprocess import CropTransform, content_crop
from endo_drake.vision.stereo import Disparity, match_disparity, triangulate
from endo_drake.vision.tooltips import Instrument, Localization, localize_detailed

__all__ = ["FrameResult", "TipMeasurement", "localize_frame"]


@dataclasses.dataclass(frozen=True)
class TipMeasurement:
    """A tip at full resolution, with its disparity and 3D position when stereo was given."""

    side: str
    xy: tuple[float, float]
    disparity: Disparity | None = None
    position_m: tuple[float, float, float] | None = None


@dataclasses.dataclass
class FrameResult:
    """Everything one frame gave."""

    instruments: list[Instrument]  # at full resolution
    tips: list[TipMeasurement]
    content: ContentArea
    crop: CropTransform | None
    localization: Localization  # in the localization image's pixels

    def overlay(self, image: np.ndarray,
                truth: list[tuple[float, float]] | None = None) -> np.ndarray:
        """The localization picture (overlay.draw_localization) on the frame as the localizer
        saw it (the content square at the localization size), with true tips given at full
        resolution drawn as crosses."""
        if self.crop is None:
            return draw_localization(self.localization, image, truth)
        small, _ = content_crop(image, self.content, self.crop.out_size)
        marks = None if truth is None else [self.crop.to_crop(t) for t in truth]
        return draw_localization(self.localization, small, marks)

    def to_json(self) -> dict:
        """The frame's instruments and tips as plain JSON values."""
        def tip(t: TipMeasurement) -> dict:
            d = {"xy": [round(t.xy[0], 2), round(t.xy[1], 2)]}
            if t.disparity is not None:
                d["disparity_px"] = None if not t.disparity.ok else round(t.disparity.value, 3)
                d["stereo"] = t.disparity.reason
            if t.position_m is not None:
                d["position_m"] = [round(v, 6) for v in t.position_m]
            return d
        return {"instruments": [
            {"side": i.side, "entry": [round(i.entry[0], 2), round(i.entry[1], 2)],
             "tips": [tip(t) for t in self.tips if t.side == i.side and t.xy in i.tips]}
            for i in self.instruments]}


def localize_frame(image: np.ndarray, mask: np.ndarray, size: int | None = 256,
                   right: np.ndarray | None = None, intrinsics: tuple | None = None,
                   max_instruments: int = 2, max_tips: int = 2, window: int = 64,
                   content: ContentArea | None = None) -> FrameResult:
    """Tips of one (left, rectified) frame from its tool mask.

    Args:
        image: the frame (BGR or gray); its content area is found in it.
        mask: tool mask, any resolution (resized to the frame, nearest).
        size: side of the localization image (the content square resized), None: the frame.
        right: the rectified right view, for disparities (NCC on the tool's pixels of the
            window, vision.stereo.match_disparity with the mask).
        intrinsics: (fx, fy, cx, cy, baseline_m) of the rectified pair, for 3D positions.
        content: the content area when it is known (a calibrated endoscope); None: found in
            the frame.
    """
    h, w = image.shape[:2]
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m.max(axis=2)
    if m.shape != (h, w):
        m = cv2.resize((m > 0).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    m = (m > 0).astype(np.uint8)
    if content is None:
        content = visible_area(image)
    if size:
        small_mask, crop = content_crop(m * 255, content, size, cv2.INTER_AREA)
        small_content, _ = content_crop(content.mask.astype(np.uint8) * 255, content, size,
                                        cv2.INTER_AREA)
        loc = localize_detailed(small_mask > 127, small_content > 127, max_instruments,
                                max_tips)
        to_full = crop.to_full
    else:
        crop = None
        loc = localize_detailed(m, content.mask, max_instruments, max_tips)

        def to_full(xy):
            return (float(xy[0]), float(xy[1]))
    instruments = [Instrument(i.side, to_full(i.entry), [to_full(t) for t in i.tips],
                              i.chain_length / (crop.scale if crop else 1.0))
                   for i in loc.instruments]
    tips = []
    for inst in instruments:
        for xy in inst.tips:
            if right is None:
                tips.append(TipMeasurement(inst.side, xy))
                continue
            d = match_disparity(image, right, xy, window=window, mask=m > 0)
            pos = None
            if intrinsics is not None and d.ok:
                p = triangulate(xy, d.value, *intrinsics)
                pos = (float(p[0]), float(p[1]), float(p[2]))
            tips.append(TipMeasurement(inst.side, xy, d, pos))
    return FrameResult(instruments, tips, content, crop, loc)
