"""A tool's shaft in one view -> the disparity its apparent width implies (a check on stereo).

A cylinder of diameter D (m) at depth Z (m) looks about f D / Z px wide; its stereo disparity
is f b / Z (b the baseline, m), so

    disparity = width * b / D,

whatever the focal length. Along the image of a straight shaft, 1 / Z is an affine function
of the distance s from the tip (a 3D line's inverse depth is affine along its image), and so
are the width and the disparity. The width is measured across the mask on lines normal to the
tool's axis (the entry -> tip line) at points behind the tip, mostly past the jaws and the
wrist (the simulated grasper's 23 mm of them reach about 20 px of the square at 8 cm, further
on nearer tools: the robust line absorbs the first few samples), and a Theil-Sen line through
them is extrapolated to s = 0: the width the shaft would have at the tip's depth.

Off the optical axis a wide-angle view stretches what lies across the view ray: a cylinder at
depth Z whose image normal is n, at px offset rho from the principal point (focal length f
px), looks f D / Z * sqrt(1 + (n . rho)^2 / f^2) px wide (a factor 1.16 at 30 degrees off
axis across the radial direction, 2 at 60). With the optics given (`Optics`), each width is
divided by that factor before the fit, so that the line is f D / Z again.

A normal line whose run of tool touches the edge of the content area (the view's disc, or
the square's own edge) is not measured: there the mask ends with the view, not with the tool,
and a shaft leaving the view obliquely looks narrower than it is, which would tilt the line.

The jaws themselves are not measured (they are narrower than the shaft, open or closed), and
where the tip is the mask's end the result is that end's disparity, which is what the stereo
window there measures too.

The same line corrects the stereo disparity for where it was measured. A masked NCC window
centred at the tip holds the tool behind it too (the window's tool pixels lie a few px behind
the tip on average), and along an inclined shaft the disparity there differs from the tip's
by the factor the width differs: d(s) = d(0) (1 + k s), k = slope / width at the tip. A
match's shift is set by the pixels whose horizontal gradient is strong (the NCC's sensitivity
to a horizontal shift goes with the squared gradient), so the window measures d(s_g), s_g the
squared-gradient-weighted mean distance behind the tip of its tool pixels and rim
(`window_offset`), and `disparity_at_tip` divides that factor out.

Lengths are px of the localization square (`tooltips.localize_detailed`'s mask, 256 px across
the content disc), so nothing depends on the full image's size. Pure numpy/OpenCV.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from endo_drake.vision import stereo

__all__ = ["DEFAULT_SHAFT_PARAMS", "DEFAULT_TOLERANCE", "Optics", "ShaftWidthParams",
           "disparity_at_tip", "disparity_disagrees", "shaft_line", "shaft_widths", "tip_width",
           "width_disparity", "window_offset"]

#: the log ratio beyond which a disparity disagrees with its shaft's width (a factor 1.35)
DEFAULT_TOLERANCE = 0.3


@dataclasses.dataclass(frozen=True)
class ShaftWidthParams:
    """Where and how the shaft's width is measured (px of the localization square)."""

    #: the widths are measured from this far behind the tip (mostly past the jaws and wrist)...
    start_px: float = 14.0
    #: ... to this far behind it...
    end_px: float = 57.0
    #: ... every this many px along the axis
    step_px: float = 2.0
    #: each normal line reaches this far to either side of the axis
    across_px: float = 19.0
    #: a normal line is sampled every this many px
    sample_px: float = 0.25
    #: the run of tool must cross the axis within this share of across_px
    max_offset_share: float = 0.25
    #: the probability that is the mask's edge
    threshold: float = 0.5
    #: at least this many widths make a fit
    min_samples: int = 6
    #: a width extrapolated below this (px) is no measurement
    min_width_px: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.start_px < self.end_px:
            raise ValueError(f"ShaftWidthParams: need 0 <= start_px < end_px, got "
                             f"{self.start_px}, {self.end_px}")
        for name in ("step_px", "across_px", "sample_px"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ShaftWidthParams.{name} must be > 0, got "
                                 f"{getattr(self, name)}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ShaftWidthParams.threshold must be in (0, 1), got "
                             f"{self.threshold}")
        if self.min_samples < 2:
            raise ValueError(f"ShaftWidthParams.min_samples must be >= 2, got "
                             f"{self.min_samples}")


DEFAULT_SHAFT_PARAMS = ShaftWidthParams()


@dataclasses.dataclass(frozen=True)
class Optics:
    """The rectified pinhole camera in px of the localization square: principal point (cx,
    cy) and focal length f (square pixels)."""

    cx: float
    cy: float
    f: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cx) and math.isfinite(self.cy) and self.f > 0.0
                and math.isfinite(self.f)):
            raise ValueError(f"Optics: need a finite principal point and f > 0, got "
                             f"{self.cx}, {self.cy}, {self.f}")

    def stretch(self, points: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """How much wider than f D / Z a cylinder looks across `normal` (unit, image) at each
        of `points` (n, 2): sqrt(1 + (normal . (p - c))^2 / f^2)."""
        rho = (np.asarray(points, float) - (self.cx, self.cy)) @ np.asarray(normal, float)
        return np.sqrt(1.0 + (rho / self.f) ** 2)


def _run_width(values: np.ndarray, offsets: np.ndarray, params: ShaftWidthParams,
               inside: np.ndarray | None = None) -> float | None:
    """Width (px) of the run of values above the threshold nearest offset 0: the distance
    between its two threshold crossings (linear); None when no run crosses near the axis, the
    run reaches the line's ends, or (`inside`: the content area's share at each sample) it
    comes within a pixel of the content area's edge."""
    on = values > params.threshold
    if not on.any():
        return None
    mid = len(values) // 2
    idx = np.flatnonzero(on)
    k = int(idx[np.argmin(np.abs(idx - mid))])
    if abs(k - mid) * params.sample_px > params.max_offset_share * params.across_px:
        return None
    a, e = k, k
    while a > 0 and on[a - 1]:
        a -= 1
    while e < len(values) - 1 and on[e + 1]:
        e += 1
    if a == 0 or e == len(values) - 1:
        return None
    if inside is not None:
        margin = max(1, math.ceil(1.0 / params.sample_px))
        if inside[max(0, a - margin): e + margin + 1].min() < 0.99:
            return None
    t, s = params.threshold, params.sample_px
    start = offsets[a] - s * (values[a] - t) / (values[a] - values[a - 1])
    end = offsets[e] + s * (values[e] - t) / (values[e] - values[e + 1])
    return float(end - start)


def shaft_widths(probability: np.ndarray, tip: tuple[float, float],
                 entry: tuple[float, float], params: ShaftWidthParams = DEFAULT_SHAFT_PARAMS,
                 optics: Optics | None = None, content: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The mask's width across the entry -> tip axis behind a tip: (s, width), both px, s the
    distance behind the tip, for the normal lines whose run of tool could be measured.

    Args:
        probability: tool probability (or a 0/1 mask) of the localization square, (N, N).
        tip, entry: the instrument's tip and entry point, px of that square.
        optics: the camera in the square's px: each width is divided by its off-axis
            stretch (Optics.stretch), so that it is f D / Z; None: as measured.
        content: the content area of the square (bool or 0/1, (N, N)): a run that comes
            within a pixel of its edge is not measured; None: the whole square is content.
    """
    p = np.ascontiguousarray(probability, np.float32)
    t, e = np.asarray(tip, float), np.asarray(entry, float)
    length = float(np.hypot(*(e - t)))
    if length <= params.start_px:
        return np.empty(0), np.empty(0)
    axis = (e - t) / length
    normal = np.array([-axis[1], axis[0]])
    s = np.arange(params.start_px, min(params.end_px, length) + 1e-9, params.step_px)
    offsets = np.arange(-params.across_px, params.across_px + 1e-9, params.sample_px)
    # every normal line at once: rows are the lines, columns the samples along them
    centres = t[None, :] + s[:, None] * axis[None, :]
    pts = centres[:, None, :] + offsets[None, :, None] * normal[None, None, :]
    values = cv2.remap(p, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    area = (np.ones(p.shape, np.float32) if content is None
            else np.ascontiguousarray(content, np.float32))
    if area.shape != p.shape:
        raise ValueError(f"content area {area.shape} and probability {p.shape} differ in shape")
    inside = cv2.remap(area, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    widths = [_run_width(row, offsets, params, into)
              for row, into in zip(values, inside, strict=True)]
    keep = np.array([w is not None for w in widths], bool)
    if not keep.any():
        return np.empty(0), np.empty(0)
    w = np.array([w for w in widths if w is not None], float)
    if optics is not None:
        w = w / optics.stretch(centres[keep], normal)
    return s[keep], w


def shaft_line(probability: np.ndarray, tip: tuple[float, float],
               entry: tuple[float, float], params: ShaftWidthParams = DEFAULT_SHAFT_PARAMS,
               optics: Optics | None = None, content: np.ndarray | None = None
               ) -> tuple[float, float] | None:
    """The Theil-Sen line through shaft_widths: (width at the tip, px; its growth per px
    behind the tip); None with fewer than params.min_samples widths or a width at the tip
    below params.min_width_px."""
    s, w = shaft_widths(probability, tip, entry, params, optics, content)
    if len(s) < params.min_samples:
        return None
    i, j = np.triu_indices(len(s), 1)
    slope = float(np.median((w[j] - w[i]) / (s[j] - s[i])))
    width = float(np.median(w - slope * s))
    return (width, slope) if width >= params.min_width_px else None


def tip_width(probability: np.ndarray, tip: tuple[float, float], entry: tuple[float, float],
              params: ShaftWidthParams = DEFAULT_SHAFT_PARAMS, optics: Optics | None = None,
              content: np.ndarray | None = None) -> float | None:
    """The shaft's width (px of the square) extrapolated to the tip: shaft_line at s = 0
    (None where it is None); with `optics`, the width f D / Z it would have on the axis;
    `content`: the square's content area (shaft_widths)."""
    line = shaft_line(probability, tip, entry, params, optics, content)
    return None if line is None else line[0]


def width_disparity(width_px: float, baseline_m: float, diameter_m: float) -> float:
    """Disparity (px) of a shaft of diameter_m (m) that looks width_px wide (px of the same
    image), for a stereo baseline of baseline_m (m)."""
    if not (diameter_m > 0.0 and baseline_m > 0.0):
        raise ValueError(f"need a diameter and a baseline > 0, got {diameter_m}, {baseline_m}")
    return float(width_px) * baseline_m / diameter_m


def disparity_disagrees(disparity: float, expected: float, tolerance: float) -> bool:
    """Whether a stereo disparity lies more than `tolerance` (a log ratio: 0.3 is a factor of
    1.35) from the disparity a shaft's width implies."""
    if not (disparity > 0.0 and expected > 0.0):
        return True
    return abs(math.log(disparity / expected)) > tolerance


def window_offset(gray: np.ndarray, mask: np.ndarray, tip: tuple[float, float],
                  axis: tuple[float, float], min_fraction: float = 0.0) -> float | None:
    """How far behind the tip (px of `gray`, along `axis`) a masked NCC window measures: the
    mean of each pixel's distance behind `tip` along the unit `axis` (tip -> entry), weighted
    by its squared horizontal gradient, over the window's tool pixels and a 1 px rim (the
    pixels stereo.match_disparity's masked template counts where they fill at least
    `min_fraction` of the window; below that it matches the whole window, and so this gives
    None).

    Args:
        gray: the window of the left view (grey (H, W) or (H, W, 1), or BGR), px.
        mask: the tool mask of the same window (bool).
        tip: the tip in the window's px; axis: unit vector from the tip towards the entry.

    Returns None where the window has no tool pixel, too few, or no horizontal gradient on
    them.
    """
    g = np.asarray(gray)
    g = stereo.gray(g[..., 0] if g.ndim == 3 and g.shape[2] == 1 else g)
    m = np.asarray(mask, bool)
    if g.shape[:2] != m.shape:
        raise ValueError(f"window {g.shape[:2]} and mask {m.shape} differ in shape")
    if not m.any():
        return None
    counted = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if counted.sum() < min_fraction * counted.size:
        return None
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    ys, xs = np.nonzero(counted)
    weight = gx[ys, xs].astype(float) ** 2
    total = float(weight.sum())
    if not total > 0.0:
        return None
    behind = (xs - tip[0]) * axis[0] + (ys - tip[1]) * axis[1]
    return float(np.sum(weight * behind) / total)


def disparity_at_tip(disparity: float, line: tuple[float, float], offset_px: float,
                     tolerance: float = DEFAULT_TOLERANCE) -> float:
    """The disparity at the tip of one measured `offset_px` behind it (px of the square, as
    `line`, shaft_line's (width at the tip, slope)): disparity / (1 + slope / width *
    offset_px). A correction larger than `tolerance` (a log ratio, the check's) is not
    trusted (the line is then not the shaft's): the disparity is returned as it is."""
    width, slope = line
    if not width > 0.0:
        return float(disparity)
    factor = 1.0 + slope / width * offset_px
    if not (factor > 0.0 and abs(math.log(factor)) <= tolerance):
        return float(disparity)
    return float(disparity) / factor
