"""The loop's perception on a recorded video: frames -> segmenter -> localizer -> stereo ->
tip EKF, frame by frame, as `endo-drake track` runs it (the paper: Fig. 3, "EKF for tooltip 3D
position reconstruction").

It is the loop's own code, not a second implementation: `FrameToMeasurement` (segmentation
area, U-Net at its input size, localization at that size, stereo at full resolution,
triangulation), `frame_to_measurement.tip_measurements` (one tip per side, the mean of its
jaws) and `estimation.EstimatorState` (one TipEKF per side) step once per frame, the camera
taken as still (a recording has no robot state).

Pixels are those of the input frame (of each rectified view at full resolution for
interleaved grabs); 3D points are in the left camera frame {c} (OpenCV axes: x right, y
down, z forward), metres. Pure numpy/OpenCV/torch; no Drake.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from endo_drake.estimation import SIDES, EstimatorState, TipEKF
from endo_drake.vision.frame_to_measurement import (
    NOISE_STATUS,
    FrameToMeasurement,
    InterleavedViews,
    RectifiedPair,
    StereoIntrinsics,
    tip_measurements,
)
from endo_drake.vision.frames import IMAGE_SUFFIXES, FrameSourceError, image_paths
from endo_drake.vision.metrics import merge_close_tips
from endo_drake.vision.overlay import SIDE_COLORS
from endo_drake.vision.preprocess import InterleavedRectifier, StereoCalibration

__all__ = [
    "CLOSED_JAWS_FRACTION",
    "FrameRecord",
    "StereoSource",
    "TrackError",
    "Tracker",
    "first_frame",
    "interleaved_rectifier",
    "mask_folder",
    "open_frames",
    "parse_rectified",
    "run_track",
]

#: jaw tips of one instrument closer than this fraction of the frame width are one tip
#: (closed jaws; the loop's MERGE_FRACTION)
CLOSED_JAWS_FRACTION = 0.025


class TrackError(ValueError):
    """Input that cannot be tracked (names the file, the frame or the option)."""


# -- frame sources ---------------------------------------------------------------------------

@dataclasses.dataclass
class _Frame:
    source: str  # file name, or "video.avi:k"
    image: np.ndarray | None
    error: str = ""


class _FrameReader:
    """The frames of a video, a folder or a quoted glob of images (sorted by name), or one
    image; an image that cannot be read is a frame with an error, not the end."""

    def __init__(self, spec: str) -> None:
        self.spec = str(spec)
        p = Path(self.spec)
        self.paths = image_paths(self.spec)
        if self.paths is not None:
            if not self.paths:
                raise FrameSourceError(f"{self.spec}: no images ({', '.join(IMAGE_SUFFIXES)}) "
                                       "found")
            self.count: int | None = len(self.paths)
            return
        if not p.is_file():
            raise FrameSourceError(f"{self.spec}: no such file, folder or glob")
        cap = cv2.VideoCapture(self.spec)
        if not cap.isOpened():
            raise FrameSourceError(f"{self.spec}: not an image or a video OpenCV can read")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        cap.release()
        self.count = n if n > 0 else None

    @property
    def video_fps(self) -> float | None:
        """The frame rate a video file states (None for images or when it does not)."""
        fps = getattr(self, "fps", 0.0)
        return fps if fps and math.isfinite(fps) and fps > 0 else None

    def __iter__(self) -> Iterator[_Frame]:
        if self.paths is not None:
            for q in self.paths:
                img = cv2.imread(str(q), cv2.IMREAD_COLOR)
                yield _Frame(q.name, img, "" if img is not None else
                             f"unreadable image {q}")
            return
        cap = cv2.VideoCapture(self.spec)
        name, k = Path(self.spec).name, 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                yield _Frame(f"{name}:{k}", frame)
                k += 1
        finally:
            cap.release()
        if k == 0:
            raise FrameSourceError(f"{self.spec}: the video has no frames OpenCV can decode")


@dataclasses.dataclass
class StereoFrame:
    """One frame to track: the left view (rectified, or a raw interleaved grab), the right
    view or None, and what went wrong reading it ("" when nothing did)."""

    index: int
    source: str
    left: np.ndarray | None
    right: np.ndarray | None = None
    error: str = ""


class StereoSource:
    """Frames of LEFT (and RIGHT), or of one row-interleaved video.

    Raises (at construction):
        TrackError / FrameSourceError: nothing readable there, or a right source whose frame
            count (when both say) differs from the left's.
    """

    def __init__(self, left: str, right: str | None = None, interleaved: bool = False
                 ) -> None:
        if interleaved and right is not None:
            raise TrackError("--interleaved takes one video of row-interleaved grabs; "
                             "give no RIGHT")
        self.left, self.right = _FrameReader(left), (_FrameReader(right) if right else None)
        self.interleaved = interleaved
        self.count = self.left.count
        if self.right is not None and self.left.count and self.right.count and \
                self.right.count < self.left.count:
            raise TrackError(f"{right}: {self.right.count} frames, fewer than the "
                             f"{self.left.count} of {left}")

    @property
    def fps(self) -> float | None:
        return self.left.video_fps

    def __iter__(self) -> Iterator[StereoFrame]:
        rights = iter(self.right) if self.right is not None else None
        for k, f in enumerate(self.left):
            frame = StereoFrame(k, f.source, f.image, None, f.error)
            if rights is not None:
                r = next(rights, None)
                if r is None:
                    raise TrackError(f"{self.right.spec}: ends at frame {k} ({f.source}), "
                                     f"before {self.left.spec}")
                frame.right = r.image
                if r.error and not frame.error:
                    frame.error = r.error
                frame.source = f"{f.source}|{r.source}"
            yield frame


def open_frames(left: str, right: str | None = None, interleaved: bool = False
                ) -> StereoSource:
    """The frames `endo-drake track` reads (see StereoSource)."""
    return StereoSource(left, right, interleaved)


def first_frame(source: StereoSource) -> np.ndarray:
    """The first readable left frame (for sizes).

    Raises:
        TrackError: no frame of the source can be read.
    """
    for frame in source.left:
        if frame.image is not None:
            return frame.image
    raise TrackError(f"{source.left.spec}: no readable frame")


def interleaved_rectifier(shape: tuple[int, ...], calibration: StereoCalibration | None
                          ) -> InterleavedRectifier:
    """The rectifier of row-interleaved grabs of `shape` (rows, columns, ...): each view is
    the calibration's image size (None: the grab's width and height, rectified already).

    Raises:
        TrackError: the calibration does not fit the grabs.
    """
    rows, cols = int(shape[0]), int(shape[1])
    size = (cols, rows) if calibration is None else tuple(int(v) for v in
                                                          calibration.image_size)
    if size[0] != cols:
        raise TrackError(f"the calibration is for {size[0]}x{size[1]} views; the interleaved "
                         f"grabs are {cols} px wide ({cols}x{rows})")
    return InterleavedRectifier(calibration, size, (rows + 1) // 2)


def parse_rectified(text: str) -> StereoIntrinsics:
    """--rectified FX,FY,CX,CY,BASELINE_M -> StereoIntrinsics (px, m).

    Raises:
        TrackError: not five numbers, or fx, fy, baseline not > 0.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 5 or not all(math.isfinite(v) for v in values):
        raise TrackError(f"--rectified must be FX,FY,CX,CY,BASELINE_M (five numbers), got "
                         f"{text!r}")
    fx, fy, cx, cy, b = values
    if fx <= 0 or fy <= 0 or b <= 0:
        raise TrackError(f"--rectified: fx, fy and the baseline must be > 0, got {text!r}")
    return StereoIntrinsics(fx, fy, cx, cy, b)


# -- the tracker -----------------------------------------------------------------------------

@dataclasses.dataclass
class FrameRecord:
    """What one frame gave (the tips.json entry) and what the overlay draws."""

    index: int
    source: str
    time_s: float
    status: str
    instruments: list[dict]
    estimates: dict[str, list[float] | None]
    timings_ms: dict[str, float]
    probability: np.ndarray | None = None  # the square's tool probability (for the overlay)
    crop: object | None = None
    view: np.ndarray | None = None  # the rectified left view the pixels refer to

    def to_json(self) -> dict:
        return {"index": self.index, "source": self.source, "time_s": round(self.time_s, 4),
                "status": self.status, "instruments": self.instruments,
                "estimates": self.estimates}


def _r(v: float, n: int = 2) -> float:
    return round(float(v), n)


class Tracker:
    """Frames -> FrameRecords, the loop's perception path.

    Args:
        segmenter: a `segmentation.Segmenter` (with `masks`, only its input size is used).
        intrinsics: the rectified left camera and baseline (None: no 3D, no EKF).
        rectifier: for raw interleaved grabs (None: rectified views).
        calibration: rectifies separate left/right views (None: they are rectified already).
        fps: frame rate of the recording, for time_s and the EKF's step.
        make_filter: dt -> TipEKF (default: the default scenario's estimation section).
        masks: frame -> its true tool mask (bool, the left view's size; e.g. `mask_folder`)
            in place of the segmenter, as the loop's true-mask runs do: what the localizer,
            stereo and EKF make of perfect masks. The lost-jaws rule is off (such masks
            have the jaws). Not for interleaved grabs.
        shaft_diameter_m: the instruments' shaft diameter (m): stereo disparities the
            shafts' apparent width contradicts are refused (FrameToMeasurement's
            shaft_diameter_m; None: no check).
        complete_masks: grow the segmenter's mask into the pixels beside it of its colour
            (FrameToMeasurement's complete_masks, on as in the default scenario; never
            with true masks).
    """

    def __init__(self, segmenter, intrinsics: StereoIntrinsics | None = None,
                 rectifier: InterleavedRectifier | None = None,
                 calibration: StereoCalibration | None = None, fps: float = 25.0,
                 make_filter: Callable[[float], TipEKF] | None = None,
                 masks: Callable[[StereoFrame], np.ndarray] | None = None,
                 shaft_diameter_m: float | None = None,
                 complete_masks: bool = True) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise TrackError(f"--fps must be > 0, got {fps}")
        if masks is not None and (rectifier is not None or calibration is not None):
            raise TrackError("true masks need views that are rectified already (the masks' "
                             "pixels), not interleaved grabs or a --calibration")
        self.fps, self.intrinsics = float(fps), intrinsics
        self.calibration, self.rectifier, self.masks = calibration, rectifier, masks
        self.f2m = FrameToMeasurement(segmenter, None, intrinsics, rectifier,
                                      size=segmenter.model.config.input_size,
                                      shaft_diameter_m=shaft_diameter_m,
                                      complete_masks=complete_masks and masks is None)
        if masks is not None:
            self.f2m.extend_jaws = False
        self.estimator = None
        if intrinsics is not None:
            if make_filter is None:
                from endo_drake.scenario import EstimationConfig
                config = EstimationConfig()

                def make_filter(dt: float) -> TipEKF:
                    k = intrinsics
                    return config.tip_filter(k.fx, k.fy, k.cx, k.cy, k.baseline, dt)
            self.estimator = EstimatorState({s: make_filter(1.0 / self.fps) for s in SIDES})
        self._shape: tuple[int, int] | None = None

    def _views(self, frame: StereoFrame):
        """(views, left square inputs, the rectified left view or None for interleaved grabs)
        of a frame, checking its right view and calibration."""
        if self.rectifier is not None:
            return InterleavedViews(frame.left, self.rectifier), \
                self.f2m.interleaved_square(frame.left), None
        left, right = frame.left, frame.right
        if right is not None and right.shape != left.shape:
            raise TrackError(f"right view {right.shape[1]}x{right.shape[0]} differs from the "
                             f"left {left.shape[1]}x{left.shape[0]}")
        if self.calibration is not None:
            w, h = self.calibration.image_size
            if (left.shape[1], left.shape[0]) != (int(w), int(h)):
                raise TrackError(f"the calibration is for {w}x{h} frames, this one is "
                                 f"{left.shape[1]}x{left.shape[0]}")
            if right is not None:
                left, right = self.calibration.rectify(left, right)
        return RectifiedPair(left, right), self.f2m.left_square(left), left

    def step(self, frame: StereoFrame) -> FrameRecord:
        """Track one frame. Never raises on the frame's content: a frame that cannot be
        processed gets a status saying why, and the EKF only predicts over it."""
        t = frame.index / self.fps
        timings: dict[str, float] = {}
        instruments, status, square, shape, view = [], "ok", None, None, None
        measurements: dict[str, np.ndarray | None] = {}
        try:
            if frame.error:
                raise TrackError(frame.error)
            img = np.asarray(frame.left)
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise TrackError(f"not a BGR uint8 frame (shape {img.shape}, {img.dtype})")
            if self._shape is None:
                self._shape = img.shape[:2]
            elif img.shape[:2] != self._shape:
                raise TrackError(f"frame is {img.shape[1]}x{img.shape[0]}, the video's first "
                                 f"was {self._shape[1]}x{self._shape[0]}")
            t0 = time.perf_counter()
            views, (sq_img, crop, disc), view = self._views(frame)
            if self.masks is None:
                square = self.f2m.segment(sq_img, crop, disc)
            else:
                mask = np.asarray(self.masks(frame), bool)
                if mask.shape != view.shape[:2]:
                    raise TrackError(f"frame {frame.index}: mask {mask.shape[1]}x"
                                     f"{mask.shape[0]} for a frame of {view.shape[1]}x"
                                     f"{view.shape[0]}")
                square = self.f2m.square_of_mask(view, mask, crop, disc)
            t1 = time.perf_counter()
            result = self.f2m.localize(views, square)
            t2 = time.perf_counter()
            timings = {"segmentation": 1e3 * (t1 - t0), "localization": 1e3 * (t2 - t1)}
            shape = views.shape
            radius = CLOSED_JAWS_FRACTION * shape[1]
            for inst in result.instruments:
                tips = [m for m in result.tips if m.side == inst.side and m.xy in inst.tips]
                xyz = [m.position_m for m in tips]
                groups = merge_close_tips([m.xy for m in tips], radius)
                xyz_out = None
                if tips and all(p is not None for p in xyz):
                    xyz_out = []
                    for g in groups:  # the mean 3D point of the jaws merged into g
                        near = [p for m, p in zip(tips, xyz, strict=True)
                                if math.hypot(m.xy[0] - g[0], m.xy[1] - g[1]) < radius]
                        xyz_out.append([_r(v, 5) for v in np.mean(near, axis=0)])
                instruments.append({
                    "side": inst.side, "tips": [[_r(x), _r(y)] for x, y in groups],
                    "tips_xyz_m": xyz_out, "entry": [_r(inst.entry[0]), _r(inst.entry[1])]})
            m = tip_measurements(result, t, frame.index, shape)
            status = m.status
            measurements = {tool.side: tool.observation for tool in m.tools}
        except Exception as e:  # one bad frame never stops the run
            status = str(e) if isinstance(e, TrackError) else f"{type(e).__name__}: {e}"
        estimates: dict[str, list[float] | None] = {s: None for s in SIDES}
        if self.estimator is not None:
            t3 = time.perf_counter()
            self.estimator.step(np.zeros(6), None, frame.index if status == "ok" else -1,
                                measurements)
            if timings:
                timings["ekf"] = 1e3 * (time.perf_counter() - t3)
            for side, e in self.estimator.estimates().items():
                if e is not None and e[1] <= self.estimator.filters[side].max_gap:
                    estimates[side] = [_r(v, 5) for v in e[0]]
        return FrameRecord(frame.index, frame.source, t, status, instruments, estimates,
                           timings, None if square is None else square.probability,
                           None if square is None else square.crop, view)


def mask_folder(folder: str | Path) -> Callable[[StereoFrame], np.ndarray]:
    """Frame -> its tool mask from `folder`/NNNN.png (the frame's index, 4 digits; tool =
    label > 0), the EndoVis'15 layout (`masks/` beside `video.avi`). A missing or unreadable
    mask raises TrackError naming the file (the frame's status; the run goes on)."""
    root = Path(folder)
    if not root.is_dir():
        raise TrackError(f"{root}: no masks folder")
    if not any(p.stem.isdigit() for p in root.glob("*.png")):
        raise TrackError(f"{root}: no masks named by frame number (NNNN.png)")

    def read(frame: StereoFrame) -> np.ndarray:
        path = root / f"{frame.index:04d}.png"
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise TrackError(f"{path}: no readable mask for frame {frame.index}")
        h, w = np.shape(frame.left)[:2]
        if mask.shape != (h, w):
            raise TrackError(f"{path}: mask {mask.shape[1]}x{mask.shape[0]} for frame "
                             f"{frame.index} of {w}x{h}")
        return mask > 0
    return read


# -- overlay ---------------------------------------------------------------------------------

def draw_track(image: np.ndarray, record: FrameRecord,
               intrinsics: StereoIntrinsics | None = None) -> np.ndarray:
    """The frame with the tool mask tinted, entries (squares), tips (discs) with their depth,
    side labels, the EKF estimate (ring) and the status; marks scale with the frame."""
    out = np.ascontiguousarray(image[..., :3]).copy()
    h, w = out.shape[:2]
    s = max(1, round(w / 640))
    if record.probability is not None and record.crop is not None:
        p = record.crop.to_frame(record.probability, (h, w)) > 0.5
        tint = out.copy()
        tint[p] = (0.45 * tint[p] + [140, 60, 0]).astype(np.uint8)
        out = tint
    font = cv2.FONT_HERSHEY_SIMPLEX
    for inst in record.instruments:
        color = SIDE_COLORS[inst["side"]]
        ex, ey = (round(v) for v in inst["entry"])
        cv2.rectangle(out, (ex - 5 * s, ey - 5 * s), (ex + 5 * s, ey + 5 * s), color, -1)
        cv2.putText(out, inst["side"], (min(max(ex + 8 * s, 0), w - 50 * s),
                                        min(max(ey, 14 * s), h - 4 * s)),
                    font, 0.5 * s, color, s, cv2.LINE_AA)
        for k, (x, y) in enumerate(inst["tips"]):
            cv2.line(out, (ex, ey), (round(x), round(y)), color, s, cv2.LINE_AA)
            cv2.circle(out, (round(x), round(y)), 5 * s, color, -1, cv2.LINE_AA)
            cv2.circle(out, (round(x), round(y)), 5 * s, (0, 0, 0), 1, cv2.LINE_AA)
            if inst["tips_xyz_m"] is not None:
                z = inst["tips_xyz_m"][k][2]
                cv2.putText(out, f"{100 * z:.1f} cm", (round(x) + 7 * s, round(y) - 7 * s),
                            font, 0.45 * s, color, s, cv2.LINE_AA)
    if intrinsics is not None:
        k = intrinsics
        for side, e in record.estimates.items():
            if e is None or e[2] <= 0:
                continue
            u, v = k.fx * e[0] / e[2] + k.cx, k.fy * e[1] / e[2] + k.cy
            if 0 <= u < w and 0 <= v < h:
                cv2.circle(out, (round(u), round(v)), 10 * s, SIDE_COLORS[side], s + 1,
                           cv2.LINE_AA)
    text = f"{record.index}  {record.time_s:.2f} s  {record.status}"
    cv2.putText(out, text[:80], (6 * s, h - 8 * s), font, 0.5 * s, (0, 0, 0), 3 * s,
                cv2.LINE_AA)
    cv2.putText(out, text[:80], (6 * s, h - 8 * s), font, 0.5 * s, (255, 255, 255), s,
                cv2.LINE_AA)
    return out


def _video_writer(folder: Path, size: tuple[int, int], fps: float
                  ) -> tuple[cv2.VideoWriter, Path]:
    """An MP4 (mp4v) writer, or MJPG .avi where OpenCV has no MP4 encoder."""
    for name, codec in (("overlay.mp4", "mp4v"), ("overlay.avi", "MJPG")):
        path = folder / name
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size)
        if writer.isOpened():
            return writer, path
        writer.release()
        path.unlink(missing_ok=True)
    raise TrackError(f"{folder}: OpenCV can write neither MP4 nor MJPG video here")


# -- the whole run ---------------------------------------------------------------------------

#: the statuses of frames that were tracked (with or without tips); others failed
_NOT_FAILED = ("ok", "no tips", NOISE_STATUS)


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None}
    return {"median": round(float(np.median(values)), 3),
            "p90": round(float(np.percentile(values, 90)), 3)}


def summarize(records: list[FrameRecord], wall_s: float) -> dict:
    """Frames, statuses, detections per side and stage timings (ms, median and p90)."""
    statuses: dict[str, int] = {}
    for r in records:
        key = r.status if r.status in _NOT_FAILED else "failed"
        statuses[key] = statuses.get(key, 0) + 1
    per_side = {s: sum(any(i["side"] == s for i in r.instruments) for r in records)
                for s in SIDES}
    with_3d = sum(any(i["tips_xyz_m"] is not None for i in r.instruments) for r in records)
    stages = ("segmentation", "localization", "ekf")
    timing = {s: _stats([r.timings_ms[s] for r in records if s in r.timings_ms])
              for s in stages}
    totals = [sum(r.timings_ms.values()) for r in records if r.timings_ms]
    timing["total"] = _stats(totals)
    failed = [{"index": r.index, "source": r.source, "status": r.status} for r in records
              if r.status not in _NOT_FAILED]
    return {"frames": len(records), "status": statuses,
            "frames_with_tips": statuses.get("ok", 0), "detections": per_side,
            "frames_with_3d": with_3d, "timings_ms": timing,
            "wall_s": round(wall_s, 3),
            "frames_per_s": round(len(records) / wall_s, 2) if wall_s > 0 else None,
            "failed_frames": failed}


def summary_text(summary: dict, inputs: dict) -> str:
    """summary.txt: what ran on what, and what came out."""
    lines = [f"endo-drake track: {inputs['left']}"
             + (f" + {inputs['right']}" if inputs.get("right") else "")
             + (" (interleaved)" if inputs.get("interleaved") else ""),
             f"weights: {inputs['weights']}",
             f"frames: {summary['frames']} ({summary['frames_with_tips']} with tips, "
             f"{summary['status'].get('no tips', 0)} without, "
             f"{summary['status'].get(NOISE_STATUS, 0)} with a mask of noise, "
             f"{summary['status'].get('failed', 0)} failed)",
             f"detections: left {summary['detections']['left']}, "
             f"right {summary['detections']['right']}; frames with 3D tips: "
             f"{summary['frames_with_3d']}",
             "stage timings, ms (median / p90):"]
    for stage, t in summary["timings_ms"].items():
        if t["median"] is not None:
            lines.append(f"  {stage:13s} {t['median']:8.2f} / {t['p90']:.2f}")
    fps = summary["frames_per_s"]
    lines.append(f"wall: {summary['wall_s']:.1f} s"
                 + (f" ({fps:.1f} frames/s, reading and writing included)" if fps else ""))
    for f in summary["failed_frames"][:20]:
        lines.append(f"failed frame {f['index']} ({f['source']}): {f['status']}")
    if len(summary["failed_frames"]) > 20:
        lines.append(f"... {len(summary['failed_frames']) - 20} more failed frames in tips.json")
    return "\n".join(lines) + "\n"


def run_track(source: StereoSource, tracker: Tracker, out: str | Path, overlay: bool = True,
              every: int = 1, progress: Callable[[int, int | None, FrameRecord], None] | None
              = None, inputs: dict | None = None) -> dict:
    """Track every `every`-th frame of `source` into `out`: tips.json, overlay.mp4 (or .avi;
    unless overlay is False) and summary.txt. Returns the summary.

    Raises:
        TrackError: `every` < 1, the right source ends before the left, or no frame at all.
    """
    if every < 1:
        raise TrackError(f"--every must be >= 1, got {every}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer, video_path, records = None, None, []
    total = None if source.count is None else -(-source.count // every)
    start = time.perf_counter()
    try:
        for frame in source:
            if frame.index % every:
                continue
            record = tracker.step(frame)
            records.append(record)
            if overlay and frame.left is not None and frame.left.ndim == 3:
                image = record.view if record.view is not None else frame.left
                if tracker.rectifier is not None:
                    image = tracker.rectifier.window(frame.left, 0, 0, 0,
                                                     *tracker.rectifier.full_size)
                if writer is None:
                    writer, video_path = _video_writer(out, (image.shape[1], image.shape[0]),
                                                       tracker.fps / every)
                    overlay_size = image.shape[:2]
                if image.shape[:2] == overlay_size:
                    writer.write(draw_track(image, record, tracker.intrinsics))
            record.probability = record.crop = record.view = None  # flat memory
            if progress is not None:
                progress(len(records), total, record)
    finally:
        if writer is not None:
            writer.release()
    wall = time.perf_counter() - start
    if not records:
        raise TrackError(f"{source.left.spec}: no frames")
    summary = summarize(records, wall)
    info = dict(inputs or {})
    (out / "tips.json").write_text(json.dumps({
        "inputs": info, "fps": tracker.fps, "every": every,
        "frames": [r.to_json() for r in records], "summary": summary}, indent=1) + "\n")
    info.setdefault("left", source.left.spec)
    info.setdefault("weights", "?")
    (out / "summary.txt").write_text(summary_text(summary, info))
    summary["overlay"] = None if video_path is None else str(video_path)
    return summary
