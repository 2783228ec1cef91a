"""Image + mask pairs for segmentation, read as the localizer sees frames: the square around
the content area at the model's size.

Layouts a folder may have (`find_pairs`):
- `frames/NAME_frame.png` + `masks/NAME_mask.png` (../shared/realdata's CholecSeg8k);
- `images/NAME.png` + `masks/NAME.png` (`endo-drake dataset`);
- one video (`video.avi`, or the folder's only .avi/.mp4/.mkv/.mov) + `masks/NNNN.png`, the
  label image of frame NNNN (EndoVis'15; frames without a mask are not used);
- a folder of such folders (e.g. `endovis15-robotic/` with `dataset1/`, `dataset2/`): all of
  them, each pair's `source` the subfolder's name.
A video file itself names its folder's video layout. Tool = mask value > 0 in every layout.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from endo_drake.vision.content import segmentation_area
from endo_drake.vision.preprocess import content_crop

__all__ = ["VIDEO_SUFFIXES", "DatasetError", "Pair", "crop_pair", "find_pairs", "find_sets",
           "iter_pairs", "load_pair", "load_pair_8bit", "load_set", "split_sources"]

VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov")


class DatasetError(ValueError):
    """A folder without pairs, or an unreadable or mismatched file (named)."""


@dataclasses.dataclass(frozen=True)
class Pair:
    """An image and its mask: `image` is an image file, or a video whose frame `frame`
    (0-based) is the image; `source` names the set it belongs to (its folder's name)."""

    name: str
    image: Path
    mask: Path
    frame: int | None = None
    source: str = ""

    @property
    def label(self) -> str:
        """`source/name`: unique across the sets of one `find_sets` call."""
        return f"{self.source}/{self.name}" if self.source else self.name


def _still_pairs(root: Path) -> list[Pair] | None:
    for images, masks, image_suffix, mask_suffix in (("frames", "masks", "_frame", "_mask"),
                                                     ("images", "masks", "", "")):
        if (root / images).is_dir() and (root / masks).is_dir():
            pairs, missing = [], []
            for img in sorted((root / images).glob(f"*{image_suffix}.png")):
                stem = img.stem[: len(img.stem) - len(image_suffix)] if image_suffix else img.stem
                mask = root / masks / f"{stem}{mask_suffix}.png"
                if mask.is_file():
                    pairs.append(Pair(stem, img, mask, source=root.name))
                else:
                    missing.append(img.name)
            if missing:
                raise DatasetError(f"{root}: {len(missing)} images have no mask, e.g. "
                                   f"{', '.join(map(str, missing[:3]))}")
            if pairs:
                return pairs
    return None


def _video_of(root: Path) -> Path | None:
    if (root / "video.avi").is_file():
        return root / "video.avi"
    videos = sorted(p for p in root.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if len(videos) > 1:
        raise DatasetError(f"{root}: {len(videos)} videos ({', '.join(p.name for p in videos)})"
                           f"; a video set has one (name it: {root}/NAME)")
    return videos[0] if videos else None


def _video_pairs(root: Path, video: Path | None = None) -> list[Pair] | None:
    video = video or _video_of(root)
    if video is None or not (root / "masks").is_dir():
        return None
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise DatasetError(f"{video}: not a video OpenCV can read")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    pairs, bad = [], []
    for mask in sorted((root / "masks").glob("*.png")):
        if not mask.stem.isdigit():
            bad.append(mask.name)
            continue
        k = int(mask.stem)
        if n and k >= n:
            raise DatasetError(f"{mask}: frame {k}, but {video} has {n} frames (0..{n - 1})")
        pairs.append(Pair(mask.stem, video, mask, frame=k, source=root.name))
    if bad:
        raise DatasetError(f"{root / 'masks'}: mask names must be frame numbers (NNNN.png) "
                           f"beside a video, got {', '.join(bad[:3])}")
    return sorted(pairs, key=lambda p: p.frame) or None


def find_pairs(folder: str | Path) -> list[Pair]:
    """The image/mask pairs of a folder (any layout of the module docstring) or of a video
    with its `masks/` beside it; sorted by name (video frames: by frame, sets by name).

    Raises:
        DatasetError: no pairs, images without masks (lists a few), or masks that do not fit
            the video (named).
    """
    root = Path(folder)
    if root.is_file() and root.suffix.lower() in VIDEO_SUFFIXES:
        pairs = _video_pairs(root.parent, root)
        if pairs:
            return pairs
        raise DatasetError(f"{root}: no masks/NNNN.png beside the video")
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder or video")
    pairs = _still_pairs(root) or _video_pairs(root)
    if pairs:
        return pairs
    nested = [p for sub in sorted(q for q in root.iterdir() if q.is_dir())
              if (p := _still_pairs(sub) or _video_pairs(sub))]
    if nested:
        return [pair for group in nested for pair in group]
    raise DatasetError(f"{root}: no image/mask pairs (expected frames/ + masks/ or images/ + "
                       "masks/ with PNG files, a video with masks/NNNN.png, or folders of "
                       "these)")


def find_sets(folders: Iterable[str | Path]) -> list[Pair]:
    """The pairs of several folders or videos, in order; each pair's `source` is its set's
    name, made unique (`dataset1`, `dataset1~2`, ...) where two sets share a name.

    Raises:
        DatasetError: as `find_pairs`, for the first folder that fails.
    """
    out, seen = [], {}
    for folder in folders:
        pairs = find_pairs(folder)
        rename = {}
        for source in dict.fromkeys(p.source for p in pairs):
            k = seen.get(source, 0) + 1
            seen[source] = k
            rename[source] = source if k == 1 else f"{source}~{k}"
        out += [dataclasses.replace(p, source=rename[p.source]) for p in pairs]
    return out


def split_sources(pairs: Sequence[Pair], hold_out: Iterable[str]) -> tuple[list[Pair],
                                                                          list[Pair]]:
    """(kept, held out): the pairs whose `source` is one of `hold_out` are held out.

    Raises:
        DatasetError: a name in `hold_out` that is no set's (says which there are).
    """
    names = set(hold_out)
    sources = list(dict.fromkeys(p.source for p in pairs))
    unknown = names - set(sources)
    if unknown:
        raise DatasetError(f"no set named {', '.join(sorted(unknown))} to hold out; the sets "
                           f"are {', '.join(sources)}")
    held = [p for p in pairs if p.source in names]
    return [p for p in pairs if p.source not in names], held


def iter_pairs(pairs: Sequence[Pair]) -> Iterator[tuple[Pair, np.ndarray, np.ndarray]]:
    """(pair, BGR image, mask as read (uint8, tool > 0)) for each pair, in the given order;
    a video is decoded forward once per run of its frames in increasing order (a step back
    reopens it).

    Raises:
        DatasetError: an unreadable file or frame, or image and mask of different sizes (named,
            with the frame).
    """
    cap, video, at = None, None, 0
    try:
        for pair in pairs:
            if pair.frame is None:
                image = cv2.imread(str(pair.image), cv2.IMREAD_COLOR)
                where = str(pair.image)
            else:
                if cap is None or video != pair.image or pair.frame < at:
                    if cap is not None:
                        cap.release()
                    cap, video, at = cv2.VideoCapture(str(pair.image)), pair.image, 0
                while at < pair.frame and cap.grab():
                    at += 1
                ok, image = cap.read() if at == pair.frame else (False, None)
                at += int(ok)
                image = image if ok else None
                where = f"{pair.image} frame {pair.frame}"
            if image is None:
                raise DatasetError(f"{where}: not a readable image")
            mask = cv2.imread(str(pair.mask), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise DatasetError(f"{pair.mask}: not a readable image")
            if image.shape[:2] != mask.shape:
                raise DatasetError(f"{pair.label}: image {image.shape[:2]} ({where}) and mask "
                                   f"{mask.shape} ({pair.mask}) differ")
            yield pair, image, mask
    finally:
        if cap is not None:
            cap.release()


def crop_pair(image: np.ndarray, mask: np.ndarray, size: int = 256,
              coverage: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(image uint8 (3, size, size) RGB, mask uint8 (size, size) 0/1) of a BGR frame and its
    mask (tool > 0), cropped to the square around the frame's `segmentation_area` (as
    `Segmenter` sees it); what training holds. coverage: the mask is instead the share of each
    pixel that is tool, 0..255 (soft targets, `TrainConfig.soft_masks`); the 0/1 mask is where
    it is at least 128."""
    content = segmentation_area(image)
    small, _ = content_crop(image, content, size)
    # The mask is averaged over each crop pixel (INTER_AREA, centred as the image's resize)
    # and a pixel is tool when at least half of it is: INTER_NEAREST would sample the top-left
    # of each pixel's footprint, shifting the labels half a pixel up and left of the image.
    small_mask, _ = content_crop((mask > 0).astype(np.uint8) * 255, content, size,
                                 cv2.INTER_AREA)
    rgb = cv2.cvtColor(small, cv2.COLOR_BGR2RGB)
    if coverage:
        return rgb.transpose(2, 0, 1), small_mask
    return rgb.transpose(2, 0, 1), (small_mask >= 128).astype(np.uint8)


def load_pair_8bit(pair: Pair, size: int = 256,
                   coverage: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """`crop_pair` of one pair.

    Raises:
        DatasetError: unreadable files or image and mask of different sizes.
    """
    (_, image, mask), = iter_pairs([pair])
    return crop_pair(image, mask, size, coverage)


def load_pair(pair: Pair, size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """load_pair_8bit with the image as float32 in [0, 1].

    Raises:
        DatasetError: unreadable files or image and mask of different sizes.
    """
    image, mask = load_pair_8bit(pair, size)
    return image.astype(np.float32) / 255.0, mask


def load_set(pairs: Sequence[Pair], size: int = 256, coverage: bool = False,
             progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(images (N, 3, size, size) uint8 RGB, masks (N, size, size) uint8 0/1, or coverage
    0..255) of the pairs, kept in 8 bits (6000 frames: 1.6 GB; as float32 images and int64
    masks they took 8 GB, 17 GB at the peak of training); `train` scales each batch.

    Raises:
        DatasetError: as `iter_pairs`.
    """
    images = np.empty((len(pairs), 3, size, size), np.uint8)
    masks = np.empty((len(pairs), size, size), np.uint8)
    for i, (_, image, mask) in enumerate(iter_pairs(pairs)):
        images[i], masks[i] = crop_pair(image, mask, size, coverage)
        if progress and (i + 1 == len(pairs) or (i + 1) % 200 == 0):
            print(f"\rread {i + 1}/{len(pairs)} frames", end="\n" if i + 1 == len(pairs)
                  else "", file=sys.stderr, flush=True)
    return images, masks
