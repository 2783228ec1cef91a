"""Synthetic tool masks with known tips, for tests and for measuring the localizer.

A tool is a shaft from outside the view to a wrist, then two jaws (open) or one (closed). All
sizes scale with the image. Points are (x, y) = (column, row).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from endo_drake.vision.content import content_from_circle

__all__ = ["SyntheticScene", "SyntheticTool", "draw_tool", "random_scene"]


@dataclasses.dataclass(frozen=True)
class SyntheticTool:
    """A drawn tool: where it enters, its wrist, width and jaws, and its true tips."""

    side: str
    entry: tuple[float, float]
    wrist: tuple[float, float]
    shaft_width: float
    jaw_length: float
    jaw_width: float
    opening: float  # rad; 0: closed jaws (one tip)
    tips: tuple[tuple[float, float], ...] = ()


@dataclasses.dataclass
class SyntheticScene:
    """A mask (uint8 0/1), its content area (bool) and the tools in it."""

    mask: np.ndarray
    content: np.ndarray
    tools: list[SyntheticTool]


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0])), int(round(p[1]))


def draw_tool(mask: np.ndarray, side: str, entry: tuple[float, float],
              wrist: tuple[float, float], shaft_width: float, jaw_length: float,
              jaw_width: float, opening: float) -> SyntheticTool:
    """Draw a tool into `mask` (uint8, in place); returns it with its true tips."""
    e, wr = np.asarray(entry, float), np.asarray(wrist, float)
    d = wr - e
    d /= max(np.linalg.norm(d), 1e-9)
    start = e - d * 4 * shaft_width  # the shaft comes from outside the view
    cv2.line(mask, _pt(start), _pt(wr), 1, max(1, int(round(shaft_width))))
    tips = []
    angles = (0.0,) if opening <= 0.0 else (opening / 2.0, -opening / 2.0)
    width = jaw_width * (1.6 if opening <= 0.0 else 1.0)
    for a in angles:
        c, s = np.cos(a), np.sin(a)
        jd = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        end = wr + jd * jaw_length
        cv2.line(mask, _pt(wr), _pt(end), 1, max(1, int(round(width))))
        tips.append(tuple(end + jd * width / 2.0))
    return SyntheticTool(side, tuple(e), tuple(wr), shaft_width, jaw_length, jaw_width,
                         opening, tuple(tips))


def random_scene(rng: np.random.Generator, size: tuple[int, int] = (256, 256),
                 n_tools: int | None = None, cut_circle: bool | None = None,
                 crossing: bool = False) -> SyntheticScene:
    """A random content disc (whole or cut by the frame) with 0-2 tools entering from the left
    and the right part of its border. `crossing` points the tools across each other."""
    h, w = size
    if cut_circle is None:
        cut_circle = bool(rng.random() < 0.5)
    scale = min(h, w)
    r = (rng.uniform(0.55, 0.62) if cut_circle else rng.uniform(0.44, 0.49)) * scale
    cx = w / 2 + rng.uniform(-0.03, 0.03) * scale
    cy = h / 2 + rng.uniform(-0.03, 0.03) * scale
    content = content_from_circle((h, w), cx, cy, r).mask
    n = int(rng.integers(0, 3)) if n_tools is None else n_tools
    mask = np.zeros((h, w), np.uint8)
    tools = []
    if n == 1:
        sides = ["right"] if rng.random() < 0.5 else ["left"]
    else:
        sides = ["left", "right"][:n]
    for side in sides:
        base = np.pi if side == "left" else 0.0
        ang = base + rng.uniform(-0.6, 0.6)
        border = np.array([cx + r * np.cos(ang), cy + r * np.sin(ang)])
        # entry on the visible border (the frame's edge where the circle leaves the frame)
        border = np.clip(border, [0, 0], [w - 1, h - 1])
        target_x = cx + (0.15 if side == "left" else -0.15) * r * (2.5 if crossing else 1.0)
        target = np.array([target_x, cy + rng.uniform(-0.3, 0.3) * r])
        reach = rng.uniform(0.45, 0.8)
        wrist = border + reach * (target - border)
        shaft = rng.uniform(0.05, 0.09) * scale
        jaw_len = rng.uniform(0.07, 0.12) * scale
        opening = 0.0 if rng.random() < 0.4 else rng.uniform(0.5, 1.0)
        tool = draw_tool(mask, side, tuple(border), tuple(wrist), shaft, jaw_len,
                         shaft * rng.uniform(0.35, 0.5), opening)
        tools.append(tool)
    mask &= content.astype(np.uint8)
    return SyntheticScene(mask, content, tools)
