"""Tooltip stereo matching on rectified pairs (the paper, "Tooltip stereo matching").

A window around the tip in the left image is searched for along the same row of the right
image, in one direction (the right view sees the point further left: disparity
d = x_left - x_right >= 0), by normalized cross-correlation; the peak is refined to sub-pixel
precision with a parabola. A window cut by the image edge shrinks (keeping the tip where it is)
down to 30 % of its area; with a tool mask, only the tool's pixels count (and, with
`shrink`, a window the tool fills too little of shrinks about the tip rather than match the
background behind it);
a window with no texture, or with no clear peak, or (masked, with `consistency`) whose
silhouette and tool pixels disagree, gives NaN and says why.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["Disparity", "gray", "match_disparity", "triangulate", "window_bounds"]


@dataclasses.dataclass(frozen=True)
class Disparity:
    """A disparity measurement.

    Attributes:
        value: x_left - x_right, px (sub-pixel); NaN when there is no trustworthy match.
        score: the NCC peak in [-1, 1] (NaN when not computed).
        reason: "ok", "outside the image", "window cut too small", "untextured",
            "search range empty", "no clear match", (with a mask) "silhouette and tool
            disagree" or (frame_to_measurement's shaft check) "disagrees with the shaft's
            width".
    """

    value: float
    score: float
    reason: str

    @property
    def ok(self) -> bool:
        """True when value is a measurement."""
        return self.reason == "ok"


#: the masked template needs the tool in at least this fraction of the window
MIN_MASKED_FRACTION = 0.15
#: a masked window with too little tool shrinks by this factor a step, to a quarter of its
#: side at most and never below MIN_SHRUNK_WINDOW_PX
SHRINK_STEP = 2 ** 0.5
MIN_SHRUNK_WINDOW_PX = 8
#: the masked template's rim around the tool, px (its silhouette)
RIM_PX = 1


def _match_checked(left: np.ndarray, right: np.ndarray, x: float, y: float, window: int,
                   max_disparity: float | None, min_disparity: float, min_score: float,
                   min_texture: float, mask: np.ndarray | None,
                   consistency: float | None, shrink: bool = False) -> Disparity:
    """_match_one; with a mask and `consistency`, checked against the match of the tool's
    pixels alone (masked, no rim). Where those alone give no match (too few of them, or no
    texture inside: a black shaft) there is nothing to check against and the silhouette's
    match stands."""
    args = (left, right, x, y, window, max_disparity, min_disparity, min_score, min_texture)
    with_rim = _match_one(*args, mask, RIM_PX, shrink=shrink)
    if mask is None or not consistency or not with_rim.ok:
        return with_rim
    inside = _match_one(*args, mask, 0, masked_only=True, shrink=shrink)
    if inside.ok and abs(inside.value - with_rim.value) > consistency * max(
            inside.value, with_rim.value):
        return Disparity(float("nan"), with_rim.score, "silhouette and tool disagree")
    return with_rim


def window_bounds(xi: int, yi: int, size: int, w: int, h: int) -> tuple[int, int, int, int]:
    """(x0, x1, y0, y1) of a size x size window about (xi, yi), cut by the image."""
    half = size // 2
    return max(0, xi - half), min(w, xi + half), max(0, yi - half), min(h, yi + half)


def gray(patch: np.ndarray) -> np.ndarray:
    """A patch as float32 gray (colour patches: OpenCV's BGR weights)."""
    if patch.ndim == 3:
        p = patch[..., :3]
        p = p if p.dtype == np.uint8 else np.clip(p, 0, 255).astype(np.uint8)
        return cv2.cvtColor(np.ascontiguousarray(p), cv2.COLOR_BGR2GRAY).astype(np.float32)
    return patch.astype(np.float32)


def _match_one(left: np.ndarray, right: np.ndarray, x: float, y: float, window: int,
               max_disparity: float | None, min_disparity: float, min_score: float,
               min_texture: float, mask: np.ndarray | None = None,
               rim_px: int = 1, masked_only: bool = False,
               shrink: bool = False) -> Disparity:
    """One NCC match (with a mask: its tool pixels and a rim of rim_px around them; where
    they fill too little of the window, or with `shrink` of every window tried, the whole
    window, or with masked_only NaN "too little tool"). Works on the two strips it needs
    only (no full-frame conversion)."""
    h, w = left.shape[:2]
    xi, yi = int(round(x)), int(round(y))
    if not (0 <= xi < w and 0 <= yi < h):
        return Disparity(float("nan"), float("nan"), "outside the image")
    weights = None
    if mask is not None:
        # Only the tool's pixels (and a 1 px rim for its silhouette): the background behind
        # a tip is further away and would pull the disparity down. Where the tool fills too
        # little of the window (a thin or short tool, a horizontal shaft ending at the tip)
        # the window shrinks about the tip, with `shrink`, until it fills enough (down to a
        # quarter of it).
        size = window
        while True:
            x0, x1, y0, y1 = window_bounds(xi, yi, size, w, h)
            m = np.ascontiguousarray(mask[y0:y1, x0:x1], dtype=np.uint8)
            if rim_px > 0:
                m = cv2.dilate(m, np.ones((2 * rim_px + 1, 2 * rim_px + 1), np.uint8))
            if m.size and m.sum() >= MIN_MASKED_FRACTION * m.size:
                weights, window = m.astype(np.float32), size
                break
            smaller = int(round(size / SHRINK_STEP))
            if not shrink or smaller < max(MIN_SHRUNK_WINDOW_PX, window / 4):
                if masked_only:
                    return Disparity(float("nan"), float("nan"), "too little tool")
                break
            size = smaller
    x0, x1, y0, y1 = window_bounds(xi, yi, window, w, h)
    if (x1 - x0) * (y1 - y0) < 0.3 * window * window or min(x1 - x0, y1 - y0) < 4:
        return Disparity(float("nan"), float("nan"), "window cut too small")
    template = gray(left[y0:y1, x0:x1])
    texture = template[weights > 0] if weights is not None else template
    if float(texture.std()) < min_texture:
        return Disparity(float("nan"), float("nan"), "untextured")
    d_max = x0 if max_disparity is None else min(float(max_disparity), x0)
    d_min = max(0.0, float(min_disparity))
    # Right-image columns the template's left edge may take: x0 - d for d in [d_min, d_max].
    c_lo, c_hi = int(np.floor(x0 - d_max)), int(np.ceil(x0 - d_min))
    c_lo, c_hi = max(c_lo, 0), min(c_hi, w - (x1 - x0))
    if c_hi < c_lo:
        return Disparity(float("nan"), float("nan"), "search range empty")
    strip = gray(right[y0:y1, c_lo:c_hi + (x1 - x0)])
    if weights is None:
        scores = cv2.matchTemplate(strip, template, cv2.TM_CCOEFF_NORMED).ravel()
    else:
        scores = np.nan_to_num(cv2.matchTemplate(strip, template, cv2.TM_CCOEFF_NORMED,
                                                 mask=weights).ravel(), nan=-1.0,
                               posinf=-1.0, neginf=-1.0)
    k = int(np.argmax(scores))
    best = float(scores[k])
    if not np.isfinite(best) or best < min_score:
        return Disparity(float("nan"), best, "no clear match")
    offset = 0.0
    if 0 < k < len(scores) - 1:
        a, b, c = scores[k - 1], scores[k], scores[k + 1]
        denom = a - 2 * b + c
        if denom < 0:
            offset = float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
    column = c_lo + k + offset
    return Disparity(float(x0 - column), best, "ok")


def match_disparity(left: np.ndarray, right: np.ndarray, xy: Sequence[float] | np.ndarray,
                    window: int = 64, max_disparity: float | None = None,
                    min_disparity: float = 0.0, min_score: float = 0.5,
                    min_texture: float = 2.0, mask: np.ndarray | None = None,
                    consistency: float | None = None, shrink: bool = False
                    ) -> Disparity | list[Disparity]:
    """Disparity of the left-image point(s) xy by NCC along the row in the right image.

    Args:
        left, right: rectified images (gray or BGR/RGB, same shape).
        xy: one point (x, y) or an (N, 2) array of points, in left-image pixels.
        window: side of the square template, px (64 as the paper at 1080p).
        max_disparity: largest disparity searched (None: up to the image's left edge).
        min_disparity: smallest disparity searched.
        min_score: NCC below this is "no clear match".
        min_texture: template standard deviation (grey levels) below this is "untextured".
        mask: the left image's tool mask (bool, its size): the template then counts only the
            tool's pixels and a 1 px rim, where they fill at least 15 % of the window (else
            the whole window is matched).
        shrink: with a mask, a window the tool fills too little of shrinks about the point
            (by sqrt 2 a step, down to a quarter of `window`, never below 8 px) until it
            fills enough, before the whole window is used.
        consistency: with a mask, check the match against the tool's pixels alone (no
            rim): more than this fraction of the larger disparity apart (e.g. 0.2), the
            disparity is NaN ("silhouette and tool disagree": the rim holds the
            background's texture, e.g. a pale jaw on a white board). Where the tool's pixels
            alone give no match (too few, or untextured inside) the check is skipped. None
            or 0: no check.

    Returns a Disparity for one point, a list for several.
    """
    L, R = np.asarray(left), np.asarray(right)
    for name, img in (("left", L), ("right", R)):
        if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))):
            raise ValueError(f"{name} image: expected gray (H, W) or colour (H, W, 3), got "
                             f"shape {img.shape}")
    L = L[..., 0] if L.ndim == 3 and L.shape[2] == 1 else L
    R = R[..., 0] if R.ndim == 3 and R.shape[2] == 1 else R
    if L.shape[:2] != R.shape[:2]:
        raise ValueError(f"left {L.shape} and right {R.shape} images differ in size")
    if window < 4:
        raise ValueError(f"window must be >= 4 px, got {window}")
    pts = np.asarray(xy, dtype=float)
    single = pts.ndim == 1
    pts = pts.reshape(-1, 2)
    if mask is not None and np.asarray(mask).shape != L.shape[:2]:
        raise ValueError(f"mask {np.asarray(mask).shape} is not the images' size {L.shape[:2]}")
    if consistency is not None and not (np.isfinite(consistency) and consistency >= 0.0):
        raise ValueError(f"consistency must be a fraction >= 0 or None, got {consistency}")
    out = [_match_checked(L, R, x, y, window, max_disparity, min_disparity, min_score,
                          min_texture, None if mask is None else np.asarray(mask),
                          consistency, shrink)
           if np.isfinite(x) and np.isfinite(y) else
           Disparity(float("nan"), float("nan"), "outside the image") for x, y in pts]
    return out[0] if single else out


def triangulate(xy: Sequence[float], disparity: float, fx: float, fy: float, cx: float,
                cy: float, baseline: float) -> np.ndarray:
    """(x, y, z) in the left camera frame {c} (m) of a left-image point with its disparity.

    NaN for a non-positive or NaN disparity.
    """
    u, v = float(xy[0]), float(xy[1])
    if not (np.isfinite(disparity) and disparity > 0):
        return np.full(3, np.nan)
    z = baseline * fx / disparity
    return np.array([(u - cx) * z / fx, (v - cy) * z / fy, z])
