"""Tool segmentation at run time: `Segmenter.load(path).predict(bgr) -> bool mask`.

A weights file is a torch checkpoint with "format" ("endo_drake.unet/1"), "config" (the
UNetConfig fields) and "state_dict". The prediction works on the square around the frame's
content disc (`segmentation_area`: the whole frame when no disc is fitted) at the model's input
size and maps the mask back to the frame's size (outside the content: no tool).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from endo_drake.paths import MODELS_DIR
from endo_drake.vision.content import segmentation_area
from endo_drake.vision.preprocess import content_crop
from endo_drake.vision.unet import UNet, UNetConfig, fused_for_inference

__all__ = ["DEFAULT_WEIGHTS", "FORMAT", "Segmenter", "WeightsError", "average_weights",
           "save_weights"]

FORMAT = "endo_drake.unet/1"
DEFAULT_WEIGHTS = MODELS_DIR / "unet_compact.pt"


class WeightsError(RuntimeError):
    """A weights file that is missing, truncated or not ours; the message says which."""


def save_weights(model: UNet, path: str | Path, extra: dict | None = None) -> Path:
    """Write a weights file that Segmenter.load reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "config": model.config.__dict__,
                "state_dict": model.state_dict(), **(extra or {})}, path)
    return path


def _read_weights(path: Path) -> tuple[UNet, dict]:
    """(the U-Net of a weights file, checked; the file's whole record).

    Raises:
        WeightsError: the file is missing, unreadable or truncated, not a weights file of
            this project, its weights do not fit its config, or some are not finite.
    """
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file"
                           + (" (the shipped weights come with the segmentation issue; "
                              "train with `endo-drake train`)" if path == DEFAULT_WEIGHTS
                              else ""))
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for bad files
        raise WeightsError(f"{path}: not a readable weights file (truncated or corrupt?): "
                           f"{type(e).__name__}: {e}") from None
    found = data.get("format") if isinstance(data, dict) else None
    if found != FORMAT:
        raise WeightsError(f"{path}: not an endo-drake U-Net weights file "
                           f"(format {found!r}, expected {FORMAT!r})")
    try:
        model = UNet(UNetConfig(**data["config"]))
        model.load_state_dict(data["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise WeightsError(f"{path}: weights do not fit the model: {e}") from None
    bad = [name for name, t in data["state_dict"].items()
           if torch.is_tensor(t) and t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise WeightsError(f"{path}: non-finite values (NaN or inf) in {len(bad)} tensor(s), "
                           f"first {bad[0]!r}: the training diverged; use another "
                           "checkpoint")
    return model, data


def average_weights(paths: list[str | Path], out: str | Path,
                    coefficients: list[float] | None = None) -> Path:
    """Write the average of weights files of one config (a "soup": the epochs of a run, or
    runs from one file) to `out`: every floating-point tensor (weights, BatchNorm statistics)
    averaged, integer ones (batch counters) from the first file; the sources recorded as
    `averaged` (and the coefficients as `coefficients`), with the frames they trained and
    validated on and the settings they share (`_shared_record`). `coefficients`: one
    positive weight per file, normalized to sum 1 (default: equal), e.g. [2, 1] for two
    thirds of a file and one third of its fine-tune (an interpolation between a model and
    its fine-tune keeps more of the first's transfer than the fine-tune does;
    models/README.md, "The default and its fine-tune, interpolated"). The epochs of one
    fine-tune swing by several points of loop precision; their average lies between them in
    weight space.

    Raises:
        WeightsError: a file that `Segmenter.load` refuses (`_read_weights`), or files of
            different configs.
        ValueError: fewer than two files, or coefficients not one positive number per file.
    """
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two weights files, got {len(paths)}")
    if coefficients is None:
        coefficients = [1.0] * len(paths)
    if len(coefficients) != len(paths) or not all(
            np.isfinite(c) and c > 0 for c in coefficients):
        raise ValueError(f"coefficients must be one positive number per file ({len(paths)}), "
                         f"got {list(coefficients)}")
    w = torch.tensor([float(c) for c in coefficients], dtype=torch.float64)
    w = w / w.sum()
    read = [_read_weights(Path(p)) for p in paths]  # each file read once, nothing fused
    models = [model for model, _ in read]
    first = models[0].config
    for p, m in zip(paths, models, strict=True):
        if m.config != first:
            raise WeightsError(f"{p}: config {m.config} differs from {paths[0]}'s {first}; "
                               "only files of one config average")
    states = [m.state_dict() for m in models]
    mean = {k: ((torch.stack([s[k].double() for s in states])
                 * w.view(-1, *([1] * v.dim()))).sum(0).to(v.dtype)
                if v.is_floating_point() else v.clone())
            for k, v in states[0].items()}
    model = UNet(first)
    model.load_state_dict(mean)
    return save_weights(model, out, {"averaged": [str(p) for p in paths],
                                     "coefficients": [float(c) for c in w],
                                     **_shared_record([data for _, data in read])})


def _shared_record(records: list[dict]) -> dict:
    """What weights files record of their training (their read records), for their
    average: `trained_on` and `validated_on` merged (each source's frames, in the order first
    seen), and `init`, `augmentation`, `loss` and `painted` where every file records the
    same value."""
    out: dict = {}
    for key in ("trained_on", "validated_on"):
        if not any(key in r for r in records):
            continue
        merged: dict[tuple, dict] = {}  # (source, path) -> its frames, as an ordered set
        for r in records:
            for entry in r.get(key) or []:
                frames = merged.setdefault((entry.get("source"), entry.get("path")), {})
                frames.update(dict.fromkeys(entry.get("frames", [])))
        out[key] = [{"source": s, "path": p, "frames": list(f)}
                    for (s, p), f in merged.items()]
    for key in ("init", "augmentation", "loss", "painted"):
        values = [r.get(key, "absent") for r in records]
        if values[0] != "absent" and all(v == values[0] for v in values):
            out[key] = values[0]
    return out


def _bgr_uint8(image: np.ndarray, what: str = "the frame") -> np.ndarray:
    """`image` as an array, checked to be what the U-Net was trained on: 8-bit BGR (H, W, 3
    or more channels). A float or 16-bit frame would be scaled wrongly and segment nothing,
    silently.

    Raises:
        ValueError: another dtype or shape (says which).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3 or min(img.shape[:2]) < 1:
        raise ValueError(f"{what}: expected a BGR image (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"{what}: expected 8-bit BGR (uint8), got {img.dtype}; convert it "
                         "(e.g. cv2.convertScaleAbs, or (image * 255).astype(np.uint8) for "
                         "floats in [0, 1])")
    return img


class Segmenter:
    """A trained U-Net ready to segment frames."""

    def __init__(self, model: UNet, threads: int | None = None, device: str = "cpu") -> None:
        # channels_last: 26 ms instead of 35 ms for the compact model on one core here.
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"device {device!r}: this torch has no CUDA device "
                               f"(torch.cuda.is_available() is False)")
        self.model = model.eval().to(self.device, memory_format=torch.channels_last)
        # what runs: the same function with BatchNorm folded into the convolutions where the
        # block order allows (bn_relu); `model` stays the trainable one (fine-tuning, files)
        self.network = fused_for_inference(self.model).to(memory_format=torch.channels_last)
        if threads is not None:
            torch.set_num_threads(threads)

    @classmethod
    def load(cls, path: str | Path | None = None, device: str = "cpu") -> Segmenter:
        """Load a weights file (None: the shipped models/unet_compact.pt) onto a torch device
        ("cpu", "cuda").

        Raises:
            WeightsError: the file is missing, unreadable or truncated, or not a weights file
                of this project.
        """
        model, _ = _read_weights(Path(path) if path is not None else DEFAULT_WEIGHTS)
        return cls(model, device=device)

    @torch.inference_mode()
    def probabilities(self, bgr: np.ndarray) -> np.ndarray:
        """Tool probability (float32, the frame's size)."""
        img = _bgr_uint8(bgr)
        h, w = img.shape[:2]
        size = self.model.config.input_size
        content = segmentation_area(img[..., :3])
        small, crop = content_crop(img[..., :3], content, size)
        # Back to the frame: the crop square (x0, y0, side) resized to the frame's pixels.
        return crop.to_frame(self._forward(small), (h, w)) * content.mask

    @torch.inference_mode()
    def probabilities_square(self, square_bgr: np.ndarray) -> np.ndarray:
        """Tool probability (float32, input_size x input_size) of an image that already is
        the content square at the model's input size (`preprocess.content_crop`): no content
        search, no resizing back to the frame (`frame_to_measurement`)."""
        img = _bgr_uint8(square_bgr)
        size = self.model.config.input_size
        if img.shape[:2] != (size, size):
            img = cv2.resize(img[..., :3], (size, size), interpolation=cv2.INTER_AREA)
        return self._forward(img[..., :3])

    @torch.inference_mode()
    def probabilities_squares(self, squares_bgr: list[np.ndarray]) -> np.ndarray:
        """probabilities_square of several squares (e.g. left and right) as one batch:
        (N, input_size, input_size) float32."""
        size = self.model.config.input_size
        for i, img in enumerate(squares_bgr):
            _bgr_uint8(img, f"square {i}")
            if np.shape(img) != (size, size, 3):
                raise ValueError(f"square {i}: expected shape {(size, size, 3)}, got "
                                 f"{np.shape(img)}")
        return self._forward(np.stack(squares_bgr))

    def _forward(self, bgr: np.ndarray) -> np.ndarray:
        """The model on BGR image(s) of its input size, (H, W, 3) or (N, H, W, 3): tool
        probability (float32, (H, W) or (N, H, W))."""
        x = torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1]))  # RGB
        batch = x if x.ndim == 4 else x[None]
        batch = batch.to(self.device).permute(0, 3, 1, 2).float().div_(255.0).contiguous(
            memory_format=torch.channels_last)
        p = torch.softmax(self.network(batch), dim=1)[:, 1].cpu().numpy()
        return p if x.ndim == 4 else p[0]

    def predict(self, bgr: np.ndarray) -> np.ndarray:
        """Bool tool mask of the frame's height and width."""
        return self.probabilities(bgr) > 0.5
