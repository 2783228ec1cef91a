"""The endoscope's visible (content) area and its border, where instruments enter the view.

An endoscopic frame shows a bright disc on black; the disc may be whole or cut by the frame's
edges. `find_content_area` finds it: threshold the brightest channel, keep the largest region,
fill it, then fit a circle to the region's border pixels that are not on the frame edge. Where
the circle fits, the content is that disc clipped to the frame (robust to dark tissue near the
rim); otherwise the region itself. Nothing depends on the image size.

Images are arrays indexed [row, column]; points are (x, y) = (column, row). Pure numpy/OpenCV.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = ["BLACK_LEVEL", "ContentArea", "border_distance", "content_from_circle",
           "find_content_area", "segmentation_area", "visible_area"]


@dataclasses.dataclass(frozen=True)
class ContentArea:
    """The visible area of a frame.

    Attributes:
        mask: bool (H, W), True inside the visible area.
        circle: (cx, cy, r) in pixels when the area is a (possibly cut) disc, else None.
        cut_by_frame: the area touches the frame's edge (instruments may enter there too).
    """

    mask: np.ndarray
    circle: tuple[float, float, float] | None
    cut_by_frame: bool

    @property
    def radius(self) -> float:
        """The circle's radius, or the radius of a disc of the same area, px."""
        if self.circle is not None:
            return float(self.circle[2])
        return float(np.sqrt(self.mask.sum() / np.pi))


_DISCS: dict[tuple, np.ndarray] = {}


def content_from_circle(shape: tuple[int, int], cx: float, cy: float, r: float) -> ContentArea:
    """The content area of a disc (cx, cy, r) clipped to an image of `shape` (H, W). The mask
    is read-only and shared by calls with the same disc (a video's frames have one)."""
    h, w = int(shape[0]), int(shape[1])
    key = (h, w, float(cx), float(cy), float(r))
    mask = _DISCS.get(key)
    if mask is None:
        yy, xx = np.ogrid[0:h, 0:w]
        mask = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
        mask.setflags(write=False)
        if len(_DISCS) >= 16:
            _DISCS.pop(next(iter(_DISCS)))
        _DISCS[key] = mask
    cut = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
    return ContentArea(mask, (float(cx), float(cy), float(r)), cut)


def _fit_circle(points: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares circle (Kasa) through (N, 2) points: cx, cy, r, RMS residual."""
    x, y = points[:, 0].astype(float), points[:, 1].astype(float)
    A = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    (a0, a1, a2), *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = a0 / 2.0, a1 / 2.0
    r = float(np.sqrt(max(a2 + cx * cx + cy * cy, 0.0)))
    residual = float(np.sqrt(np.mean((np.hypot(x - cx, y - cy) - r) ** 2)))
    return float(cx), float(cy), r, residual


def find_content_area(image: np.ndarray, min_fraction: float = 0.05,
                      above_dark: float | None = None) -> ContentArea:
    """The visible area of an endoscopic frame (RGB, BGR or gray, uint8 or float).

    The area is what is brighter than a level: Otsu's, kept between the surround's level + 8
    and 60, or, with `above_dark`, the surround's level + above_dark (finds the disc of dark
    scenes too, where Otsu's level leaves their dark parts out).
    Falls back to the whole frame when no dark surround is found (already cropped images) or
    the bright region covers less than min_fraction of the frame.
    """
    img = np.asarray(image)
    if img.ndim == 3:  # the brightest channel (np.maximum: 10x faster than max(axis=2))
        img = np.maximum.reduce([img[..., i] for i in range(img.shape[2])]) \
            if img.shape[2] > 1 else img[..., 0]
    if img.dtype != np.uint8:
        top = float(np.nanmax(img)) if img.size else 0.0
        img = np.clip(np.nan_to_num(img) * (255.0 / top if top > 0 else 1.0), 0, 255)
        img = img.astype(np.uint8)
    h, w = img.shape
    whole = ContentArea(np.ones((h, w), bool), None, True)
    if h < 8 or w < 8:
        return whole
    k = max(3, (min(h, w) // 100) | 1)
    smooth = cv2.GaussianBlur(img, (k, k), 0)
    dark = np.percentile(smooth, 2)
    if dark > 40:  # no black surround anywhere
        return whole
    level, _ = cv2.threshold(smooth, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    level = float(np.clip(level, dark + 8, 60) if above_dark is None else dark + above_dark)
    bright = (smooth > level).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if n <= 1:
        return whole
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (labels == largest).astype(np.uint8)
    if region.sum() < min_fraction * h * w:
        return whole
    # Fill holes (dark tissue, instruments) inside the region.
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(region)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    cut = bool(filled[0].any() or filled[-1].any() or filled[:, 0].any() or filled[:, -1].any())
    if filled.all():
        return whole
    # Fit the circle to the convex hull's outline (inward notches of dark tissue at the rim
    # are not part of it), leaving out the frame's edges, then trim outliers and refit.
    hull = np.zeros_like(region)
    cv2.fillPoly(hull, [cv2.convexHull(np.vstack([c.reshape(-1, 2) for c in contours]))], 1)
    outline, _ = cv2.findContours(hull, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.vstack([c.reshape(-1, 2) for c in outline])
    margin = max(2, k)
    inner = pts[(pts[:, 0] > margin) & (pts[:, 0] < w - 1 - margin)
                & (pts[:, 1] > margin) & (pts[:, 1] < h - 1 - margin)]
    if len(inner) >= 20:
        cx, cy, r, residual = _fit_circle(inner)
        for _ in range(3):
            dev = np.abs(np.hypot(inner[:, 0] - cx, inner[:, 1] - cy) - r)
            keep = inner[dev <= max(1.5, 2.0 * np.median(dev))]
            if len(keep) < 20:
                break
            cx, cy, r, residual = _fit_circle(keep)
        angles = np.sort(np.arctan2(keep[:, 1] - cy, keep[:, 0] - cx))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
        span = 2 * np.pi - gaps.max()  # the arc the border points cover
        if residual < 0.01 * r + 1.0 and span > np.pi / 2 and r < 2 * max(h, w):
            return content_from_circle((h, w), cx, cy, r)
    return ContentArea(filled.astype(bool), None, cut)


def segmentation_area(image: np.ndarray) -> ContentArea:
    """The area the segmenter sees (training and inference alike): the content disc when one is
    fitted, else the whole frame. A region without a fitted circle is only the bright part of a
    dark scene, and cropping to it would cut instruments off."""
    content = find_content_area(image, above_dark=12.0)
    if content.circle is not None:
        return content
    h, w = np.asarray(image).shape[:2]
    return ContentArea(np.ones((h, w), bool), None, True)


#: a frame's edge pixels darker than this (of 255) are the optics' black surround
BLACK_LEVEL = 20


def visible_area(image: np.ndarray) -> ContentArea:
    """The area the localizer sees, where instruments can enter: `find_content_area` when the
    frame has a black surround, else the whole frame less its black bars.

    The optics' black surround reaches into the frame from its edge (the corners of a cut
    disc). Bars (edge rows or columns dark throughout, as a letterbox or a capture card's
    margins) are cut off first; a frame whose remaining edge, a hundredth of its size inside,
    is hardly ever black (under 5 % below BLACK_LEVEL) is an image that fills the frame, as
    dVRK and da Vinci recordings: its border is the frame's. There the bright region
    `find_content_area` finds (or a circle fitted to its outline) is the scene's dark parts
    (tissue, shadow, a dark shaft) cutting into it, and a tip pointing into one would lie "on
    the border" and the tool end there."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = np.maximum.reduce([img[..., i] for i in range(img.shape[2])]) \
            if img.shape[2] > 1 else img[..., 0]
    h, w = img.shape[:2]
    if img.dtype != np.uint8:
        top = float(np.nanmax(img)) if img.size else 0.0
        img = np.clip(np.nan_to_num(img) * (255.0 / top if top > 0 else 1.0), 0, 255)
    if h < 8 or w < 8:
        return ContentArea(np.ones((h, w), bool), None, True)
    rows = np.percentile(img, 99, axis=1) >= BLACK_LEVEL
    cols = np.percentile(img, 99, axis=0) >= BLACK_LEVEL
    if not rows.any() or not cols.any():
        return find_content_area(image)
    y0, y1 = int(np.argmax(rows)), h - int(np.argmax(rows[::-1]))
    x0, x1 = int(np.argmax(cols)), w - int(np.argmax(cols[::-1]))
    d = max(1, round(0.01 * min(h, w)))
    inner = img[y0:y1, x0:x1]
    if min(inner.shape) <= 2 * d + 2:
        return find_content_area(image)
    ring = np.concatenate([inner[d, d:-d], inner[-1 - d, d:-d], inner[d:-d, d],
                           inner[d:-d, -1 - d]])
    if np.mean(ring < BLACK_LEVEL) >= 0.05:
        return find_content_area(image)
    mask = np.zeros((h, w), bool)
    mask[y0:y1, x0:x1] = True
    return ContentArea(mask, None, True)


def border_distance(content: np.ndarray) -> np.ndarray:
    """Distance (px, float32) of each content pixel to the content's border, where the frame's
    edge counts as border; 0 outside the content."""
    padded = np.pad(content.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 3)
    return dist[1:-1, 1:-1]
