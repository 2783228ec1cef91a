"""Jaws the segmenter lost: the tool goes on beyond its mask where the image says so.

A segmenter trained on silver instruments misses dark or red jaws, and one trained on a black
shaft misses a metal wrist (the dVRK pairs: the mask stops at the shaft's end, 30 px short of
the clicked tip). Beyond the tip the localizer found, along the tool's axis, the pixels that
are unlike the tissue around the tool and connected to the mask's end are the rest of the
tool; the tip moves to the furthest of them along the axis, unless the flanks beside them are
unlike the tissue too (the mask ends where a broad structure of another colour begins, e.g. a
light shaft's tip at the edge of a white board: no jaws there).

The tissue model is robust and local: the median and the median absolute deviation of each
CIELAB channel over the pixels round the tip that are neither tool nor in front of it. A pixel
is unlike the tissue when some channel lies further than `threshold` deviations from its
median. Lengths scale with the tool's half-width; nothing depends on the image size. The
thresholds are JawsParams' fields (DEFAULT_JAWS_PARAMS: the tuned ones).

Images are BGR uint8 (H, W, 3), points (x, y) px of the window given. Pure numpy/OpenCV.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

__all__ = ["DEFAULT_JAWS_PARAMS", "REACH_HALF_WIDTHS", "WORK_HALF_WIDTH", "JawsParams",
           "extend_tip", "half_width_near", "mask_distance", "window_around"]

#: how far beyond a tip the tool may go on, in the shaft's half-widths: an EndoWrist's wrist
#: and jaws together are about two and a half shaft diameters long
REACH_HALF_WIDTHS = 6.0
#: windows of wider tools are shrunk until the half-width is this many px
WORK_HALF_WIDTH = 16.0


@dataclasses.dataclass(frozen=True)
class JawsParams:
    """The lost-jaws rule's thresholds (reach, cone and threshold are extend_tip's own
    arguments). Lengths are multiples of the tool's half-width near the tip
    (`*_half_widths`) or px (`*_px`)."""

    # -- the half-width behind the tip (half_width_near) ---------------------------------------
    #: the mask's distance to its outside is sampled on the line from the tip towards the
    #: entry, from this fraction of the way...
    half_width_line_start: float = 0.05
    #: ... to this fraction of it...
    half_width_line_end: float = 0.5
    #: ... at this many points
    half_width_line_samples: int = 20

    # -- the window (window_around) and its shrinking -----------------------------------------
    #: the window reaches this many half-widths beyond the searched cone's sides
    window_side_margin_half_widths: float = 1.0
    #: and this many px beyond the tissue disc and the cone (rounding)
    window_margin_px: int = 2
    #: a shrunk window (to WORK_HALF_WIDTH) keeps at least this many px a side
    min_work_window_px: int = 8

    # -- the tissue model ---------------------------------------------------------------------
    #: the tissue round the tip is sampled out to this many half-widths
    tissue_half_widths: float = 4.0
    #: ... and from this many (the tool's own edge is not tissue)
    tissue_inner_half_widths: float = 1.5
    #: ... leaving out a cone this many degrees wider than the searched one, ahead of the tip
    tissue_ahead_extra_deg: float = 25.0
    #: ... and the mask dilated by a square of this many px a side
    near_tool_kernel_px: int = 5
    #: fewer tissue pixels than this: no model, no extension
    min_tissue_px: int = 30
    #: about this many tissue pixels are enough for the median (every n-th is used)
    tissue_samples: int = 2000
    #: added to each channel's robust deviation (CIELAB units of 8-bit images): flat tissue
    #: does not make every pixel unlike it
    spread_floor: float = 1.0

    # -- the part beyond the tip ----------------------------------------------------------------
    #: the searched cone's apex lies this many half-widths behind the tip (at the tip it is as
    #: wide as the tool); the cone reaches reach plus this many from it
    cone_apex_behind_half_widths: float = 1.0
    #: jaws beyond a tip are narrower than this many half-widths, at every step along the tool
    max_width_half_widths: float = 3.0
    #: the part ends at a gap of more than this many 1 px steps along the axis
    max_gap_steps: int = 2
    #: the tip moves only when the part goes on at least this many half-widths beyond it
    min_extension_half_widths: float = 0.5
    #: the flanks beside the searched cone: this many degrees wider on each side
    flank_deg: float = 30.0
    #: the flank test needs at least this many flank pixels beside the part
    min_flank_px: int = 8
    #: jaws have tissue beside them: when more than this share of the flanks beside the found
    #: part is unlike the tissue as well, the part is a broad structure behind the tool
    max_flank_share: float = 0.5


#: the tuned thresholds (the default of every function that takes `params`)
DEFAULT_JAWS_PARAMS = JawsParams()


_SHIFT = 4  # cv2 drawing with sub-pixel coordinates (1/16 px)


def _disc(shape: tuple[int, int], centre: tuple[float, float], radius: float) -> np.ndarray:
    """Bool mask of the disc (centre, radius) in an image of `shape`."""
    out = np.zeros(shape, np.uint8)
    f = 1 << _SHIFT
    cv2.circle(out, (round(centre[0] * f), round(centre[1] * f)), max(1, round(radius * f)),
               1, -1, cv2.LINE_8, _SHIFT)
    return out.astype(bool)


def _sector(shape: tuple[int, int], apex: tuple[float, float], axis: np.ndarray,
            half_angle_deg: float, radius: float) -> np.ndarray:
    """Bool mask of the circular sector at `apex` round the unit `axis` (+- half_angle_deg,
    out to `radius`)."""
    base = math.atan2(axis[1], axis[0])
    # the arc as a polygon of 13 points
    angles = np.radians(np.linspace(-half_angle_deg, half_angle_deg, 13)) + base
    pts = [apex] + [(apex[0] + radius * math.cos(t), apex[1] + radius * math.sin(t))
                    for t in angles]
    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [np.round(np.array(pts) * (1 << _SHIFT)).astype(np.int32)], 1,
                 cv2.LINE_8, _SHIFT)
    return out.astype(bool)


def window_around(tip: tuple[float, float], half_width: float, shape: tuple[int, int],
                  axis: tuple[float, float], reach: float = REACH_HALF_WIDTHS,
                  cone_deg: float = 35.0, params: JawsParams = DEFAULT_JAWS_PARAMS
                  ) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the window extend_tip needs round a tip, clipped to `shape`: the
    tissue disc round the tip and the cone searched along `axis` (pass extend_tip's reach,
    cone_deg and params)."""
    a = np.asarray(axis, float)
    a = a / max(float(np.hypot(*a)), 1e-9)
    t = np.asarray(tip, float)
    end = t + reach * half_width * a
    side = (reach * math.tan(math.radians(cone_deg)) + params.window_side_margin_half_widths) \
        * half_width
    r = params.tissue_half_widths * half_width
    lo = np.minimum(t - r, end - side) - params.window_margin_px
    hi = np.maximum(t + r, end + side) + (params.window_margin_px + 1)  # (exclusive end)
    h, w = shape
    return (int(max(0, math.floor(lo[0]))), int(max(0, math.floor(lo[1]))),
            int(min(w, math.ceil(hi[0]))), int(min(h, math.ceil(hi[1]))))


def mask_distance(mask: np.ndarray) -> np.ndarray:
    """Each tool pixel's distance to the mask's outside (px, float32; 0 outside)."""
    m = np.asarray(mask, bool)
    return cv2.distanceTransform(np.pad(m, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]


def half_width_near(mask: np.ndarray, tip: tuple[float, float], entry: tuple[float, float],
                    distance: np.ndarray | None = None,
                    params: JawsParams = DEFAULT_JAWS_PARAMS) -> float | None:
    """The tool's half-width (px of `mask`) behind a tip: the median of the mask's distance
    to its outside (`distance`, mask_distance(mask) when None) at the mask's points on the
    line from the tip half way to the entry (params.half_width_line_*; None when none of
    them is tool)."""
    m = np.asarray(mask, bool)
    dt = mask_distance(m) if distance is None else distance
    t, e = np.asarray(tip, float), np.asarray(entry, float)
    values = []
    for s in np.linspace(params.half_width_line_start, params.half_width_line_end,
                         params.half_width_line_samples):
        x, y = (int(round(v)) for v in t + s * (e - t))
        if 0 <= x < m.shape[1] and 0 <= y < m.shape[0] and m[y, x]:
            values.append(float(dt[y, x]))
    return float(np.median(values)) if values else None


def extend_tip(image: np.ndarray, tool: np.ndarray, tip: tuple[float, float],
               axis: tuple[float, float], half_width: float,
               reach: float = REACH_HALF_WIDTHS,
               cone_deg: float = 35.0, threshold: float = 5.0,
               params: JawsParams = DEFAULT_JAWS_PARAMS) -> tuple[float, float] | None:
    """The tool's end beyond a tip where the mask stops short of it, or None.

    Args:
        image: BGR window round the tip.
        tool: bool tool mask of the same window.
        tip: the tip the localizer found, px of the window.
        axis: the tool's direction at the tip (towards the tip), any length.
        half_width: the tool's half-width near the tip, px.
        reach: how far beyond the tip to look, in half-widths (REACH_HALF_WIDTHS).
        cone_deg: half-angle of the cone round the axis that is searched.
        threshold: deviations from the tissue's median that make a pixel unlike it.
        params: the other thresholds (JawsParams; the tuned ones by default).

    Returns the new tip when the tool goes on at least half a half-width
    (params.min_extension_half_widths) beyond `tip`.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[:2] != np.shape(tool) or \
            not half_width > 0:
        return None
    a = np.asarray(axis, float)
    n = float(np.hypot(*a))
    if not n > 0:
        return None
    a /= n
    scale = min(1.0, WORK_HALF_WIDTH / half_width)
    if scale < 1.0:  # the same test on fewer pixels: the window at WORK_HALF_WIDTH
        size = (max(params.min_work_window_px, round(img.shape[1] * scale)),
                max(params.min_work_window_px, round(img.shape[0] * scale)))
        img = cv2.resize(img[..., :3], size, interpolation=cv2.INTER_AREA)
        tool = cv2.resize(np.asarray(tool, np.uint8), size, interpolation=cv2.INTER_NEAREST)
        fx, fy = size[0] / np.shape(image)[1], size[1] / np.shape(image)[0]
        found = extend_tip(img, tool > 0, ((tip[0] + 0.5) * fx - 0.5, (tip[1] + 0.5) * fy - 0.5),
                           axis, half_width * scale, reach, cone_deg, threshold, params)
        return None if found is None else ((found[0] + 0.5) / fx - 0.5,
                                           (found[1] + 0.5) / fy - 0.5)
    h, w = img.shape[:2]
    lab = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2LAB).astype(np.float32)
    tip_xy = (float(tip[0]), float(tip[1]))
    # the cone's apex a half-width behind the tip: at the tip it is as wide as the tool
    back = params.cone_apex_behind_half_widths * half_width
    apex = (tip_xy[0] - back * a[0], tip_xy[1] - back * a[1])
    cone_radius = (reach + params.cone_apex_behind_half_widths) * half_width
    cone = _sector((h, w), apex, a, cone_deg, cone_radius) & \
        _disc((h, w), tip_xy, reach * half_width)
    # ahead of the tip, out to beyond the window's edge
    ahead = _sector((h, w), apex, a, cone_deg + params.tissue_ahead_extra_deg, 2.0 * (h + w))
    ring = _disc((h, w), tip_xy, params.tissue_half_widths * half_width) & \
        ~_disc((h, w), tip_xy, params.tissue_inner_half_widths * half_width)
    tool = np.asarray(tool, bool)
    kernel = np.ones((params.near_tool_kernel_px, params.near_tool_kernel_px), np.uint8)
    near_tool = cv2.dilate(tool.astype(np.uint8), kernel) > 0
    tissue = ring & ~near_tool & ~ahead
    n_tissue = int(np.count_nonzero(tissue))
    if n_tissue < params.min_tissue_px:
        return None
    samples = lab[tissue][:: max(1, n_tissue // params.tissue_samples)]  # enough for a median
    median = np.median(samples, axis=0)
    # 1.4826 * the median absolute deviation: a normal distribution's standard deviation
    spread = 1.4826 * np.median(np.abs(samples - median), axis=0) + params.spread_floor
    cy, cx = np.nonzero(cone & ~tool)
    unlike = (np.abs(lab[cy, cx] - median) / spread).max(axis=1) > threshold
    candidate = np.zeros((h, w), bool)
    candidate[cy[unlike], cx[unlike]] = True
    if not candidate.any():
        return None
    # the part connected to the mask's end (within a half-width of the tip)
    seed = tool & _disc((h, w), tip_xy, half_width)
    seed[int(np.clip(round(tip[1]), 0, h - 1)), int(np.clip(round(tip[0]), 0, w - 1))] = True
    grown = (candidate | seed).astype(np.uint8)
    _, labels = cv2.connectedComponents(grown, connectivity=8)
    keep = set(np.unique(labels[seed]).tolist()) - {0}
    part = np.isin(labels, list(keep)) & candidate
    if not part.any():
        return None
    # Jaws are no wider than the tool: walking out along the axis, the part's cross-section
    # must stay under max_width_half_widths half-widths; where it is wider, something else
    # (a structure of another colour behind the tool) begins, and the tool ends before it.
    ys, xs = np.nonzero(part)
    dx, dy = xs - tip_xy[0], ys - tip_xy[1]
    steps = np.floor(dx * a[0] + dy * a[1]).astype(int)
    ok = steps >= 0
    ys, xs, steps = ys[ok], xs[ok], steps[ok]
    if not steps.size:
        return None
    across = (dx * -a[1] + dy * a[0])[ok]
    n = int(steps.max()) + 1
    order = np.argsort(steps, kind="stable")
    sorted_steps, sorted_across = steps[order], across[order]
    starts = np.flatnonzero(np.r_[True, np.diff(sorted_steps) > 0])
    widths = [math.inf] * n  # the cross-section's width at each step (inf: none there)
    for step, lo, hi in zip(sorted_steps[starts].tolist(),
                            np.minimum.reduceat(sorted_across, starts).tolist(),
                            np.maximum.reduceat(sorted_across, starts).tolist(), strict=True):
        widths[step] = hi - lo + 1.0
    end = None
    for step, width in enumerate(widths):
        if not np.isfinite(width):
            if end is not None and step - end > params.max_gap_steps:
                break  # a gap: the part ended
            continue
        if width > params.max_width_half_widths * half_width:
            break
        end = step
    if end is None or end < params.min_extension_half_widths * half_width:
        return None
    # Jaws are a narrow thing with tissue on either side. Where the flanks beside the cone,
    # over the same stretch along the axis, are unlike the tissue as much as the cone is
    # (a bright board or another organ right behind the tip), the tool ends at its mask.
    flank = _sector((h, w), apex, a, cone_deg + params.flank_deg, cone_radius) & \
        _disc((h, w), tip_xy, reach * half_width) & ~cone & ~near_tool
    fy, fx = np.nonzero(flank)
    along = (fx - tip_xy[0]) * a[0] + (fy - tip_xy[1]) * a[1]
    beside = (along >= 0) & (along <= end)
    if np.count_nonzero(beside) >= params.min_flank_px:
        flank_unlike = (np.abs(lab[fy[beside], fx[beside]] - median) / spread).max(axis=1) > \
            threshold
        if float(np.mean(flank_unlike)) > params.max_flank_share:
            return None
    at = steps == end
    k = int(np.argmin(np.abs(across[at])))  # the middle of the last section
    return float(xs[at][k]), float(ys[at][k])
