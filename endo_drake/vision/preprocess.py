"""Preprocessing for the paper's camera (the paper, "Imaging hardware and preprocessing procedure").

1920x540 framegrabber frames hold the stereo pair row-interleaved (left on even rows, right on
odd rows): split them, upsample the rows back to 1080, rectify both with a stereo calibration
(OpenCV stereoRectify), crop the square around the circular content area, resize it to 256x256
for segmentation and localization, and map the tips back to full resolution for stereo.

`StereoCalibration` is loaded from / saved to JSON; `calibrate_stereo` makes one from
chessboard views (`endo-drake calibrate`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from endo_drake.vision.content import ContentArea

__all__ = ["CalibrationError", "CropTransform", "InterleavedRectifier", "StereoCalibration",
           "calibrate_stereo", "content_crop", "find_corners", "split_interleaved"]


class CalibrationError(ValueError):
    """A calibration file or chessboard set that cannot give a calibration."""


def split_interleaved(frame: np.ndarray, upsample: bool = True, height: int | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Left (even rows) and right (odd rows) views of a row-interleaved frame, each upsampled
    (linear along the rows) to `height` rows (None: the frame's height, e.g. 1080 for a
    1920x1080 interleaved signal; 1080 also for a 1920x540 grab), unless upsample is False."""
    f = np.asarray(frame)
    if f.ndim not in (2, 3) or f.shape[0] < 2:
        raise ValueError(f"expected an image with >= 2 rows, got shape {f.shape}")
    left, right = f[0::2], f[1::2][: f[0::2].shape[0]]
    if right.shape[0] < left.shape[0]:  # odd number of rows: repeat the last right row
        right = np.concatenate([right, right[-1:]], axis=0)
    if not upsample:
        return left, right
    h, w = (f.shape[0] if height is None else int(height)), f.shape[1]
    return (cv2.resize(left, (w, h), interpolation=cv2.INTER_LINEAR),
            cv2.resize(right, (w, h), interpolation=cv2.INTER_LINEAR))


@dataclasses.dataclass
class StereoCalibration:
    """Intrinsics and extrinsics of a stereo camera, and the rectification they give.

    Attributes:
        image_size: (width, height) of each view, px.
        K1, D1, K2, D2: camera matrices and distortion coefficients of left and right.
        R, T: rotation and translation of the right camera w.r.t. the left (OpenCV), T in m.
    """

    image_size: tuple[int, int]
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    rms_px: float = float("nan")

    def __post_init__(self) -> None:
        for name in ("K1", "D1", "K2", "D2", "R", "T"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float))
        shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise CalibrationError(f"{name} must be {shape}, got {getattr(self, name).shape}")
        if self.T.size != 3:
            raise CalibrationError(f"T must have 3 entries, got {self.T.size}")
        self.T = self.T.reshape(3)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.R1, self.R2, self.P1, self.P2, self.Q, _, _ = cv2.stereoRectify(
            self.K1, self.D1, self.K2, self.D2, self.image_size, self.R, self.T.reshape(3, 1),
            alpha=0,
            flags=cv2.CALIB_ZERO_DISPARITY)
        self._maps: tuple | None = None

    # -- rectified pinhole model ---------------------------------------------------------------

    @property
    def fx(self) -> float:
        """Focal length of the rectified views, px."""
        return float(self.P1[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P1[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P1[1, 2])

    @property
    def baseline(self) -> float:
        """Distance between the rectified optical centres, m."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both views rectified (rows are epipolar lines; disparity = x_left - x_right)."""
        w, h = self.image_size
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise ValueError(f"{name} image is {img.shape[1]}x{img.shape[0]}, the "
                                 f"calibration is for {w}x{h}")
        if self._maps is None:
            self._maps = (
                cv2.initUndistortRectifyMap(self.K1, self.D1, self.R1, self.P1, (w, h),
                                            cv2.CV_16SC2),
                cv2.initUndistortRectifyMap(self.K2, self.D2, self.R2, self.P2, (w, h),
                                            cv2.CV_16SC2))
        (m1, m2), (n1, n2) = self._maps
        return (cv2.remap(left, m1, m2, cv2.INTER_LINEAR),
                cv2.remap(right, n1, n2, cv2.INTER_LINEAR))

    # -- files ---------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """JSON-ready dict (with the rectified model for reference)."""
        return {"image_size": list(self.image_size), "K1": self.K1.tolist(),
                "D1": self.D1.ravel().tolist(), "K2": self.K2.tolist(),
                "D2": self.D2.ravel().tolist(), "R": self.R.tolist(), "T_m": self.T.tolist(),
                "rms_px": self.rms_px,
                "rectified": {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                              "baseline_m": self.baseline}}

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> StereoCalibration:
        """Read a calibration JSON written by save() (or by hand with the same keys).

        Raises:
            CalibrationError: missing file, not JSON, missing or malformed field (named).
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"{path}: no such calibration file") from None
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path}: not valid JSON: {e}") from None
        try:
            return cls(tuple(data["image_size"]), data["K1"], data["D1"], data["K2"], data["D2"],
                       data["R"], data["T_m"], float(data.get("rms_px", float("nan"))))
        except KeyError as e:
            raise CalibrationError(f"{path}: missing field {e.args[0]!r}") from None
        except (CalibrationError, ValueError, TypeError, cv2.error) as e:
            raise CalibrationError(f"{path}: {e}") from None


def find_corners(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner chessboard corners (N, 2) of a `pattern` (columns, rows), or None."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    gray = gray.astype(np.uint8)
    ok, corners = cv2.findChessboardCorners(
        gray, pattern, cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3))
    return corners.reshape(-1, 2)


def calibrate_stereo(lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray],
                     pattern: tuple[int, int] = (9, 6), square_m: float = 0.0011,
                     progress=None) -> StereoCalibration:
    """Stereo calibration from chessboard views (pairs where both views show the board).

    Args:
        pattern: inner corners (columns, rows). square_m: square side, m (1.1 mm: the paper's
            Cognex plate).

    Raises:
        CalibrationError: fewer than 3 usable pairs, or images of different sizes.
    """
    if len(lefts) != len(rights):
        raise CalibrationError(f"{len(lefts)} left and {len(rights)} right images")
    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square_m
    obj, pts_l, pts_r = [], [], []
    size = None
    for i, (left, right) in enumerate(zip(lefts, rights, strict=True)):
        s = (left.shape[1], left.shape[0])
        if size is None:
            size = s
        if s != size or right.shape[:2] != left.shape[:2]:
            raise CalibrationError(f"pair {i}: images of size {s} and "
                                   f"{right.shape[1]}x{right.shape[0]}, expected {size}")
        cl, cr = find_corners(left, pattern), find_corners(right, pattern)
        if progress is not None:
            progress(i, cl is not None and cr is not None)
        if cl is None or cr is None:
            continue
        obj.append(board)
        pts_l.append(cl.astype(np.float32))
        pts_r.append(cr.astype(np.float32))
    if len(obj) < 3:
        raise CalibrationError(f"the chessboard {pattern[0]}x{pattern[1]} was found in both "
                               f"views of only {len(obj)} pairs; need at least 3")
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, pts_l, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, pts_r, size, None, None)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        obj, pts_l, pts_r, K1, D1, K2, D2, size, flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6))
    return StereoCalibration(size, K1, D1, K2, D2, R, T, float(rms))


@dataclasses.dataclass(frozen=True)
class CropTransform:
    """The square crop (x0, y0, side in full-resolution px) resized to out_size px."""

    x0: float
    y0: float
    side: float
    out_size: int

    @property
    def scale(self) -> float:
        """Crop pixels per full-resolution pixel."""
        return self.out_size / self.side

    @classmethod
    def around(cls, cx: float, cy: float, r: float, out_size: int) -> CropTransform:
        """The square (whole pixels) around the circle (cx, cy, r), px."""
        return cls(float(round(cx - r)), float(round(cy - r)), float(max(1, round(2 * r))),
                   int(out_size))

    def of(self, image: np.ndarray, interpolation: int = cv2.INTER_AREA) -> np.ndarray:
        """The square of the image (black where it leaves the frame) at out_size."""
        h, w = image.shape[:2]
        x0, y0, side = int(self.x0), int(self.y0), int(self.side)
        pad = max(0, -x0, -y0, x0 + side - w, y0 + side - h)
        src = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0) \
            if pad else image
        crop = src[y0 + pad: y0 + pad + side, x0 + pad: x0 + pad + side]
        return cv2.resize(crop, (self.out_size, self.out_size), interpolation=interpolation)

    def to_frame(self, square: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A map of this crop (out_size x out_size, e.g. probabilities) resized bilinearly to
        the crop's full-resolution square and placed in a frame of `shape` (h, w): float32,
        0 outside the square (the inverse of `of`)."""
        h, w = shape[:2]
        side = int(round(self.side))
        full = cv2.resize(np.asarray(square, np.float32), (side, side),
                          interpolation=cv2.INTER_LINEAR)
        out = np.zeros((h, w), np.float32)
        x0, y0 = int(round(self.x0)), int(round(self.y0))
        xs, ys = max(0, x0), max(0, y0)
        xe, ye = min(w, x0 + side), min(h, y0 + side)
        out[ys:ye, xs:xe] = full[ys - y0:ye - y0, xs - x0:xe - x0]
        return out

    def affine_from(self, x0: float, y0: float, scale: float = 1.0) -> np.ndarray:
        """The 2x3 map (cv2.warpAffine with WARP_INVERSE_MAP) from the pixels of a grid whose
        pixel u lies at full-resolution (u + 0.5) / scale - 0.5 + (x0, y0) (a full-resolution
        window at x0, y0 with scale 1, or another crop) to this crop's pixels."""
        s = self.scale
        return np.float32([[s / scale, 0, (0.5 / scale - 0.5 + x0 - self.x0 + 0.5) * s - 0.5],
                           [0, s / scale, (0.5 / scale - 0.5 + y0 - self.y0 + 0.5) * s - 0.5]])

    def to_crop(self, xy: Sequence[float]) -> tuple[float, float]:
        """Full-resolution (x, y) -> crop pixels."""
        return ((xy[0] - self.x0 + 0.5) * self.scale - 0.5,
                (xy[1] - self.y0 + 0.5) * self.scale - 0.5)

    def to_full(self, xy: Sequence[float]) -> tuple[float, float]:
        """Crop (x, y) -> full-resolution pixels."""
        return ((xy[0] + 0.5) / self.scale - 0.5 + self.x0,
                (xy[1] + 0.5) / self.scale - 0.5 + self.y0)


def content_crop(image: np.ndarray, content: ContentArea, out_size: int = 256,
                 interpolation: int = cv2.INTER_AREA) -> tuple[np.ndarray, CropTransform]:
    """The square around the content circle (or the content's bounding box), padded with black
    where it leaves the frame, resized to out_size x out_size."""
    h, w = image.shape[:2]
    if content.circle is not None:
        cx, cy, r = content.circle
    else:
        ys, xs = np.nonzero(content.mask)
        if xs.size == 0:
            cx, cy, r = w / 2, h / 2, min(h, w) / 2
        else:
            cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
            r = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) / 2
    crop = CropTransform.around(cx, cy, r, out_size)
    return crop.of(image, interpolation), crop


class InterleavedRectifier:
    """Rectified pixels of row-interleaved frames without the full-size intermediate images.

    `split_interleaved` + `StereoCalibration.rectify` + `content_crop` make two upsampled and
    two rectified full frames (1920x1080) per frame. This composes the three steps into one
    lookup per output pixel, computed once: full-resolution rectified pixel (x, y) -> position
    in the view's field (the frame's even or odd rows). It then makes only what the pipeline
    needs: the left content square at the localization size (`content_square`), and small
    rectified windows around the tips for stereo (`window`).

    Args:
        calibration: the stereo calibration at full resolution (None: the views are already
            rectified, only interleaved).
        full_size: (width, height) of each rectified view, px (the calibration's image size).
        field_rows: rows of each view in a captured frame (270 for a 1920x540 grab).
    """

    def __init__(self, calibration: StereoCalibration | None, full_size: tuple[int, int],
                 field_rows: int) -> None:
        w, h = int(full_size[0]), int(full_size[1])
        if calibration is not None and tuple(calibration.image_size) != (w, h):
            raise CalibrationError(f"the calibration is for {calibration.image_size[0]}x"
                                   f"{calibration.image_size[1]}, the views are {w}x{h}")
        self.full_size, self.field_rows = (w, h), int(field_rows)
        self._maps = []
        for view in (0, 1):
            if calibration is None:
                mx, my = np.meshgrid(np.arange(w, dtype=np.float32),
                                     np.arange(h, dtype=np.float32))
            else:
                K, D, R, P = ((calibration.K1, calibration.D1, calibration.R1, calibration.P1)
                              if view == 0 else
                              (calibration.K2, calibration.D2, calibration.R2, calibration.P2))
                mx, my = cv2.initUndistortRectifyMap(K, D, R, P, (w, h), cv2.CV_32FC1)
            # Row y of the upsampled view is row (y + 0.5) * field_rows / h - 0.5 of the field
            # (cv2.resize's linear upsampling, which split_interleaved uses).
            my = (my + 0.5) * (self.field_rows / h) - 0.5
            self._maps.append((mx, my.astype(np.float32)))
        self._squares: dict[tuple, tuple[np.ndarray, np.ndarray, int]] = {}

    def field(self, frame: np.ndarray, view: int) -> np.ndarray:
        """The raw rows of view 0 (left, even rows) or 1 of an interleaved frame."""
        f = np.asarray(frame)
        if f.ndim != 3 or f.shape[1] != self.full_size[0] or \
                not (2 * self.field_rows - 1 <= f.shape[0] <= 2 * self.field_rows):
            raise ValueError(f"expected an interleaved frame of {2 * self.field_rows} rows x "
                             f"{self.full_size[0]} columns x 3, got shape {f.shape}")
        return f[view::2]

    def content_square(self, frame: np.ndarray, crop: CropTransform) -> np.ndarray:
        """The left view's content square (`content_crop`'s crop) at crop.out_size, rectified,
        from the interleaved frame. Columns are first averaged in blocks of the crop's scale
        (as INTER_AREA does), then looked up bilinearly."""
        key = (crop.x0, crop.y0, crop.side, crop.out_size)
        entry = self._squares.get(key)
        if entry is None:
            n = crop.out_size
            g = (np.arange(n, dtype=np.float32) + 0.5) / crop.scale - 0.5
            mx, my = self._maps[0]
            gx, gy = np.meshgrid(g + crop.x0, g + crop.y0)
            sx = cv2.remap(mx, gx, gy, cv2.INTER_LINEAR, borderValue=-1e6)
            sy = cv2.remap(my, gx, gy, cv2.INTER_LINEAR, borderValue=-1e6)
            block = max(1, int(np.floor(1.0 / crop.scale)))
            sx = (sx + 0.5) / block - 0.5  # in the column-averaged field
            entry = (sx.astype(np.float32), sy.astype(np.float32), block)
            if len(self._squares) >= 4:
                self._squares.pop(next(iter(self._squares)))
            self._squares[key] = entry
        sx, sy, block = entry
        field = self.field(frame, 0)
        if block > 1:
            field = cv2.resize(field, (self.full_size[0] // block, field.shape[0]),
                               interpolation=cv2.INTER_AREA)
        return cv2.remap(field, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def window(self, frame: np.ndarray, view: int, x0: int, y0: int, x1: int, y1: int
               ) -> np.ndarray:
        """Full-resolution rectified pixels [y0:y1, x0:x1] of view 0 (left) or 1 (right)."""
        mx, my = self._maps[view]
        return cv2.remap(self.field(frame, view), mx[y0:y1, x0:x1], my[y0:y1, x0:x1],
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
