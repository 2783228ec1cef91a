"""One stereo frame -> the 3D measurement of each instrument's tips, the fast way (the paper,
Fig. 3).

The same steps as `pipeline.localize_frame` with a shipped `Segmenter`, but every image stays
at the localization size until stereo needs full resolution, and only there:

    the square the segmenter was trained on: around the frame's `segmentation_area`, found in
        the frame at about 480 px wide (as the training renders) -> that square at 256x256
        (one lookup from the raw frame, `InterleavedRectifier`, or one INTER_AREA resize of
        a rectified view)
    segmentation at 256x256 -> tool probability at 256x256, moved into the known content
        disc's square by one 256x256 warp (never resized to the frame)
    mask -> tips at 256x256 (tooltips.localize_detailed) -> tips mapped to full resolution
    stereo: for each tip, only the template window and its search strip are made at full
        resolution (rectified from the raw frame when interleaved), the tool mask there
        interpolated from the 256x256 probability; the search spans the disparities of the
        depth range, or the range the caller gives (the EKF's prediction)
    triangulation -> (x, y, z) in the left camera frame {c}, m

The content area (the endoscope's disc) is known: it comes from the calibration or the
simulated optics, and the localization works in its square. (Segmenting in that square
instead of the detected one costs precision: 0.52 instead of 0.56 over the frames of the
default closed loop, the crops being tighter in training.) Images are BGR uint8 (H, W, 3);
points are (x, y) px of the full-resolution rectified left view. Pure numpy/OpenCV/torch, no
Drake.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import cv2
import numpy as np

from endo_drake.measurement import TipMeasurements, tool_tip
from endo_drake.vision.content import (
    ContentArea,
    content_from_circle,
    segmentation_area,
    visible_area,
)
from endo_drake.vision.jaws import (
    WORK_HALF_WIDTH,
    extend_tip,
    half_width_near,
    mask_distance,
    window_around,
)
from endo_drake.vision.mask_completion import (
    DEFAULT_COMPLETION_PARAMS,
    CompletionParams,
    complete_mask,
)
from endo_drake.vision.pipeline import FrameResult, TipMeasurement
from endo_drake.vision.preprocess import CropTransform, InterleavedRectifier, content_crop
from endo_drake.vision.shaft_width import (
    DEFAULT_TOLERANCE,
    Optics,
    disparity_at_tip,
    disparity_disagrees,
    shaft_line,
    width_disparity,
    window_offset,
)
from endo_drake.vision.stereo import (
    MIN_MASKED_FRACTION,
    Disparity,
    match_disparity,
    triangulate,
    window_bounds,
)
from endo_drake.vision.tooltips import (
    DEFAULT_PARAMS,
    Instrument,
    LocalizerParams,
    localize_detailed,
)

#: the status of a frame whose mask the localizer refused as noise
NOISE_STATUS = "mask is noise"

__all__ = ["NOISE_STATUS", "FrameToMeasurement", "InterleavedViews", "RectifiedPair", "SquareMask",
           "StereoIntrinsics", "tip_measurements"]


@dataclasses.dataclass(frozen=True)
class StereoIntrinsics:
    """The rectified left camera (px) and the stereo baseline (m)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float

    def disparity_at(self, depth_m: float) -> float:
        """Disparity (px) of a point at depth_m (m) along the optical axis."""
        return self.fx * self.baseline / depth_m


@dataclasses.dataclass(frozen=True)
class SquareMask:
    """The segmentation of one frame at the localization size.

    Attributes:
        probability: tool probability (float32, out_size x out_size) of the content square,
            0 outside the content.
        crop: where the square lies in the full-resolution frame.
    """

    probability: np.ndarray
    crop: CropTransform

    @property
    def mask(self) -> np.ndarray:
        """Bool tool mask of the square."""
        return self.probability > 0.5

    def window(self, x0: int, y0: int, x1: int, y1: int, step: int = 1) -> np.ndarray:
        """Bool tool mask of the full-resolution pixels [y0:y1:step, x0:x1:step], each
        sampled at the centre of its step x step block (`_strided`) (bilinear in the
        probability, then > 0.5)."""
        off = (step - 1) / 2.0
        M = self.crop.affine_from(x0, y0)
        M[:, :2] *= step
        M[:, 2] += self.crop.scale * off
        size = (len(range(x0, x1, step)), len(range(y0, y1, step)))
        p = cv2.warpAffine(self.probability, M, size,
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT)
        return p > 0.5


def _strided(x0: int, y0: int, x1: int, y1: int, step: int) -> tuple[slice, slice]:
    """(rows, columns) slices of every step-th pixel of [y0:y1, x0:x1], the middle of each
    block (its pixel (u, v) lies at x0 + (step - 1) / 2 + u * step, rounded down)."""
    off = (step - 1) // 2
    return slice(y0 + off, y1, step), slice(x0 + off, x1, step)


class RectifiedPair:
    """Full-resolution windows of a rectified pair."""

    def __init__(self, left: np.ndarray, right: np.ndarray | None) -> None:
        self.views = (left, right)
        self.shape = left.shape[:2]
        self.has_right = right is not None

    def window(self, view: int, x0: int, y0: int, x1: int, y1: int, step: int = 1
               ) -> np.ndarray:
        if step == 1:
            return self.views[view][y0:y1, x0:x1]
        rows, cols = _strided(x0, y0, x1, y1, step)
        return self.views[view][rows, cols]


class InterleavedViews:
    """Full-resolution rectified windows of a raw row-interleaved frame."""

    def __init__(self, frame: np.ndarray, rectifier: InterleavedRectifier) -> None:
        self.frame, self.rectifier = frame, rectifier
        self.shape = (rectifier.full_size[1], rectifier.full_size[0])
        self.has_right = True

    def window(self, view: int, x0: int, y0: int, x1: int, y1: int, step: int = 1
               ) -> np.ndarray:
        if step == 1:
            return self.rectifier.window(self.frame, view, x0, y0, x1, y1)
        rows, cols = _strided(x0, y0, x1, y1, step)
        mx, my = self.rectifier._maps[view]
        return cv2.remap(self.rectifier.field(self.frame, view), mx[rows, cols],
                         my[rows, cols], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _full_circle(circle: tuple[float, float, float], scale: float
                 ) -> tuple[float, float, float]:
    """A circle (cx, cy, r) found in an image shrunk by `scale`, in full-resolution px."""
    cx, cy, r = circle
    return (cx + 0.5) * scale - 0.5, (cy + 0.5) * scale - 0.5, r * scale


class FrameToMeasurement:
    """Frames -> `FrameResult`s (instruments, tips with disparity and 3D position).

    Args:
        segmenter: a `segmentation.Segmenter` (its `probabilities_square`).
        content: the content area of the full-resolution rectified left view (None: found in
            the frames, at the segmentation area's cadence; an uncalibrated endoscope).
        intrinsics: the rectified camera, for the search range and 3D positions (None: no 3D,
            the whole row searched).
        rectifier: for raw interleaved frames (`interleaved`); None: only rectified pairs.
        size: side of the localization image, px (the segmenter's input size).
        window: NCC window side at full resolution, px.
        depth_range_m: (near, far) depths searched by stereo when no range is given.
        extend_jaws: look beyond each tip for jaws the segmenter lost (vision.jaws) in the
            full-resolution left view.
        stereo_consistency, stereo_shrink, stereo_min_score: stereo.match_disparity's
            consistency, shrink and min_score.
        localizer_params: the localizer's thresholds and opt-in rules (tooltips.LocalizerParams).
        shaft_diameter_m: the instruments' shaft diameter (m): a tip's disparity more than
            shaft_tolerance (a log ratio) from the one its shaft's apparent width implies is
            refused ("disagrees with the shaft's width", vision.shaft_width); None: no check.
        shaft_correction: correct each tip's disparity for the tool behind the tip in its
            NCC window, by the shaft width's line (shaft_width.disparity_at_tip), before the
            check; left as measured: a tip the lost-jaws rule moved, a window the tool fills
            too little of (stereo matched all of it) or with stereo_shrink, and everything
            without intrinsics (no optics, no line).
        complete_masks: grow each part of the segmenter's mask into the pixels beside it of
            its colour and not its surround's (vision.mask_completion), before the
            localization; given masks (`square_of_mask`) are left as they are.
        completion_params: mask_completion's thresholds.
    """

    #: Disparity.reason of a disparity the shaft's width refuses
    SHAFT_DISAGREES = "disagrees with the shaft's width"

    def __init__(self, segmenter, content: ContentArea | None,
                 intrinsics: StereoIntrinsics | None = None,
                 rectifier: InterleavedRectifier | None = None, size: int = 256,
                 window: int = 64, depth_range_m: tuple[float, float] = (0.01, 0.5),
                 max_instruments: int = 2, max_tips: int = 2, extend_jaws: bool = True,
                 stereo_consistency: float | None = None, stereo_shrink: bool = False,
                 localizer_params: LocalizerParams = DEFAULT_PARAMS,
                 stereo_min_score: float = 0.5, shaft_diameter_m: float | None = None,
                 shaft_tolerance: float = DEFAULT_TOLERANCE,
                 shaft_correction: bool = False, complete_masks: bool = False,
                 completion_params: CompletionParams = DEFAULT_COMPLETION_PARAMS) -> None:
        near, far = depth_range_m
        if not 0.0 < near < far:
            raise ValueError(f"depth_range_m must be 0 < near < far, got {depth_range_m}")
        self.segmenter, self.content, self.intrinsics = segmenter, content, intrinsics
        self.rectifier, self.size, self.window_px = rectifier, int(size), int(window)
        self.depth_range_m = (float(near), float(far))
        self.max_instruments, self.max_tips = max_instruments, max_tips
        self.extend_jaws = extend_jaws
        # stereo.match_disparity's consistency and shrink
        self.stereo_consistency, self.stereo_shrink = stereo_consistency, stereo_shrink
        if not -1.0 <= stereo_min_score <= 1.0:
            raise ValueError(f"stereo_min_score must be an NCC value in [-1, 1], got "
                             f"{stereo_min_score}")
        self.stereo_min_score = float(stereo_min_score)
        if shaft_diameter_m is not None and not shaft_diameter_m > 0.0:
            raise ValueError(f"shaft_diameter_m must be > 0 m (or None: no check), got "
                             f"{shaft_diameter_m}")
        if not shaft_tolerance > 0.0:
            raise ValueError(f"shaft_tolerance must be a log ratio > 0, got {shaft_tolerance}")
        self.shaft_diameter_m, self.shaft_tolerance = shaft_diameter_m, float(shaft_tolerance)
        self.shaft_correction = bool(shaft_correction)
        self.complete_masks, self.completion_params = bool(complete_masks), completion_params
        self.localizer_params = localizer_params
        self.find_content = content is None
        self._shape: tuple[int, int] | None = None
        if content is not None:
            self._set_content(content)
            self._shape = content.mask.shape
        self._detected: tuple[int, CropTransform | None, bool] = (0, None, False)

    def _set_content(self, content: ContentArea) -> None:
        self.content = content
        square, self.crop = content_crop(content.mask.astype(np.uint8) * 255, content,
                                         self.size, cv2.INTER_AREA)
        self.content_square = square > 127

    # -- stages ----------------------------------------------------------------------------

    #: width (px) at which the segmentation area is found, as in the training renders
    DETECTION_WIDTH = 480
    #: the segmentation area is found again every this many frames (the endoscope's disc
    #: stays put; 2.5 ms a search)
    DETECTION_EVERY = 9

    def segmentation_crop(self, small: np.ndarray, scale: float) -> tuple[CropTransform,
                                                                          bool]:
        """The segmenter's square in full-resolution px, from the frame shrunk by `scale`
        (`content.segmentation_area`), and whether it is a disc (else the whole frame)."""
        area = segmentation_area(small)
        if area.circle is None:
            h, w = self._shape
            return CropTransform.around((w - 1) / 2, (h - 1) / 2, max(w, h) / 2,
                                        self.size), False
        return CropTransform.around(*_full_circle(area.circle, scale), self.size), True

    def _segmentation_crop_of(self, image: np.ndarray) -> tuple[CropTransform, bool]:
        """segmentation_crop of a frame's left image (or left field), found every
        DETECTION_EVERY frames and reused in between."""
        count, crop, disc = self._detected
        if crop is None or count % self.DETECTION_EVERY == 0:
            small, scale = self._shrink(image)
            crop, disc = self.segmentation_crop(small, scale)
            if self.find_content:
                self._set_content(self._content_of(small, scale))
        self._detected = (count + 1, crop, disc)
        return crop, disc

    def _content_of(self, small: np.ndarray, scale: float) -> ContentArea:
        """visible_area of the shrunk frame, at full resolution."""
        h, w = self._shape
        area = visible_area(small)
        if area.circle is not None:
            return content_from_circle((h, w), *_full_circle(area.circle, scale))
        mask = cv2.resize(area.mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        return ContentArea(mask > 0, None, area.cut_by_frame)

    def _shrink(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """The frame's left view (or its interleaved field, half its rows) at about
        DETECTION_WIDTH px wide, and the scale it was shrunk by."""
        h, w = self._shape
        scale = max(1.0, w / self.DETECTION_WIDTH)
        size = (max(8, round(w / scale)), max(8, round(h / scale)))
        if image.shape[:2] == (size[1], size[0]):
            return image, scale
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale

    def left_square(self, left: np.ndarray) -> tuple[np.ndarray, CropTransform, bool]:
        """The segmenter's square of a rectified left view at the model's size, its crop and
        whether the segmentation area is a disc."""
        self._shape = left.shape[:2]
        crop, disc = self._segmentation_crop_of(left)
        return crop.of(left), crop, disc

    def segment_left(self, left: np.ndarray) -> SquareMask:
        """The tool probability of a rectified left view, in the content's square."""
        return self.segment(*self.left_square(left))

    def interleaved_square(self, frame: np.ndarray) -> tuple[np.ndarray, CropTransform, bool]:
        """left_square of a raw interleaved frame (the preprocessing): the segmentation area
        found in the left field shrunk, then its square looked up through the rectifier."""
        if self.rectifier is None:
            raise ValueError("interleaved frames need the FrameToMeasurement's rectifier")
        self._shape = (self.rectifier.full_size[1], self.rectifier.full_size[0])
        crop, disc = self._segmentation_crop_of(self.rectifier.field(frame, 0))
        return self.rectifier.content_square(frame, crop), crop, disc

    def segment(self, square_bgr: np.ndarray, crop: CropTransform | None = None,
                disc: bool = False) -> SquareMask:
        """The tool probability of a segmentation square (`crop`: where it lies; None: the
        content's square), in the content's square; at the localization's size whatever the
        segmenter's input size (a file trained at 320 px in a loop that localizes at 256)."""
        p = self.segmenter.probabilities_square(square_bgr).astype(np.float32)
        if p.shape != (self.size, self.size):
            p = cv2.resize(p, (self.size, self.size), interpolation=(
                cv2.INTER_AREA if p.shape[0] > self.size else cv2.INTER_LINEAR))
        square = self._in_content_square(p, crop, disc)
        return self.completed(square, square_bgr, crop) if self.complete_masks else square

    #: the probability given to the pixels mask completion adds (above the mask's 0.5)
    COMPLETED_PROBABILITY = 0.75

    def completed(self, square: SquareMask, square_bgr: np.ndarray,
                  crop: CropTransform | None = None) -> SquareMask:
        """`square` with its mask grown by mask_completion on the segmentation square's
        pixels (`square_bgr`, at `crop`; None: the content's square), moved into the
        content's square as the probability was."""
        img = np.ascontiguousarray(np.asarray(square_bgr)[..., :3])
        if img.shape[:2] != (self.size, self.size):
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        img = self._warp_to_content_square(img, crop)
        before = square.mask
        after = complete_mask(img, before, self.content_square, self.completion_params)
        p = np.where(after & ~before, np.float32(self.COMPLETED_PROBABILITY),
                     square.probability)
        return SquareMask(p.astype(np.float32), square.crop)

    def square_of_mask(self, left: np.ndarray, mask: np.ndarray,
                       crop: CropTransform | None = None, disc: bool = False) -> SquareMask:
        """A given tool mask of a rectified left view (bool, its size; e.g. the simulator's
        own) as the segmenter's output would be: the segmentation square's share of tool per
        pixel (area-averaged), in the content's square, so that the localization after it is
        the loop's. `crop`, `disc`: the view's segmentation square as `left_square` gave them
        (None: found here)."""
        mask = np.asarray(mask)
        if mask.shape != left.shape[:2]:
            raise ValueError(f"mask {mask.shape} for a left view {left.shape[:2]}")
        if crop is None:
            _, crop, disc = self.left_square(left)
        return self._in_content_square(crop.of(mask.astype(np.float32)), crop, disc)

    def _in_content_square(self, p: np.ndarray, crop: CropTransform | None,
                           disc: bool) -> SquareMask:
        """A tool probability of a segmentation square (at the model's size) in the
        content's square."""
        if disc:  # outside the segmentation area's disc: no tool (as Segmenter.probabilities)
            n = self.size
            p = p * content_from_circle((n, n), (n - 1) / 2, (n - 1) / 2, n / 2).mask
        p = self._warp_to_content_square(p, crop)
        return SquareMask(np.where(self.content_square, p, 0.0).astype(np.float32), self.crop)

    def _warp_to_content_square(self, image: np.ndarray, crop: CropTransform | None
                                ) -> np.ndarray:
        """An image of a segmentation square (at the localization's size; `crop`: where it
        lies, None: the content's square) resampled into the content's square (bilinear,
        zero outside)."""
        if crop is None or crop == self.crop:
            return image
        # content-square pixel -> segmentation-square pixel
        M = crop.affine_from(self.crop.x0, self.crop.y0, self.crop.scale)
        return cv2.warpAffine(image, M, (self.size, self.size),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT)

    def localize(self, views, square: SquareMask,
                 disparity_ranges: Mapping[str, tuple[float, float]] | None = None
                 ) -> FrameResult:
        """Tips from the square's mask, then stereo and 3D at full resolution."""
        loc = localize_detailed(square.mask, self.content_square, self.max_instruments,
                                self.max_tips, self.localizer_params)
        to_full, scale = self.crop.to_full, self.crop.scale
        instruments = []
        # a tip moved on to jaws the mask lost keeps where the mask ended: its disparity is
        # measured at both (the NCC window is masked to the tool, which there leaves out the
        # jaws; they lie at about the wrist's depth) and the clearer match is used
        anchors: dict[tuple[float, float], tuple[float, float]] = {}
        distance = mask_distance(loc.mask) if self.extend_jaws and loc.instruments else None
        # each tip's shaft width line (square px) and the disparity its width implies
        # (full-resolution px), by its tip
        lines: dict[tuple[float, float], tuple[float, float]] = {}
        entries: dict[tuple[float, float], tuple[float, float]] = {}
        expected: dict[tuple[float, float], float] = {}
        optics = self.square_optics() if (self.shaft_diameter_m is not None
                                          or self.shaft_correction) else None
        for i in loc.instruments:
            tips = [to_full(t) for t in i.tips]
            if optics is not None:
                for t, xy in zip(i.tips, tips, strict=True):
                    line = shaft_line(square.mask, t, i.entry, optics=optics,
                                      content=self.content_square)
                    if line is None:
                        continue
                    lines[xy], entries[xy] = line, to_full(i.entry)
                    if self.shaft_diameter_m is not None:
                        expected[xy] = width_disparity(line[0] / scale,
                                                       self.intrinsics.baseline,
                                                       self.shaft_diameter_m)
            if self.extend_jaws:
                moved = [self.lost_jaws(views, square, loc.mask, i.entry, t, xy, distance)
                         for t, xy in zip(i.tips, tips, strict=True)]
                anchors.update(zip(moved, tips, strict=True))
                tips = moved
            instruments.append(Instrument(i.side, to_full(i.entry), tips,
                                          i.chain_length / scale))
        tips = []
        for inst in instruments:
            d_range = (disparity_ranges or {}).get(inst.side)
            for xy in inst.tips:
                if not views.has_right:
                    tips.append(TipMeasurement(inst.side, xy))
                    continue
                d = self.disparity(views, square, xy, d_range)
                anchor = anchors.get(xy, xy)
                if anchor != xy:
                    d_anchor = self.disparity(views, square, anchor, d_range)
                    if d_anchor.ok and not (d.ok and d.score >= d_anchor.score):
                        d = d_anchor
                if self.shaft_correction and d.ok and anchor == xy and xy in lines:
                    d = self.corrected_at_tip(views, square, xy, d, lines[xy], entries[xy])
                d_width = expected.get(anchor)
                if d.ok and d_width is not None and disparity_disagrees(
                        d.value, d_width, self.shaft_tolerance):
                    d = Disparity(math.nan, d.score, self.SHAFT_DISAGREES)
                pos = None
                if self.intrinsics is not None and d.ok:
                    k = self.intrinsics
                    p = triangulate(xy, d.value, k.fx, k.fy, k.cx, k.cy, k.baseline)
                    pos = (float(p[0]), float(p[1]), float(p[2]))
                tips.append(TipMeasurement(inst.side, xy, d, pos))
        return FrameResult(instruments, tips, self.content, self.crop, loc)

    def corrected_at_tip(self, views, square: SquareMask, xy: tuple[float, float],
                         d: Disparity, line: tuple[float, float], entry: tuple[float, float]
                         ) -> Disparity:
        """A tip's disparity (tip `xy` and its instrument's `entry`, full-resolution px)
        corrected for where in its NCC window it was measured (shaft_width.window_offset on
        the template's window, stereo's window_px square about the rounded tip cut by the
        image; shaft_width.disparity_at_tip with its line)."""
        towards = np.subtract(entry, xy)
        length = float(np.hypot(*towards))
        if self.stereo_shrink or not length > 0.0:  # shrink: stereo may match a smaller one
            return d
        h, w = views.shape
        x0, x1, y0, y1 = window_bounds(int(round(xy[0])), int(round(xy[1])), self.window_px,
                                       w, h)
        if x1 <= x0 or y1 <= y0:
            return d
        offset = window_offset(views.window(0, x0, y0, x1, y1), square.window(x0, y0, x1, y1),
                               (xy[0] - x0, xy[1] - y0), tuple(towards / length),
                               MIN_MASKED_FRACTION)
        if offset is None:
            return d
        value = disparity_at_tip(d.value, line, offset * self.crop.scale, self.shaft_tolerance)
        return dataclasses.replace(d, value=value)

    def square_optics(self) -> Optics | None:
        """The rectified camera in px of the current localization square (for the shaft
        width's off-axis stretch; square pixels: the mean of fx and fy), None without
        intrinsics. The square is the last frame's (or the given content's)."""
        k = self.intrinsics
        if k is None:
            return None
        return Optics(*self.crop.to_crop((k.cx, k.cy)), 0.5 * (k.fx + k.fy) * self.crop.scale)

    def lost_jaws(self, views, square: SquareMask, mask: np.ndarray,
                  entry: tuple[float, float], tip: tuple[float, float],
                  xy: tuple[float, float], distance: np.ndarray | None = None
                  ) -> tuple[float, float]:
        """A tip (`tip` in the square's pixels, `xy` at full resolution) moved to the end of
        the jaws beyond it that the segmenter lost (jaws.extend_tip on the left view, at
        every step-th full-resolution pixel), or left where it is. `distance`: the mask's
        distance to its outside (jaws.mask_distance), made once a frame."""
        hw = half_width_near(mask, tip, entry, distance)
        if hw is None:
            return xy
        hw /= self.crop.scale
        h, w = views.shape
        axis = (tip[0] - entry[0], tip[1] - entry[1])
        x0, y0, x1, y1 = window_around(xy, hw, (h, w), axis)
        # every step-th pixel: the test needs WORK_HALF_WIDTH px across the half-width
        step = max(1, int(math.ceil(hw / WORK_HALF_WIDTH)))
        if (x1 - x0) < 8 * step or (y1 - y0) < 8 * step:
            return xy
        off = (step - 1) // 2
        new = extend_tip(views.window(0, x0, y0, x1, y1, step),
                         square.window(x0, y0, x1, y1, step),
                         ((xy[0] - x0 - off) / step, (xy[1] - y0 - off) / step), axis,
                         hw / step)
        return xy if new is None else (x0 + off + new[0] * step, y0 + off + new[1] * step)

    def disparity(self, views, square: SquareMask, xy: tuple[float, float],
                  d_range: tuple[float, float] | None = None) -> Disparity:
        """NCC disparity of one tip on the window and search strip made for it."""
        h, w = views.shape
        if d_range is None:
            if self.intrinsics is None:
                d_range = (0.0, float(w))
            else:
                near, far = self.depth_range_m
                d_range = (self.intrinsics.disparity_at(far), self.intrinsics.disparity_at(near))
        d_min, d_max = max(0.0, float(d_range[0])), float(d_range[1])
        if not (np.isfinite(xy[0]) and np.isfinite(xy[1])):
            return Disparity(math.nan, math.nan, "outside the image")
        xi, yi = int(round(xy[0])), int(round(xy[1]))
        if not (0 <= xi < w and 0 <= yi < h):
            return Disparity(math.nan, math.nan, "outside the image")
        half = self.window_px // 2
        y0, y1 = max(0, yi - half), min(h, yi + half)
        x1 = min(w, xi + half)
        x0 = max(0, int(math.floor(xi - half - d_max)) - 1)  # the strip searched
        if y1 <= y0 or x1 <= x0:
            return Disparity(math.nan, math.nan, "window cut too small")
        left = views.window(0, x0, y0, x1, y1)
        right = views.window(1, x0, y0, x1, y1)
        return match_disparity(left, right, (xy[0] - x0, xy[1] - y0), self.window_px,
                               max_disparity=d_max, min_disparity=d_min,
                               min_score=self.stereo_min_score,
                               mask=square.window(x0, y0, x1, y1),
                               consistency=self.stereo_consistency,
                               shrink=self.stereo_shrink)

    # -- whole frames ----------------------------------------------------------------------

    def pair(self, left: np.ndarray, right: np.ndarray | None,
             disparity_ranges: Mapping[str, tuple[float, float]] | None = None) -> FrameResult:
        """A rectified pair (right None: tips without stereo)."""
        return self.localize(RectifiedPair(left, right), self.segment_left(left),
                             disparity_ranges)

    def interleaved(self, frame: np.ndarray,
                    disparity_ranges: Mapping[str, tuple[float, float]] | None = None
                    ) -> FrameResult:
        """A raw row-interleaved frame (left on even rows), through the rectifier."""
        square = self.segment(*self.interleaved_square(frame))
        return self.localize(InterleavedViews(frame, self.rectifier), square, disparity_ranges)


def tip_measurements(result: FrameResult, time: float, frame: int,
                     shape: tuple[int, int]) -> TipMeasurements:
    """What the tip EKF gets from one frame's localization: one ToolTip per instrument side
    (the first instrument of a side), at the mean of its jaw tips with the mean of their
    finite disparities; status "ok", NOISE_STATUS when the localizer refused the mask as
    noise, or "no tips" when no instrument has one."""
    tools = []
    for inst in result.instruments:
        if not inst.tips or any(t.side == inst.side for t in tools):
            continue
        tips = [t for t in result.tips if t.side == inst.side and t.xy in inst.tips]
        disparities = [t.disparity.value if t.disparity is not None and t.disparity.ok
                       else float("nan") for t in tips]
        tools.append(tool_tip(inst.side, [t.xy for t in tips], disparities))
    status = "ok" if tools else NOISE_STATUS if result.localization.rejected else "no tips"
    return TipMeasurements(time, frame, tuple(tools), status, shape)
