"""Recorded sessions: the robot channels as an LCM log plus the camera as lossless images,
and their playback through the hardware station, so that a recorded surgery can be rerun
through a new controller offline.

A session folder holds:
    session.json         channels, the scenario's name, the image size; written when the
                         recording starts ("complete": false) and again with the counts
                         when it is closed ("complete": true)
    session.lcmlog       every message of the status and command channels (LCM log format:
                         lcm-logplayer and lcm-spy read it), stamped with the station's time
    camera/NNNNNN.png    the rectified left|right pairs side by side, one PNG a frame
    camera.times.csv     frame,time_s: the capture time of each frame

Every file is usable up to its last complete entry after any kill (SIGKILL included): the log
is flushed at every recording step and a cut-short last event is left out when it is read, a
frame's PNG is written whole (to a temporary name, then renamed) before its time row, and
the time rows are written line by line. A session that was not closed replays up to there.
"""

from __future__ import annotations

import bisect
import csv
import itertools
import json
import os
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from endo_drake.stations.link import LcmLogReader, LcmLogWriter

__all__ = ["LOG_NAME", "VIDEO_NAME", "LogPlayback", "SessionRecorder", "read_frame_times",
           "read_session", "session_video"]

LOG_NAME, VIDEO_NAME, TIMES_NAME = "session.lcmlog", "camera", "camera.times.csv"
#: the camera of sessions recorded before 2026-12-18 (FFV1 video, lost when killed)
LEGACY_VIDEO_NAME = "camera.mkv"


def read_frame_times(video: str | Path) -> list[float] | None:
    """The capture times of a video's (or a frame folder's) frames from its `.times.csv`
    sidecar (None: none). A last row cut short by a kill is left out."""
    path = Path(video).with_suffix(".times.csv")
    if not path.is_file():
        return None
    with path.open() as f:
        text = f.read()
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines = lines[:-1]  # the row being written when the recording stopped
    rows = list(csv.DictReader(lines))
    try:
        times = [float(row["time_s"]) for row in rows]
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: expected columns frame,time_s ({error})") from error
    if any(b <= a for a, b in itertools.pairwise(times)):
        raise ValueError(f"{path}: frame times must increase")
    return times


class _CameraFiles:
    """The camera's files of a session: camera/NNNNNN.png and camera.times.csv."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        (folder / VIDEO_NAME).mkdir(exist_ok=True)
        self._times = (folder / TIMES_NAME).open("w", buffering=1)  # line by line
        self._times.write("frame,time_s\n")
        self.frames = 0  # frames written

    def write(self, index: int, bgr: np.ndarray, time: float) -> None:
        path = self.folder / VIDEO_NAME / f"{index:06d}.png"
        tmp = path.with_suffix(".tmp.png")
        cv2.imwrite(str(tmp), np.ascontiguousarray(bgr),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])  # fast, still lossless
        os.replace(tmp, path)  # whole, or not there
        self._times.write(f"{index},{time:.6f}\n")
        self.frames += 1

    def close(self) -> None:
        self._times.close()


class SessionRecorder(LeafSystem):
    """Records a session into `folder` (module docstring): the LCM messages of `channels`
    from `lcm` and, with a camera size (width, height), the station's camera (inputs
    left_image, right_image, image_time). Call close() at the end (it writes session.json).

    The files are written by a periodic publish event; which frame is new and its number
    are the Context's state ([frames recorded, the last frame's time], advanced by an
    update event at the same times from the same values): frames(context)."""

    def __init__(self, lcm: DrakeLcm, channels: list[str], folder: str | Path,
                 camera: tuple[int, int] | None = None, period: float = 0.002,
                 frame_rate: float = 10.0, name: str = "") -> None:
        super().__init__()
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.log = LcmLogWriter(self.folder / LOG_NAME)
        self.channels, self.name = list(channels), name
        self._queue: list[tuple[str, bytes]] = []
        for channel in self.channels:
            lcm.Subscribe(channel, lambda data, channel=channel: self._queue.append((channel,
                                                                                     data)))
        self.camera = camera
        self._camera_files = None
        if camera is not None:
            width, height = camera
            self._camera_files = _CameraFiles(self.folder)
            for side in ("left", "right"):
                self.DeclareAbstractInputPort(f"{side}_image",
                                              AbstractValue.Make(ImageRgba8U(width, height)))
            self.DeclareVectorInputPort("image_time", 1)
            self._frames = self.DeclareDiscreteState([0.0, -np.inf])  # frames, last time
            self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._advance)
        self.closed = False
        self._write_info(complete=False)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._record)

    def _files(self) -> list[str]:
        return [LOG_NAME] + ([VIDEO_NAME, TIMES_NAME] if self.camera is not None else [])

    def frames(self, context) -> int:
        """The camera frames recorded."""
        if self.camera is None:
            return 0
        return int(context.get_discrete_state(self._frames).get_value()[0])

    def _new_frame(self, context) -> tuple[float, list[np.ndarray] | None] | None:
        """The camera's frame if the recorder has not had it (by its time; None: it has):
        its time and its left and right images (RGB; None: not of the camera's size)."""
        last_time = context.get_discrete_state(self._frames).get_value()[1]
        frame_time = float(self.GetInputPort("image_time").Eval(context)[0])
        if not (np.isfinite(frame_time) and frame_time > last_time):
            return None
        width, height = self.camera
        left = np.asarray(self.GetInputPort("left_image").Eval(context).data)[..., :3]
        right = np.asarray(self.GetInputPort("right_image").Eval(context).data)[..., :3]
        if left.shape[:2] != (height, width) or right.shape != left.shape:
            return frame_time, None
        return frame_time, [left, right]

    def _advance(self, context, state) -> None:
        """The state after this step's recording (_record's, at the same time)."""
        new = self._new_frame(context)
        if new is not None:
            frame_time, images = new
            frames = context.get_discrete_state(self._frames).get_value()[0]
            state.get_mutable_discrete_state(self._frames).SetFromVector(
                [frames + (images is not None), frame_time])

    def _write_info(self, complete: bool) -> dict:
        frames = self._camera_files.frames if self._camera_files is not None else 0
        info = {"scenario": self.name, "channels": self.channels, "events": self.log.events,
                "frames": frames, "image_size": list(self.camera or []),
                "files": self._files(), "complete": complete}
        tmp = self.folder / "session.json.tmp"
        tmp.write_text(json.dumps(info, indent=1) + "\n")
        os.replace(tmp, self.folder / "session.json")
        return info

    def _record(self, context) -> None:
        if self.closed:
            return
        t = context.get_time()
        for channel, data in self._queue:
            self.log.write(channel, data, t)
        if self._queue:
            self.log.flush()
        self._queue.clear()
        if self.camera is None:
            return
        new = self._new_frame(context)
        if new is not None and new[1] is not None:
            frame_time, images = new
            pair = np.concatenate(images, axis=1)[..., ::-1]  # RGB -> BGR
            self._camera_files.write(self.frames(context), pair, frame_time)

    def close(self) -> dict:
        """Finish the files; returns what session.json says (again: nothing more)."""
        if self.closed:
            return json.loads((self.folder / "session.json").read_text())
        self.closed = True
        self.log.close()
        if self._camera_files is not None:
            self._camera_files.close()
        return self._write_info(complete=True)


def session_video(folder: str | Path) -> Path:
    """The camera of a recorded session: its frame folder (or a legacy video file)."""
    folder = Path(folder)
    legacy = folder / LEGACY_VIDEO_NAME
    return legacy if legacy.is_file() and not (folder / VIDEO_NAME).is_dir() \
        else folder / VIDEO_NAME


def read_session(folder: str | Path) -> dict:
    """session.json of a recorded session, with its files checked.

    Raises:
        FileNotFoundError: the folder or one of its files is missing (named).
    """
    folder = Path(folder)
    info_path = folder / "session.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{folder}: not a recorded session (no session.json)")
    info = json.loads(info_path.read_text())
    for path in (folder / LOG_NAME, session_video(folder), folder / TIMES_NAME):
        if not path.exists():
            raise FileNotFoundError(f"{path}: missing from the recorded session")
    if not info.get("complete", True):
        info["note"] = ("the recording was not closed (the process was killed): it replays "
                        "up to its last complete message and frame")
    return info


class LogPlayback(LeafSystem):
    """Publishes the events of `channels` from an LCM log on `lcm` at their recorded times
    (checked every `period`), as the robot's driver once did.

    The recorder logs a message at the station step that took it, one step (`period`) after
    the driver published it; playback publishes one step early, so that the station takes
    each message at the step it took it in the recording. How far it has published is the
    Context's state (advanced by an update event at the publishing times): published(context).
    """

    def __init__(self, log: str | Path, channels: list[str], lcm: DrakeLcm,
                 period: float) -> None:
        super().__init__()
        self.lcm = lcm
        self.events = [(t - period, c, d) for t, c, d in LcmLogReader(log)
                       if c in set(channels)]
        self._times = [t for t, _, _ in self.events]
        self._published = self.DeclareDiscreteState(1)  # the events published
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._advance)

    @property
    def end_time(self) -> float:
        return self._times[-1] if self._times else 0.0

    def published(self, context) -> int:
        """The events published."""
        return int(context.get_discrete_state(self._published).get_value()[0])

    def _due(self, context) -> int:
        """The events due by the context's time."""
        return bisect.bisect_right(self._times, context.get_time() + 1e-9)

    def _publish(self, context) -> None:
        for _, channel, data in self.events[self.published(context):self._due(context)]:
            self.lcm.Publish(channel, data, None)

    def _advance(self, context, state) -> None:
        """The state after this step's publishing (_publish's, at the same time)."""
        published = self.published(context)
        end = self._due(context)
        if end > published:
            state.get_mutable_discrete_state(self._published).SetAtIndex(0, end)
