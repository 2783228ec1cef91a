"""Frames into the controller: replayed or live sources, and the modelled latency.

`FrameSource` plays a video file, an image folder or a V4L2 device (OpenCV) as the station's
`left_image` / `right_image` / `image_time` ports. `FrameLatency` samples those ports at the
measurement rate and releases each frame `delay` seconds after its capture (the paper: 230 ms
framegrabber + 110 ms pipeline = 340 ms, at 9 Hz), as a `StereoFrame` on its `frame` port.
Images inside the controller are BGR uint8 numpy arrays (OpenCV's order).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from endo_drake.measurement import DelayLine, StageTiming
from endo_drake.vision.preprocess import split_interleaved

__all__ = ["FrameLatency", "FrameReader", "FrameSource", "StereoFrame", "open_frames"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LAYOUTS = ("mono", "side-by-side", "interleaved")


@dataclasses.dataclass(frozen=True)
class StereoFrame:
    """One captured frame: index (0, 1, ...), capture time (s), left and right BGR images
    (right None for a mono source), why it is a frozen repeat of the frame before ("": it is
    not; FrameLatency) and, in a loop with true masks (systems.oracle.TrueMasks), the
    simulator's tool mask of the left image (bool, its size; else None)."""

    index: int
    time: float
    left: np.ndarray
    right: np.ndarray | None
    frozen: str = ""
    true_mask: np.ndarray | None = None

    def __deepcopy__(self, memo) -> StereoFrame:
        return self  # the images are never written to: no copy on Drake's state updates


class FrameReader:
    """Frames from a folder of images (sorted by name; stereo when it has left/ and right/
    subfolders), a video file, or a camera device ("device:N"), split by `layout`:
    "mono", "side-by-side" (left half | right half) or "interleaved" (left on even rows).

    Raises:
        FileNotFoundError / ValueError: the source does not exist, cannot be opened, or holds
            no frame; the message names it.
    """

    def __init__(self, source: str | Path, layout: str = "mono") -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        self.source, self.layout = str(source), layout
        self._files: list[Path] | None = None
        self._right_files: list[Path] | None = None
        self._capture = None
        self._next = 0
        text = str(source)
        if text.startswith("device:"):
            self._capture = cv2.VideoCapture(int(text.split(":", 1)[1]))
            if not self._capture.isOpened():
                raise ValueError(f"{text}: cannot open the camera device")
        else:
            path = Path(source)
            if not path.exists():
                raise FileNotFoundError(f"{path}: no such video file or image folder")
            if path.is_dir():
                if (path / "left").is_dir() and (path / "right").is_dir():
                    self._files = self._images(path / "left")
                    self._right_files = self._images(path / "right")
                    if len(self._files) != len(self._right_files):
                        raise ValueError(f"{path}: {len(self._files)} left and "
                                         f"{len(self._right_files)} right images")
                else:
                    self._files = self._images(path)
            else:
                self._capture = cv2.VideoCapture(str(path))
                if not self._capture.isOpened():
                    raise ValueError(f"{path}: OpenCV cannot read this video file")
        first = self.read()
        if first is None:
            raise ValueError(f"{self.source}: holds no frame")
        self.first = first
        self.shape = first[0].shape

    @staticmethod
    def _images(folder: Path) -> list[Path]:
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        return files

    def _split(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        if self.layout == "side-by-side":
            half = image.shape[1] // 2
            return image[:, :half], image[:, half:2 * half]
        if self.layout == "interleaved":
            return split_interleaved(image)
        return image, None

    def read(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The next (left, right) BGR pair, or None at the end of the stream."""
        if self._files is not None:
            if self._next >= len(self._files):
                return None
            path = self._files[self._next]
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{path}: not a readable image")
            right = None
            if self._right_files is not None:
                rpath = self._right_files[self._next]
                right = cv2.imread(str(rpath), cv2.IMREAD_COLOR)
                if right is None or right.shape != image.shape:
                    raise ValueError(f"{rpath}: unreadable or not the size of {path.name}")
            self._next += 1
            return (image, right) if right is not None else self._split(image)
        ok, image = self._capture.read()
        if not ok:
            return None
        self._next += 1
        return self._split(image)


def open_frames(source: str | Path, layout: str = "mono") -> FrameReader:
    """A FrameReader (see there)."""
    return FrameReader(source, layout)


def _to_rgba(bgr: np.ndarray | None, out: ImageRgba8U) -> None:
    data = out.mutable_data
    if bgr is None:
        data[:] = 0
        return
    data[..., :3] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    data[..., 3] = 255


class FrameSource(LeafSystem):
    """A FrameReader played at `frame_rate` (Hz) from t = 0; at the end of the stream the last
    frame stays. Outputs left_image, right_image (ImageRgba8U; black for a mono source) and
    image_time (1, the capture time of the frame on the ports). `rectify(left, right) ->
    (left, right)` (e.g. StereoCalibration.rectify) is applied to each stereo pair. With
    `times` (the recorded capture time of each frame) frame k appears at times[k] instead
    (checked every check_period s). Reads its stream once: use one FrameSource per
    simulation. How many frames it has read, and whether the stream has ended, are in its
    Context's state: frames_read(context), finished(context)."""

    def __init__(self, reader: FrameReader, frame_rate: float,
                 rectify: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
                 | None = None, times: Sequence[float] | None = None,
                 check_period: float = 0.002) -> None:
        super().__init__()
        if not frame_rate > 0.0:
            raise ValueError(f"frame_rate must be > 0 Hz, got {frame_rate}")
        self.reader, self.period, self.rectify = reader, 1.0 / frame_rate, rectify
        self.times = None if times is None else [float(t) for t in times]
        first = self._rectified(reader.first)
        h, w = first[0].shape[:2]
        self._frame = self.DeclareAbstractState(AbstractValue.Make(
            StereoFrame(0, 0.0 if self.times is None else -math.inf, *first)))
        #: [frames read after the first, 1 once the stream has ended]
        self._progress = self.DeclareDiscreteState(2)
        if self.times is None:
            self.DeclarePeriodicUnrestrictedUpdateEvent(self.period, self.period, self._next)
        else:  # recorded capture times (a recorded session's video)
            self.DeclarePeriodicUnrestrictedUpdateEvent(check_period, 0.0, self._timed)
        for side in ("left", "right"):
            self.DeclareAbstractOutputPort(
                f"{side}_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
                lambda context, output, side=side: self._image(context, output, side),
                prerequisites_of_calc={self.abstract_state_ticket(self._frame)})
        self.DeclareVectorOutputPort("image_time", 1, self._time,
                                     prerequisites_of_calc={
                                         self.abstract_state_ticket(self._frame)})

    def _rectified(self, pair):
        if self.rectify is None or pair[1] is None:
            return pair
        return self.rectify(*pair)

    def frames_read(self, context) -> int:
        """The frames read from the stream after the first (the one shown from the start)."""
        return int(context.get_discrete_state(self._progress).get_value()[0])

    def finished(self, context) -> bool:
        """Whether the stream has ended (its last frame stays on the ports)."""
        return bool(context.get_discrete_state(self._progress).get_value()[1])

    def _next(self, context, state) -> None:
        read, finished = context.get_discrete_state(self._progress).get_value()
        if finished:
            return
        pair = self.reader.read()
        progress = state.get_mutable_discrete_state(self._progress)
        if pair is None:
            progress.SetAtIndex(1, 1.0)
            return
        pair = self._rectified(pair)
        old = context.get_abstract_state(self._frame).get_value()
        progress.SetAtIndex(0, read + 1.0)
        state.get_mutable_abstract_state(self._frame).set_value(
            StereoFrame(old.index + 1, context.get_time(), *pair))

    def _timed(self, context, state) -> None:
        frame = context.get_abstract_state(self._frame).get_value()
        index, t = frame.index, context.get_time() + 1e-9
        progress = context.get_discrete_state(self._progress).get_value()
        read, finished = progress
        if not math.isfinite(frame.time):
            if t < self.times[0]:
                return
            frame = StereoFrame(0, self.times[0], frame.left, frame.right)
        while index + 1 < len(self.times) and self.times[index + 1] <= t and not finished:
            pair = self.reader.read()
            if pair is None:
                finished = True
                break
            index += 1
            read += 1.0
            frame = StereoFrame(index, self.times[index], *self._rectified(pair))
        if (read, finished) != tuple(progress):
            state.get_mutable_discrete_state(self._progress).SetFromVector(
                [read, float(finished)])
        state.get_mutable_abstract_state(self._frame).set_value(frame)

    def _image(self, context, output, side: str) -> None:
        frame = context.get_abstract_state(self._frame).get_value()
        image = frame.left if side == "left" else frame.right
        out = output.get_mutable_value()
        if image is not None and image.shape[:2] != (out.height(), out.width()):
            out.resize(image.shape[1], image.shape[0])
        _to_rgba(image, out)

    def _time(self, context, output) -> None:
        output.SetAtIndex(0, context.get_abstract_state(self._frame).get_value().time)


def _bgr(image: ImageRgba8U) -> np.ndarray:
    # straight from RGBA (no strided RGB view for OpenCV to copy first): 3x faster
    return cv2.cvtColor(np.asarray(image.data), cv2.COLOR_RGBA2BGR)


#: a new frame whose left image is the same, pixel for pixel, as the frame before while the
#: camera moved more than this (m, rad) is a frozen repeat (a grabber's stuck buffer): a
#: real camera that moves cannot give the same image twice
FROZEN_MOTION_M = 0.0005
FROZEN_MOTION_RAD = np.deg2rad(0.5)


def frozen_reason(left: np.ndarray, previous_left: np.ndarray | None, X_before: np.ndarray |
                  None, X_now: np.ndarray | None) -> str:
    """Why a frame is a frozen repeat of the one before ("" when it is not, or when the
    camera's motion is unknown): the same left image while the camera (poses X_IC, 4x4)
    moved more than FROZEN_MOTION_M or FROZEN_MOTION_RAD."""
    if previous_left is None or X_before is None or X_now is None:
        return ""
    moved = float(np.linalg.norm(X_now[:3, 3] - X_before[:3, 3]))
    c = (np.trace(X_before[:3, :3].T @ X_now[:3, :3]) - 1.0) / 2.0
    turned = float(np.arccos(np.clip(c, -1.0, 1.0)))
    if (moved <= FROZEN_MOTION_M and turned <= FROZEN_MOTION_RAD) or \
            left.shape != previous_left.shape or not np.array_equal(left, previous_left):
        return ""
    return (f"frozen frame: the image did not change while the camera moved "
            f"{1000 * moved:.1f} mm, {np.rad2deg(turned):.1f} deg")


class FrameLatency(LeafSystem):
    """Samples left_image, right_image and image_time at the measurement rate and releases
    each frame `timing.delay_s` after its capture on `frame` (abstract StereoFrame, or None
    before the first release). Captures happen `timing.step_s` after each k T (after the
    cameras have rendered). `stereo=False` leaves the right image out. `on_capture(frame)`
    is called with each new frame as it is captured (`prefetch.FramePrefetcher.submit`).
    With the optional camera_pose input (X_IC) connected, a frame that repeats the one
    before while the camera moved is marked frozen (`frozen_reason`; the segmenter then
    gives it no mask). With the optional left_true_mask input connected (a loop with true
    masks), each frame carries the simulator's tool mask of its left image."""

    def __init__(self, timing: StageTiming, width: int, height: int, stereo: bool = True,
                 on_capture: Callable[[StereoFrame], None] | None = None) -> None:
        super().__init__()
        self.timing, self.stereo, self.on_capture = timing, stereo, on_capture
        self._left = self.DeclareAbstractInputPort("left_image", AbstractValue.Make(
            ImageRgba8U(width, height)))
        self._right = self.DeclareAbstractInputPort("right_image", AbstractValue.Make(
            ImageRgba8U(width, height)))
        self._image_time = self.DeclareVectorInputPort("image_time", 1)
        #: optional: the camera's pose X_IC at the capture
        self._camera_pose = self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(
            RigidTransform()))
        #: optional: the simulator's tool mask of the left image (bool (height, width))
        self._true_mask = self.DeclareAbstractInputPort("left_true_mask", AbstractValue.Make(
            np.zeros((height, width), bool)))
        # (frames captured, the delay line, the camera pose at the last capture)
        self._line = self.DeclareAbstractState(AbstractValue.Make((0, DelayLine(
            timing.delay_s), None)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.capture_offset,
                                                    self._capture)
        self.DeclareAbstractOutputPort(
            "frame", lambda: AbstractValue.Make(None), self._release,
            prerequisites_of_calc={self.time_ticket(),
                                   self.abstract_state_ticket(self._line)})

    def _capture(self, context, state) -> None:
        count, line, X_before = context.get_abstract_state(self._line).get_value()
        t = float(self._image_time.Eval(context)[0])
        if not math.isfinite(t) or (line.times and t <= line.times[-1]):
            return  # no new frame since the last capture
        left = _bgr(self._left.Eval(context))
        right = _bgr(self._right.Eval(context)) if self.stereo else None
        X_now = (self._camera_pose.Eval(context).GetAsMatrix4()
                 if self._camera_pose.HasValue(context) else None)
        previous = line.values[-1].left if line.values else None
        true_mask = (np.array(self._true_mask.Eval(context), bool)
                     if self._true_mask.HasValue(context) else None)
        frame = StereoFrame(count, t, left, right,
                            frozen_reason(left, previous, X_before, X_now), true_mask)
        state.get_mutable_abstract_state(self._line).set_value((count + 1,
                                                                line.pushed(t, frame), X_now))
        if self.on_capture is not None:
            self.on_capture(frame)

    def _release(self, context, output) -> None:
        line = context.get_abstract_state(self._line).get_value()[1]
        output.set_value(line.latest(context.get_time()))
