"""Tool parts the segmenter left out, filled from the frame's own colours.

A segmenter trained on thin, far shafts marks only a strip of a wide, near one (the dVRK
pairs: a black shaft on khaki, close to the lens, marked in islands along one edge). The rest
of that shaft has the colour of the strip and not of what lies round it. Each connected part
of the mask gets a robust colour model (per CIELAB channel, the median and the median absolute
deviation of its pixels), and so does its surround (the pixels of a ring a few of the part's
half-widths wide that are not like the part: the rest of a wide shaft lies in its strip's
ring). The pixels like the part and unlike the surround, connected to the part and within a
reach that scales with the part's length, are added to it. Nothing is
added where the two models are not told apart (a pale jaw over a white board) or where the
growth runs away (more than `max_growth` times the part or `max_area_fraction` of the view:
the part's colour goes on into a broad region) or its result is not a straight bar (a shaft:
the tool's colour goes on into a board or a wall beside it).

Lengths scale with the part's half-width and length; nothing depends on the image size.
Images are BGR uint8 (H, W, 3), masks bool (H, W) of the same size. Pure numpy/OpenCV.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

__all__ = ["DEFAULT_COMPLETION_PARAMS", "CompletionParams", "complete_mask"]


@dataclasses.dataclass(frozen=True)
class CompletionParams:
    """The thresholds of `complete_mask`. Colour distances are the largest over the three
    CIELAB channels of |value - median| / (1.4826 MAD + spread_floor)."""

    #: parts smaller than this (px) are left as they are (specks carry no colour model)
    min_part_px: int = 12
    #: a pixel like the part: within this many robust deviations of its colour
    tool_distance: float = 3.0
    #: ... and unlike the surround: further than this many of the surround's deviations
    background_distance: float = 3.0
    #: the two models are told apart when the part's median lies further than this many of
    #: the surround's deviations from the surround's median (else nothing is added)
    separation: float = 4.0
    #: the surround's ring, in the part's half-widths (at least ring_min_px)
    ring_inner_half_widths: float = 1.0
    ring_outer_half_widths: float = 4.0
    ring_min_px: int = 3
    #: the growth reaches this fraction of the part's length from the part (px, at least
    #: reach_min_px)
    reach_length_fraction: float = 1.0
    reach_min_px: int = 8
    #: a part grown to more than this many times its area, or to more than this fraction of
    #: the allowed area, is left as it was (a strip of a near shaft: 8-9 times)
    max_growth: float = 20.0
    max_area_fraction: float = 0.25
    #: the grown part must be a straight bar (a shaft): at least this many times as long
    #: as thick...
    min_elongation: float = 3.0
    #: ... and no wider across its axis than this many times its thickness (an arc along a
    #: board's edge, a blob of a wall, a bent tool: left as they were)
    max_spread_thickness: float = 1.5
    #: added to each channel's robust deviation (CIELAB units of 8-bit images)
    spread_floor: float = 1.5


DEFAULT_COMPLETION_PARAMS = CompletionParams()


def _robust(values: list[np.ndarray], floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(median, robust deviation) per channel of the CIELAB values (one 1-D array a
    channel)."""
    med = np.array([np.median(v) for v in values], np.float32)
    mad = np.array([np.median(np.abs(v - c)) for v, c in zip(values, med, strict=True)],
                   np.float32)
    return med, (1.4826 * mad + floor).astype(np.float32)


def _distance(planes: list[np.ndarray], model: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Largest per-channel distance (in robust deviations) to a model of the values given a
    channel at a time (arrays of one shape)."""
    med, dev = model
    out = np.abs(planes[0] - med[0]) * (1.0 / dev[0])
    for c in (1, 2):
        np.maximum(out, np.abs(planes[c] - med[c]) * (1.0 / dev[c]), out=out)
    return out


def complete_mask(bgr: np.ndarray, mask: np.ndarray, allowed: np.ndarray | None = None,
                  params: CompletionParams = DEFAULT_COMPLETION_PARAMS) -> np.ndarray:
    """The tool mask with each part grown into the pixels beside it of the part's colour and
    not the surround's (bool, the mask's shape). `allowed`: where tool may be (e.g. the
    content disc; None: everywhere)."""
    img = np.asarray(bgr)
    m = np.asarray(mask, bool)
    if img.ndim != 3 or img.shape[2] < 3 or img.dtype != np.uint8:
        raise ValueError(f"bgr must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    if m.shape != img.shape[:2]:
        raise ValueError(f"mask {m.shape} for an image {img.shape[:2]}")
    ok = np.ones_like(m) if allowed is None else np.asarray(allowed, bool)
    if ok.shape != m.shape:
        raise ValueError(f"allowed {ok.shape} for a mask {m.shape}")
    if not m.any():
        return m.copy()
    lab = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2LAB)
    planes = [lab[..., c].astype(np.float32) for c in range(3)]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    inside = cv2.distanceTransform(np.pad(m, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    # distance of every pixel to the mask (px)
    to_mask = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3)
    out = m.copy()
    p = params
    allowed_px = float(ok.sum())
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < p.min_part_px:
            continue
        half_width = max(1.0, float(inside[y:y + h, x:x + w][labels[y:y + h, x:x + w] == k]
                                    .max()))
        reach = max(p.reach_min_px, p.reach_length_fraction * float(np.hypot(w, h)))
        r_in = max(float(p.ring_min_px), p.ring_inner_half_widths * half_width)
        r_out = max(r_in + p.ring_min_px, p.ring_outer_half_widths * half_width)
        # work in the part's box grown by the reach and the ring
        margin = int(math.ceil(max(reach, r_out))) + 1
        x0, y0 = max(0, x - margin), max(0, y - margin)
        x1, y1 = min(m.shape[1], x + w + margin), min(m.shape[0], y + h + margin)
        box_part = labels[y0:y1, x0:x1] == k
        box = [c[y0:y1, x0:x1] for c in planes]
        box_ok = ok[y0:y1, x0:x1]
        to_part = cv2.distanceTransform((~box_part).astype(np.uint8), cv2.DIST_L2, 3)
        ring = (to_part <= r_out) & (to_mask[y0:y1, x0:x1] > r_in) & box_ok
        tool = _robust([c[box_part] for c in box], p.spread_floor)
        # the surround is what of the ring is not like the part: a strip of a wide shaft has
        # the rest of the shaft in its ring
        ring_values = [c[ring] for c in box]
        unlike = _distance(ring_values, tool) >= p.tool_distance
        if unlike.sum() < p.min_part_px:
            continue
        background = _robust([v[unlike] for v in ring_values], p.spread_floor)
        if _distance([tool[0][[c]] for c in range(3)], background)[0] < p.separation:
            continue
        candidates = (to_part <= reach) & box_ok & ~box_part
        like = candidates & (_distance(box, tool) < p.tool_distance)
        ys, xs = np.nonzero(like)
        like[ys, xs] = _distance([c[ys, xs] for c in box], background) > p.background_distance
        like |= box_part
        # the like pixels connected to the part (which is connected: one piece holds it)
        _, pieces = cv2.connectedComponents(like.astype(np.uint8), connectivity=8)
        grown = pieces == pieces[box_part][0]
        if grown.sum() > min(p.max_growth * area, p.max_area_fraction * allowed_px):
            continue
        if not _straight_bar(grown, p.min_elongation, p.max_spread_thickness):
            continue
        out[y0:y1, x0:x1] |= grown
    return out


def _straight_bar(region: np.ndarray, min_elongation: float, max_spread: float) -> bool:
    """Whether a region is a straight bar: its length along the principal axis (sqrt(12)
    standard deviations: a solid bar's length) at least min_elongation times its thickness,
    and its width across the axis (the same of the second axis) at most max_spread times
    that thickness. The thickness is the larger of twice its largest inscribed radius and
    its area over its length (a solid bar's width either way; a ragged blob full of holes
    has a small inscribed radius but not a small area)."""
    ys, xs = np.nonzero(region)
    if xs.size < 3:
        return False
    pts = np.stack([xs, ys], 1).astype(np.float64)
    cov = np.cov(pts, rowvar=False)
    minor, major = np.sqrt(np.maximum(np.linalg.eigvalsh(cov), 0.0) * 12.0)
    inside = cv2.distanceTransform(np.pad(region, 1).astype(np.uint8), cv2.DIST_L2, 3)
    thickness = max(2.0 * float(inside.max()), xs.size / max(major, 1.0))
    return major >= min_elongation * thickness and minor <= max_spread * thickness
