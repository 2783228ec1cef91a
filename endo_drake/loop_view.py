"""The run's endoscope view with what the loop saw and believed drawn over it: the video of
`endo-drake simulate` (view.webm in its index.html).

Each captured frame (systems.view_recorder keeps them) is drawn with the segmenter's tool
mask (tinted), the tips the localizer measured in it (discs in the side colours), the image
zones A (green ring), B (orange ring) and C (outside), the EKF's estimate of each tool at the
frame's capture time (rings), the tracked point's estimate (a thick ring) and its true
position (a white cross), and a line of text: time, mode, the tracked point's image zone.
Pixels: the full-resolution frame's, scaled to the stored image. Pure numpy/OpenCV.
"""

from __future__ import annotations

import bisect
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from endo_drake.report import MeasurementRecord, RunLog, Sample, tracked_truth
from endo_drake.signals import SIDES, tip_estimate
from endo_drake.supervision import (
    SupervisorConfig,
    Target,
    image_radius_fraction,
    image_zone,
)
from endo_drake.vision.overlay import SIDE_COLORS
from endo_drake.vision.preprocess import CropTransform

__all__ = ["View", "draw_view", "write_view_video"]

ZONE_COLORS = {"A": (80, 200, 80), "B": (0, 165, 255), "C": (60, 60, 230)}


@dataclasses.dataclass(frozen=True)
class View:
    """One captured frame as kept for the video: its index and capture time (s), the left
    image (JPEG bytes, scaled down), the full-resolution frame's (h, w), the tool
    probability (uint8, 0-255) of the content square at the localization size with its crop
    (or of the whole frame, crop None), and the segmenter's status."""

    index: int
    time: float
    jpeg: bytes
    frame_shape: tuple[int, int]
    probability: np.ndarray | None
    crop: CropTransform | None
    status: str

    def image(self) -> np.ndarray:
        """The stored left image, BGR uint8."""
        return cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)


def _estimates(sample: Sample, max_gap_s: float) -> dict[str, np.ndarray]:
    """{side: s^c (m)} of the EKF's estimates that are not stale."""
    out = {}
    for side in SIDES:
        s, age = tip_estimate(sample.estimates, side)
        if age < max_gap_s and s[2] > 0.0 and np.isfinite(s).all():
            out[side] = np.asarray(s, float)
    return out


def draw_view(view: View, measurement: MeasurementRecord | None, sample: Sample | None,
              config: SupervisorConfig, intrinsics: tuple[float, float, float, float],
              max_gap_s: float) -> np.ndarray:
    """The frame with the overlay (module docstring), BGR uint8 at the stored image's size.

    Args:
        measurement: the localizer's measurement of this frame (None: none arrived).
        sample: the loop at the frame's capture time (None: no sample).
        intrinsics: (fx, fy, cx, cy) of the full-resolution frame, px.
        max_gap_s: estimates older than this are not drawn (estimation.max_gap_s).
    """
    image = view.image()
    h, w = image.shape[:2]
    full_h, full_w = view.frame_shape
    k = w / full_w  # stored pixels per frame pixel
    fx, fy, cx, cy = intrinsics
    out = (0.85 * image).astype(np.uint8)
    if view.probability is not None:
        if view.crop is not None:
            full = view.crop.to_frame(view.probability.astype(np.float32) / 255.0,
                                      (full_h, full_w))
            mask = cv2.resize(full, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
        else:
            mask = cv2.resize(view.probability, (w, h), interpolation=cv2.INTER_NEAREST) > 127
        out[mask] = (0.45 * out[mask] + [140, 60, 150]).astype(np.uint8)
    s = max(1, round(w / 480))
    centre = (round(cx * k), round(cy * k))
    r_px = fx * config.image_radius * k
    for frac, zone in ((config.image_target_fraction, "A"),
                       (config.image_target_fraction + config.image_transition_fraction, "B")):
        cv2.circle(out, centre, round(frac * r_px), ZONE_COLORS[zone], s, cv2.LINE_AA)

    def pixel(p: np.ndarray) -> tuple[int, int]:
        return (round((fx * p[0] / p[2] + cx) * k), round((fy * p[1] / p[2] + cy) * k))

    if measurement is not None:
        for side, (x, y) in measurement.tips:
            cv2.circle(out, (round(x * k), round(y * k)), 3 * s, SIDE_COLORS[side], -1,
                       cv2.LINE_AA)
    text = f"t {view.time:5.2f} s"
    if sample is not None:
        estimates = _estimates(sample, max_gap_s)
        for side, p in estimates.items():
            cv2.circle(out, pixel(p), 6 * s, SIDE_COLORS[side], s, cv2.LINE_AA)
        # the point the supervisor acted on (what the report scores), not one re-formed here
        tracked = sample.tracked_s
        zone = "-"
        if tracked is not None and tracked[2] > 0.0 and np.isfinite(tracked).all():
            cv2.circle(out, pixel(tracked), 9 * s, (255, 255, 255), 2 * s, cv2.LINE_AA)
            zone = image_zone(image_radius_fraction(tracked, config.image_radius),
                              config.image_target_fraction,
                              config.image_transition_fraction).value
        truth = tracked_truth(sample)
        if truth is not None and truth[2] > 0.0:
            cv2.drawMarker(out, pixel(truth), (255, 255, 255), cv2.MARKER_CROSS, 12 * s, s,
                           cv2.LINE_AA)
        target = sample.target.value if isinstance(sample.target, Target) else str(sample.target)
        text += f"  {sample.mode}  tracking {target}  zone {zone}"
    if view.status != "ok":
        text += f"  [{view.status}]"
    cv2.putText(out, text, (6 * s, h - 8 * s), cv2.FONT_HERSHEY_SIMPLEX, 0.42 * s,
                (255, 255, 255), s, cv2.LINE_AA)
    return out


def write_view_video(views: list[View], run_log: RunLog, config: SupervisorConfig,
                     intrinsics: tuple[float, float, float, float], path: str | Path,
                     fps: float, max_gap_s: float) -> Path | None:
    """Draw every view (draw_view) into a video: WebM (VP8, which browsers play) at `path`
    (its suffix becomes .webm), or Motion-JPEG .avi where no VP8 encoder is available.
    Returns the file written (None without views)."""
    if not views:
        return None
    by_frame = {m.frame: m for m in run_log.measurements}
    times = [s.t for s in run_log.samples]
    first = views[0].image()
    size = (first.shape[1], first.shape[0])
    out = Path(path).with_suffix(".webm")
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"VP80"), fps, size)
    if not writer.isOpened():
        out = out.with_suffix(".avi")
        writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    try:
        for view in views:
            sample = None
            if times:
                i = min(bisect.bisect_left(times, view.time), len(times) - 1)
                if i > 0 and abs(times[i - 1] - view.time) < abs(times[i] - view.time):
                    i -= 1
                sample = run_log.samples[i]
            frame = draw_view(view, by_frame.get(view.index), sample, config, intrinsics,
                              max_gap_s)
            if frame.shape[1::-1] != size:
                frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
            writer.write(frame)
    finally:
        writer.release()
    return out
