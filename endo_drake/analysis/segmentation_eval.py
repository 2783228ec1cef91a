"""The shipped segmenter, measured: `endo-drake analyze segmentation`.

Tool IoU (mean over frames with tools or predictions, and pooled over pixels) on held-out
synthetic frames (`endo-drake dataset` with a seed not used for training) and on the real
CholecSeg8k frames of ../shared/realdata (never trained on), overlays of the real frames (truth
blue, prediction green, both cyan), and the inference time of the compact and paper U-Nets at
256 x 256 on this CPU.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR
from endo_drake.vision.datasets import Pair, find_pairs, iter_pairs
from endo_drake.vision.metrics import merge_close_tips
from endo_drake.vision.segmentation import Segmenter

__all__ = ["TIP_TOLERANCE_PX_AT_720", "evaluate_folder", "format_table", "inference_ms", "main",
           "merge_close_tips", "overlay_sheet", "read_tips", "tips_file_of"]

REAL = REALDATA_DIR / "cholecseg8k-video01"


TIP_TOLERANCE_PX_AT_720 = 20.0  # a tip is correct within 20 px at a 720 px wide frame


@dataclasses.dataclass(frozen=True)
class _Tool:
    side: str
    tips: tuple[tuple[float, float], ...]


def read_tips(path: str | Path) -> dict[str, list[_Tool]]:
    """A tips file: {"frames": {frame name: [{"side": ..., "tips": [[x, y], ...]}, ...]}}
    (../shared/realdata's EndoVis tips.json, tests/data/cholecseg8k_video01_tips.json).

    Raises:
        ValueError: not such a file (names the file and what is wrong).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        return {str(name): [_Tool(str(t.get("side", "")),
                                  tuple((float(x), float(y)) for x, y in t["tips"]))
                            for t in tools] for name, tools in data["frames"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not a tips file ({{\"frames\": {{name: [{{\"side\", "
                         f"\"tips\"}}]}}}}): {type(e).__name__}: {e}") from None


def tips_file_of(pairs: list[Pair]) -> Path | None:
    """The tips.json beside a set's masks/ folder, if there is one."""
    if not pairs:
        return None
    candidate = pairs[0].mask.parent.parent / "tips.json"
    return candidate if candidate.is_file() else None


def offset_ious(predicted: np.ndarray, truth: np.ndarray, max_offset: int
                ) -> dict[int, float | None]:
    """Pooled IoU of the predicted masks of frame t with the true masks of frame t + k, for
    each k in -max_offset..max_offset (predicted, truth: (N, H, W) bool, one per frame in
    order). A truth that is not time-aligned with its video (masks drawn on, or exported
    from, frames a few steps off) peaks at k != 0: a segmenter sees only frame t."""
    n = len(predicted)
    if len(truth) != n:
        raise ValueError(f"{n} predicted masks against {len(truth)} true ones")
    out: dict[int, float | None] = {}
    for k in range(-max_offset, max_offset + 1):
        lo, hi = max(0, -k), min(n, n - k)  # frames t with t + k among the frames too
        if hi <= lo:
            out[k] = None
            continue
        p, t = predicted[lo:hi], truth[lo + k: hi + k]
        inter, union = int((p & t).sum()), int((p | t).sum())
        out[k] = inter / union if union else None
    return out


def evaluate_folder(segmenter: Segmenter, folder: str | Path | list[Pair],
                    tips: str | Path | bool | None = True, size: int = 256,
                    progress: bool = False, truth_offsets: int = 0) -> dict:
    """Tool IoU (mean over frames, pooled over pixels, per frame) of a set (a folder or video
    of any `datasets.find_pairs` layout, or its pairs) at full frame; and, where the set has
    tips (`tips`: a tips file, True: the set's own tips.json if any, False: none), the tips the
    localizer gets at `size` px from the predicted masks and from the true ones, scored within
    20 px at 720 px of width (`TIP_TOLERANCE_PX_AT_720`, scaled with the width) with closed
    jaws (tips closer than that) as one tip, on the frames the tips file names.
    `truth_offsets` > 0, for a video's consecutive frames: `offset_ious` of the masks (at a
    quarter of the frame's size) as `truth_offsets`, and the best offset."""
    from endo_drake.vision.metrics import evaluate_frames
    from endo_drake.vision.pipeline import localize_frame
    pairs = folder if isinstance(folder, list) else find_pairs(folder)
    tips_path = tips_file_of(pairs) if tips is True else (tips or None)
    truth_tips = read_tips(tips_path) if tips_path else None
    rows, inter, union = [], 0, 0
    scored: dict[str, list] = {"predicted_masks": [], "true_masks": []}
    frames = [p.frame for p in pairs]
    consecutive = bool(frames) and None not in frames and \
        frames == list(range(frames[0], frames[0] + len(frames)))
    small: dict[str, list[np.ndarray]] = {"predicted": [], "truth": []}
    for k, (pair, image, mask) in enumerate(iter_pairs(pairs)):
        truth = mask > 0
        pred = segmenter.predict(image)
        if truth_offsets > 0 and consecutive:
            quarter = (max(1, image.shape[1] // 4), max(1, image.shape[0] // 4))
            for key, m in (("predicted", pred), ("truth", truth)):
                small[key].append(cv2.resize(m.astype(np.uint8), quarter,
                                             interpolation=cv2.INTER_NEAREST) > 0)
        i, u = int((pred & truth).sum()), int((pred | truth).sum())
        inter, union = inter + i, union + u
        row = {"frame": pair.label, "iou": None if u == 0 else i / u,
               "tool_pixels": int(truth.sum()), "predicted_pixels": int(pred.sum())}
        if truth_tips is not None and pair.name in truth_tips:
            radius = TIP_TOLERANCE_PX_AT_720 * image.shape[1] / 720.0
            true_tools = [_Tool(t.side, tuple(merge_close_tips(t.tips, radius)))
                          for t in truth_tips[pair.name]]
            for key, m in (("predicted_masks", pred), ("true_masks", truth)):
                found = localize_frame(image, m, size=size).instruments
                found = [_Tool(f.side, tuple(merge_close_tips(f.tips, radius))) for f in found]
                scored[key].append((found, true_tools, image.shape[:2]))
                if key == "predicted_masks":
                    row["tips"] = [list(t) for f in found for t in f.tips]
        rows.append(row)
        if progress:
            print(f"\r{pair.source or 'set'}: {k + 1}/{len(pairs)} frames", end="",
                  file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    ious = [r["iou"] for r in rows if r["iou"] is not None]
    with_tools = [r["iou"] for r in rows if r["tool_pixels"] > 0]
    empty = [r for r in rows if r["tool_pixels"] == 0]
    result = {"frames": len(rows), "mean_iou": float(np.mean(ious)) if ious else None,
              "mean_iou_frames_with_tools": float(np.mean(with_tools)) if with_tools else None,
              "pooled_iou": inter / union if union else None,
              "empty_frames_with_false_positives": sum(r["predicted_pixels"] > 0 for r in empty),
              "empty_frames": len(empty)}
    if truth_offsets > 0 and not consecutive:
        gap = next((f"{a} -> {b}" for a, b in itertools.pairwise(frames)
                    if None not in (a, b) and b != a + 1), "frames without numbers")
        result["truth_offsets_skipped"] = (f"not consecutive video frames ({gap}): no "
                                           "offsets")
    if small["predicted"]:
        by_offset = offset_ious(np.array(small["predicted"]), np.array(small["truth"]),
                                truth_offsets)
        result["truth_offsets"] = by_offset
        valid = {k: v for k, v in by_offset.items() if v is not None}
        result["best_truth_offset"] = max(valid, key=valid.get) if valid else None
    if truth_tips is not None:
        fraction = TIP_TOLERANCE_PX_AT_720 / 720.0
        result["tips_file"] = str(tips_path)
        result["tips"] = {key: evaluate_frames(frames, "distance", fraction).summary()
                          for key, frames in scored.items()}
        result["tips"]["frames_scored"] = len(scored["predicted_masks"])
    result["per_frame"] = rows
    return result


def format_table(results: dict[str, dict]) -> str:
    """One line per set: frames, pooled and mean tool IoU, and tip precision / recall / frames
    with a correct tip from the predicted (and the true) masks where the set has tips."""
    lines = [f"{'set':<34} {'frames':>6} {'pooled IoU':>10} {'mean IoU':>9}   tips from "
             "predicted masks P / R / frames (true masks)"]
    for name, r in results.items():
        pooled = "-" if r["pooled_iou"] is None else f"{r['pooled_iou']:.3f}"
        mean = "-" if r["mean_iou"] is None else f"{r['mean_iou']:.3f}"
        line = f"{name[-34:]:<34} {r['frames']:>6} {pooled:>10} {mean:>9}"
        if "tips" in r:
            p, t = r["tips"]["predicted_masks"], r["tips"]["true_masks"]
            line += (f"   {p['precision']:.2f} / {p['recall']:.2f} / "
                     f"{p['frames_with_a_correct_tip']:.2f} ({t['precision']:.2f} / "
                     f"{t['recall']:.2f} / {t['frames_with_a_correct_tip']:.2f})")
        lines.append(line)
    return "\n".join(lines)


def overlay_sheet(segmenter: Segmenter, folder: str | Path, columns: int = 4,
                  width: int = 320, frames: int | None = None) -> np.ndarray:
    """The frames of a set (all, or `frames` of them evenly spaced) with truth (blue),
    prediction (green) and both (cyan)."""
    tiles = []
    pairs = find_pairs(folder)
    if frames is not None and frames < len(pairs):
        pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, frames).round().astype(int)]
    for pair, image, mask in iter_pairs(pairs):
        truth = mask > 0
        pred = segmenter.predict(image)
        out = image.copy()
        colour = np.zeros_like(image)
        colour[truth] = (255, 0, 0)
        colour[pred] = (0, 255, 0)
        colour[truth & pred] = (255, 255, 0)
        marked = truth | pred
        out[marked] = (0.45 * out[marked] + 0.55 * colour[marked]).astype(np.uint8)
        u = int((truth | pred).sum())
        label = f"{pair.label} IoU {(truth & pred).sum() / u:.2f}" if u else f"{pair.label} empty"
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
