"""Frame sources for the command line: one image, a folder or glob of images, or a video."""

from __future__ import annotations

import glob
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = ["IMAGE_SUFFIXES", "FrameSourceError", "count_frames", "image_paths", "read_frames"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class FrameSourceError(ValueError):
    """A path that is not an image, a folder of images, a glob or a readable video."""


def image_paths(spec: str) -> list[Path] | None:
    """The images `spec` names, sorted by name: a folder's, one image's, a glob's (None: it
    names none of these, e.g. a video)."""
    p = Path(spec)
    if p.is_dir():
        return sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        return [p]
    if any(ch in spec for ch in "*?["):
        return sorted(Path(q) for q in glob.glob(spec) if Path(q).suffix.lower() in IMAGE_SUFFIXES)
    return None


def count_frames(spec: str) -> int | None:
    """How many frames `spec` has (None when a video does not say)."""
    paths = image_paths(spec)
    if paths is not None:
        return len(paths)
    cap = cv2.VideoCapture(spec)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()
    return n or None


def read_frames(spec: str, flags: int = cv2.IMREAD_COLOR) -> Iterator[tuple[str, np.ndarray]]:
    """(name, image) for each frame of an image, folder, glob or video file.

    Raises:
        FrameSourceError: nothing readable at `spec` (says which), or an unreadable image file.
    """
    paths = image_paths(spec)
    if paths is not None:
        if not paths:
            raise FrameSourceError(f"{spec}: no images ({', '.join(IMAGE_SUFFIXES)}) found")
        for p in paths:
            img = cv2.imread(str(p), flags)
            if img is None:
                raise FrameSourceError(f"{p}: not a readable image")
            yield p.name, img
        return
    if not Path(spec).is_file():
        raise FrameSourceError(f"{spec}: no such file, folder or glob")
    cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        raise FrameSourceError(f"{spec}: not an image or a video OpenCV can read")
    index = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if flags == cv2.IMREAD_GRAYSCALE and frame.ndim == 3:
                frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            yield f"{Path(spec).stem}_{index:06d}", frame
            index += 1
    finally:
        cap.release()
    if index == 0:
        raise FrameSourceError(f"{spec}: the video has no frames")
