"""The shipped segmenter, measured: `endo-drake analyze segmentation`.

Tool IoU (mean over frames with tools or predictions, and pooled over pixels) on held-out
synthetic frames (`endo-drake dataset` with a seed not used for training) and on the real
CholecSeg8k frames of ../shared/realdata (never trained on), overlays of the real frames (truth
blue, prediction green, both cyan), and the inference time of the compact and paper U-Nets at
256 x 256 on this CPU.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR
from endo_drake.vision.datasets import find_pairs
from endo_drake.vision.segmentation import Segmenter

__all__ = ["evaluate_folder", "inference_ms", "main", "overlay_sheet"]

REAL = REALDATA_DIR / "cholecseg8k-video01"


def evaluate_folder(segmenter: Segmenter, folder: str | Path) -> dict:
    """Mean and pooled tool IoU and per-frame IoU of a folder of image/mask pairs."""
    rows, inter, union = [], 0, 0
    for pair in find_pairs(folder):
        image = cv2.imread(str(pair.image), cv2.IMREAD_COLOR)
        truth = cv2.imread(str(pair.mask), cv2.IMREAD_GRAYSCALE) > 0
        pred = segmenter.predict(image)
        i, u = int((pred & truth).sum()), int((pred | truth).sum())
        inter, union = inter + i, union + u
        rows.append({"frame": pair.name, "iou": None if u == 0 else i / u,
                     "tool_pixels": int(truth.sum()), "predicted_pixels": int(pred.sum())})
    ious = [r["iou"] for r in rows if r["iou"] is not None]
    with_tools = [r["iou"] for r in rows if r["tool_pixels"] > 0]
    empty = [r for r in rows if r["tool_pixels"] == 0]
    return {"frames": len(rows), "mean_iou": float(np.mean(ious)) if ious else None,
            "mean_iou_frames_with_tools": float(np.mean(with_tools)) if with_tools else None,
            "pooled_iou": inter / union if union else None,
            "empty_frames_with_false_positives": sum(r["predicted_pixels"] > 0 for r in empty),
            "empty_frames": len(empty), "per_frame": rows}


def overlay_sheet(segmenter: Segmenter, folder: str | Path, columns: int = 4,
                  width: int = 320) -> np.ndarray:
    """Every frame of a folder with truth (blue), prediction (green) and both (cyan)."""
    tiles = []
    for pair in find_pairs(folder):
        image = cv2.imread(str(pair.image), cv2.IMREAD_COLOR)
        truth = cv2.imread(str(pair.mask), cv2.IMREAD_GRAYSCALE) > 0
        pred = segmenter.predict(image)
        out = image.copy()
        colour = np.zeros_like(image)
        colour[truth] = (255, 0, 0)
        colour[pred] = (0, 255, 0)
        colour[truth & pred] = (255, 255, 0)
        marked = truth | pred
        out[marked] = (0.45 * out[marked] + 0.55 * colour[marked]).astype(np.uint8)
        u = int((truth | pred).sum())
        label = f"{pair.name} IoU {(truth & pred).sum() / u:.2f}" if u else f"{pair.name} empty"
        h = int(round(image.shape[0] * width / image.shape[1]))
        out = cv2.resize(out, (width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(out, label, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(out)
    if not tiles:
        raise ValueError(f"{folder}: no image/mask pairs")
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return np.vstack(rows)


def inference_ms(config_name: str, repeats: int = 20, threads: int | None = None) -> float:
    """Median ms of one U-Net forward pass at its input size (random weights: the time does
    not depend on them), channels_last as in Segmenter."""
    import torch

    from endo_drake.vision.unet import CONFIGS, UNet
    if threads is not None:
        torch.set_num_threads(threads)
    model = UNet(CONFIGS[config_name]).eval().to(memory_format=torch.channels_last)
    size = model.config.input_size
    x = torch.rand(1, 3, size, size).contiguous(memory_format=torch.channels_last)
    times = []
    with torch.inference_mode():
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            model(x)
            if i >= 3:
                times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def main(out: str | Path, synthetic: str | Path | None, weights: str | Path | None = None,
         figures: str | Path | None = None) -> dict:
    """Run the study; writes segmentation.json (+ the real-frame overlay sheet)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seg = Segmenter.load(weights)
    result: dict = {"weights": str(weights or "shipped")}
    if synthetic is not None:
        result["synthetic"] = evaluate_folder(seg, synthetic)
        print(f"synthetic ({synthetic}): pooled IoU {result['synthetic']['pooled_iou']:.3f}, "
              f"mean {result['synthetic']['mean_iou']:.3f}", file=sys.stderr)
    if REAL.is_dir():
        result["real_cholecseg8k"] = evaluate_folder(seg, REAL)
        sheet = overlay_sheet(seg, REAL)
        cv2.imwrite(str(out / "segmentation_cholecseg8k.png"), sheet)
        if figures is not None:
            Path(figures).mkdir(parents=True, exist_ok=True)
            small = cv2.resize(sheet, (sheet.shape[1] * 3 // 4, sheet.shape[0] * 3 // 4),
                               interpolation=cv2.INTER_AREA)  # the committed copy: small
            cv2.imwrite(str(Path(figures) / "segmentation_cholecseg8k.jpg"), small,
                        [cv2.IMWRITE_JPEG_QUALITY, 85])
        r = result["real_cholecseg8k"]
        print(f"real CholecSeg8k: pooled IoU {r['pooled_iou']:.3f}, mean {r['mean_iou']:.3f}",
              file=sys.stderr)
    else:
        print(f"{REAL} is absent: real frames skipped", file=sys.stderr)
    result["inference_ms_256"] = {name: {f"{t}_thread{'s' if t > 1 else ''}":
                                         inference_ms(name, threads=t) for t in (1, 2)}
                                  for name in ("compact", "paper")}
    (out / "segmentation.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
