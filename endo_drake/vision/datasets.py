"""Image + mask pairs for segmentation: folders in the format of ../shared/realdata
(`frames/NAME_frame.png` + `masks/NAME_mask.png`, or `images/NAME.png` + `masks/NAME.png`),
read as the localizer sees frames: the square around the content area at the model's size."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from endo_drake.vision.content import segmentation_area
from endo_drake.vision.preprocess import content_crop

__all__ = ["DatasetError", "Pair", "find_pairs", "load_pair", "load_pair_8bit"]


class DatasetError(ValueError):
    """A folder without pairs, or an unreadable or mismatched file (named)."""


@dataclasses.dataclass(frozen=True)
class Pair:
    """Paths of an image and its mask."""

    name: str
    image: Path
    mask: Path


def find_pairs(folder: str | Path) -> list[Pair]:
    """The image/mask pairs of a folder, sorted by name.

    Raises:
        DatasetError: no pairs, or images without masks (lists a few).
    """
    root = Path(folder)
    for images, masks, image_suffix, mask_suffix in (("frames", "masks", "_frame", "_mask"),
                                                     ("images", "masks", "", "")):
        if (root / images).is_dir() and (root / masks).is_dir():
            pairs, missing = [], []
            for img in sorted((root / images).glob(f"*{image_suffix}.png")):
                stem = img.stem[: len(img.stem) - len(image_suffix)] if image_suffix else img.stem
                mask = root / masks / f"{stem}{mask_suffix}.png"
                (pairs if mask.is_file() else missing).append(
                    Pair(stem, img, mask) if mask.is_file() else img.name)
            if missing:
                raise DatasetError(f"{root}: {len(missing)} images have no mask, e.g. "
                                   f"{', '.join(map(str, missing[:3]))}")
            if pairs:
                return pairs
    raise DatasetError(f"{root}: no image/mask pairs (expected frames/ + masks/ or images/ + "
                       "masks/ with PNG files)")


def load_pair_8bit(pair: Pair, size: int = 256,
                   coverage: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(image uint8 (3, size, size) RGB, mask uint8 (size, size) 0/1), cropped to the square
    around the image's `segmentation_area` (as `Segmenter` sees it); what training holds.
    coverage: the mask is instead the share of each pixel that is tool, 0..255 (soft targets,
    `TrainConfig.soft_masks`); the 0/1 mask is where it is at least 128.

    Raises:
        DatasetError: unreadable files or image and mask of different sizes.
    """
    image = cv2.imread(str(pair.image), cv2.IMREAD_COLOR)
    mask = cv2.imread(str(pair.mask), cv2.IMREAD_GRAYSCALE)
    if image is None or mask is None:
        raise DatasetError(f"{pair.image if image is None else pair.mask}: not a readable image")
    if image.shape[:2] != mask.shape:
        raise DatasetError(f"{pair.name}: image {image.shape[:2]} and mask {mask.shape} differ")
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


def load_pair(pair: Pair, size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """load_pair_8bit with the image as float32 in [0, 1].

    Raises:
        DatasetError: unreadable files or image and mask of different sizes.
    """
    image, mask = load_pair_8bit(pair, size)
    return image.astype(np.float32) / 255.0, mask
