"""How well the tooltip localizer does: `endo-drake analyze localize`.

1. Synthetic masks (vision.synthetic) with known tips: 0-2 tools, open/closed jaws, entries on
   a whole or cut content circle, every 5th frame with the tools pointing across each other
   (crossings and tips over the other tool).
2. The real CholecSeg8k frames of ../shared/realdata with their masks, against the tips
   annotated in tests/data/cholecseg8k_video01_tips.json.
Both with the paper's protocol (200 px boxes at 1080p, IoU >= 0.5) and within 2.5 % of the
image width; plus the time from mask to tips. Writes a table, JSON and overlays.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR, REPO_ROOT
from endo_drake.vision.metrics import evaluate_frames
from endo_drake.vision.pipeline import FrameResult, localize_frame
from endo_drake.vision.synthetic import random_scene
from endo_drake.vision.tooltips import localize

__all__ = ["CHOLEC_ANNOTATIONS", "CHOLEC_DIR", "TrueTool", "main", "real_eval",
           "synthetic_eval"]

CHOLEC_DIR = REALDATA_DIR / "cholecseg8k-video01"
CHOLEC_ANNOTATIONS = REPO_ROOT / "tests" / "data" / "cholecseg8k_video01_tips.json"


@dataclasses.dataclass(frozen=True)
class TrueTool:
    """An annotated tool: side and tips (x, y)."""

    side: str
    tips: tuple[tuple[float, float], ...]


def synthetic_eval(frames: int = 300, seed: int = 0, size: int = 256,
                   crossing_every: int = 5) -> dict:
    """Counts on synthetic scenes and the mask -> tips time (s) per frame."""
    rng = np.random.default_rng(seed)
    results, times = [], []
    for i in range(frames):
        crossing = crossing_every > 0 and i % crossing_every == crossing_every - 1
        sc = random_scene(rng, (size, size), crossing=crossing)
        t0 = time.perf_counter()
        inst = localize(sc.mask, sc.content)
        times.append(time.perf_counter() - t0)
        results.append((inst, sc.tools, sc.mask.shape))
    return {"iou": evaluate_frames(results, "iou").summary(),
            "distance": evaluate_frames(results, "distance").summary(),
            "frames": frames, "size_px": size,
            "ms_median": 1000 * float(np.median(times)),
            "ms_p90": 1000 * float(np.percentile(times, 90))}


def _load_annotations(path: Path) -> dict[str, list[TrueTool]]:
    data = json.loads(path.read_text())
    return {name: [TrueTool(t["side"], tuple(tuple(p) for p in t["tips"])) for t in tools]
            for name, tools in data["frames"].items()}


def real_eval(root: Path = CHOLEC_DIR, annotations: Path = CHOLEC_ANNOTATIONS,
              size: int = 256) -> tuple[dict, list[tuple[str, np.ndarray, FrameResult, list]]]:
    """Counts on the real frames and, per frame, (name, image, result, true tools).

    Raises:
        FileNotFoundError: the frames or the annotations are missing.
    """
    if not (root / "frames").is_dir():
        raise FileNotFoundError(f"{root / 'frames'} not found: the CholecSeg8k frames live "
                                "in ../shared/realdata/cholecseg8k-video01")
    truth = _load_annotations(annotations)
    per_frame, results = [], []
    for name, tools in sorted(truth.items()):
        image = cv2.imread(str(root / "frames" / f"{name}_frame.png"))
        mask = cv2.imread(str(root / "masks" / f"{name}_mask.png"), cv2.IMREAD_GRAYSCALE)
        if image is None or mask is None:
            raise FileNotFoundError(f"{name}: frame or mask missing under {root}")
        result = localize_frame(image, mask, size=size)
        per_frame.append((name, image, result, tools))
        results.append((result.instruments, tools, image.shape[:2]))
    return ({"iou": evaluate_frames(results, "iou").summary(),
             "distance": evaluate_frames(results, "distance").summary(),
             "frames": len(results)}, per_frame)


def overlay(image: np.ndarray, result: FrameResult, tools: list) -> np.ndarray:
    """The localization picture of a real frame with the annotated tips as white crosses."""
    return result.overlay(image, [t for tl in tools for t in tl.tips])


def _row(label: str, s: dict) -> str:
    return (f"| {label} | {s['precision']:.3f} | {s['recall']:.3f} | "
            f"{s['frames_with_a_correct_tip']:.3f} | {s['side_accuracy']:.3f} | "
            f"{s['two_tool_all_right']:.3f} | {s['frames_with_tools']} | "
            f"{s['two_tool_frames']} |")


def main(out_dir: Path, frames: int = 300, figures_dir: Path | None = None) -> dict[str, Path]:
    """Run both evaluations, print and write the tables, JSON and overlays."""
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"synthetic: {frames} frames ...", file=sys.stderr, flush=True)
    syn = synthetic_eval(frames)
    lines = ["| set, protocol | precision | recall | frames with a correct tip | "
             "left/right right (two-tool frames) | two-tool frames with sides and all tips "
             "right | frames with tools | two-tool frames |",
             "|---|---|---|---|---|---|---|---|",
             _row("synthetic, IoU >= 0.5 (paper)", syn["iou"]),
             _row("synthetic, within 2.5 % of the width", syn["distance"])]
    real = None
    try:
        real, per_frame = real_eval()
    except FileNotFoundError as e:
        print(f"real frames skipped: {e}", file=sys.stderr)
        per_frame = []
    if real is not None:
        lines += [_row("CholecSeg8k video01, IoU >= 0.5 (paper)", real["iou"]),
                  _row("CholecSeg8k video01, within 2.5 % of the width", real["distance"])]
        for name, image, result, tools in per_frame:
            cv2.imwrite(str(out_dir / f"{name}_overlay.png"), overlay(image, result, tools))
    lines += ["", f"Synthetic: {frames} masks of {syn['size_px']} px, every 5th with crossing "
              f"tools; mask -> tips {syn['ms_median']:.2f} ms median, {syn['ms_p90']:.2f} ms "
              "p90 on this machine (one core). Paper: precision 0.7245, recall 0.6189, "
              "frames 0.8446 (its own 379 frames)."]
    table = "\n".join(lines) + "\n"
    paths = {"table": out_dir / "localize.md", "json": out_dir / "localize.json"}
    paths["table"].write_text(table)
    paths["json"].write_text(json.dumps({"synthetic": syn, "cholecseg8k": real}, indent=2)
                             + "\n")
    if figures_dir is not None and per_frame:
        figures_dir.mkdir(parents=True, exist_ok=True)
        picks = [p for p in per_frame if p[0] in
                 ("video01_000001", "video01_000007", "video01_000016", "video01_000019")]
        sheet = np.hstack([overlay(img, res, tools) for _, img, res, tools in picks])
        paths["figure"] = figures_dir / "localize_cholecseg8k.png"
        cv2.imwrite(str(paths["figure"]), sheet)
    print(table, end="")
    for kind, p in paths.items():
        print(f"{kind}: {p}")
    return paths
