"""Pictures of a localization: the paper's Fig. 3 style overlay on the frame or the mask."""

from __future__ import annotations

import cv2
import numpy as np

from endo_drake.vision.tooltips import Localization

__all__ = ["SIDE_COLORS", "draw_localization"]

#: BGR colours of the instruments (the paper: right green, left yellow).
SIDE_COLORS = {"right": (60, 200, 60), "left": (0, 220, 255)}


def draw_localization(result: Localization, image: np.ndarray | None = None,
                      truth: list[tuple[float, float]] | None = None) -> np.ndarray:
    """BGR uint8 picture: frame (or mask) dimmed, tool mask tinted, skeleton graph edges in
    pink with its nodes, entries as squares and tips as discs in the side colours, true tips
    (if given) as white crosses. Scales marks with the image size."""
    h, w = result.mask.shape
    if image is None:
        base = np.full((h, w, 3), 30, np.uint8)
    else:
        img = np.asarray(image)
        base = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
        base = (0.6 * base).astype(np.uint8)
    out = base.copy()
    out[result.mask] = (0.5 * out[result.mask] + [80, 80, 80]).astype(np.uint8)
    s = max(1, round(min(h, w) / 256))
    for e in result.graph.edges.values():
        pts = np.round(e.path).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, (180, 105, 255), s)
    for p in result.graph.pos.values():
        cv2.circle(out, (round(p[0]), round(p[1])), 2 * s, (180, 105, 255), -1)
    for x, y in result.hidden_leaves:
        cv2.circle(out, (round(x), round(y)), 5 * s, (255, 0, 255), s)
    for inst in result.instruments:
        color = SIDE_COLORS[inst.side]
        ex, ey = round(inst.entry[0]), round(inst.entry[1])
        cv2.rectangle(out, (ex - 4 * s, ey - 4 * s), (ex + 4 * s, ey + 4 * s), color, -1)
        for x, y in inst.tips:
            cv2.circle(out, (round(x), round(y)), 4 * s, color, -1)
            cv2.line(out, (ex, ey), (round(x), round(y)), color, 1)
        cv2.putText(out, inst.side, (ex + 6 * s, ey), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * s, color, s)
    for x, y in truth or []:
        cv2.drawMarker(out, (round(x), round(y)), (255, 255, 255), cv2.MARKER_CROSS, 8 * s, s)
    return out
