"""Does a shaft's apparent width agree with its stereo disparity? (vision.shaft_width on the
50 real dVRK pairs.)

Each pair goes through the loop's frame -> measurement path (`FrameToMeasurement`, the
shipped segmenter): for each tip with a disparity d (NCC, px) and a shaft width w extrapolated
to it (px), the diameter that would make them agree is D = w b / d (b the baseline). A da
Vinci instrument's shaft is 8 mm; a spread of D around it is what `--shaft-diameter-mm`'s
tolerance (a factor 1.35) has to hold. The figure shows one pair's measurement and the D of
every pair.

    python analysis/shaft_check.py [--figure analysis/figures/shaft_width_dvrk.png]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR

__all__ = ["DVRK_DIR", "dvrk_diameters", "main"]

DVRK_DIR = REALDATA_DIR / "dvrk-stereo-tips"


def _pipeline(root: Path, weights: str | None):
    from endo_drake.vision.frame_to_measurement import FrameToMeasurement, StereoIntrinsics
    from endo_drake.vision.segmentation import Segmenter
    cal = json.loads((root / "annotations.json").read_text())["calibration"]
    k = StereoIntrinsics(cal["fx"], cal["fy"], cal["cx"], cal["cy"], cal["baseline_m"])
    segmenter = Segmenter.load(weights)
    return FrameToMeasurement(segmenter, None, k, size=segmenter.model.config.input_size), k


def dvrk_diameters(root: str | Path = DVRK_DIR, weights: str | None = None) -> list[dict]:
    """Per pair and tip: the tip (px), its disparity (px), the shaft width at it (px) and the
    diameter (mm) that makes them agree; pairs without a measured tip are left out."""
    from endo_drake.vision.frame_to_measurement import RectifiedPair
    from endo_drake.vision.shaft_width import tip_width
    root = Path(root)
    pairs = json.loads((root / "annotations.json").read_text())["pairs"]
    f2m, k = _pipeline(root, weights)
    rows = []
    for pair in pairs:
        left, right = (cv2.imread(str(root / pair[v])) for v in ("left", "right"))
        if left is None or right is None:
            raise FileNotFoundError(f"{root}: pair {pair['pair']}: cannot read its images")
        square = f2m.segment_left(left)
        result = f2m.localize(RectifiedPair(left, right), square)
        loc, crop = result.localization, f2m.crop
        # result.tips follow the instruments' tips in order (moved onto lost jaws, maybe)
        found = [(inst, tip) for inst in loc.instruments for tip in inst.tips]
        for (inst, tip), measured in zip(found, result.tips, strict=True):
            width = tip_width(square.mask, tip, inst.entry)
            d = measured.disparity
            if width is None or d is None or not d.ok:
                continue
            w_full = width / crop.scale
            rows.append({"pair": pair["pair"],
                         "tip_px": [round(measured.xy[0], 1), round(measured.xy[1], 1)],
                         "disparity_px": round(d.value, 2), "width_px": round(w_full, 2),
                         "diameter_mm": round(1e3 * w_full * k.baseline / d.value, 2)})
    return rows


def _figure(root: Path, rows: list[dict], path: Path, weights: str | None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from endo_drake.vision.shaft_width import DEFAULT_SHAFT_PARAMS, shaft_widths
    from endo_drake.vision.tooltips import localize_detailed
    pairs = json.loads((root / "annotations.json").read_text())["pairs"]
    first = rows[0]["pair"]
    pair = next(p for p in pairs if p["pair"] == first)
    left = cv2.imread(str(root / pair["left"]))
    f2m, _ = _pipeline(root, weights)
    square = f2m.segment_left(left)
    loc = localize_detailed(square.mask, f2m.content_square, 2, 2, f2m.localizer_params)
    inst = loc.instruments[0]
    tip, entry = inst.tips[0], inst.entry
    s, w = shaft_widths(square.mask, tip, entry)
    i, j = np.triu_indices(len(s), 1)
    slope = float(np.median((w[j] - w[i]) / (s[j] - s[i])))
    w0 = float(np.median(w - slope * s))
    crop = f2m.crop
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    ax.imshow(cv2.cvtColor(left, cv2.COLOR_BGR2RGB))
    full = crop.to_frame(square.mask, left.shape[:2])
    ax.contour(full, levels=[0.5], colors="yellow", linewidths=0.8)
    t, e = np.asarray(tip, float), np.asarray(entry, float)
    a = (e - t) / np.linalg.norm(e - t)
    n = np.array([-a[1], a[0]])
    for si, wi in zip(s, w, strict=True):
        c = t + si * a
        p0, p1 = (crop.to_full(c - n * wi / 2), crop.to_full(c + n * wi / 2))
        ax.plot([p0[0], p1[0]], [p0[1], p1[1]], color="cyan", lw=1)
    tf = crop.to_full(tip)
    ax.plot(*tf, "r+", ms=14, mew=2)
    reach = 1.6 * float(s.max()) / crop.scale  # zoom on the measured part of the tool
    ax.set_xlim(tf[0] - reach, tf[0] + reach)
    ax.set_ylim(tf[1] + reach, tf[1] - reach)
    ax.set_title(f"dVRK pair {first}: widths across the shaft (cyan), tip (red)")
    ax.axis("off")
    ax = axes[1]
    scale = crop.scale
    ax.plot(s / scale, w / scale, "o", color="tab:cyan", label="width across the mask")
    xs = np.linspace(0, s.max(), 50)
    ax.plot(xs / scale, (w0 + slope * xs) / scale, "-", color="tab:blue",
            label="Theil-Sen line, extrapolated to the tip")
    ax.plot([0], [w0 / scale], "r*", ms=14, label=f"at the tip: {w0 / scale:.1f} px")
    ax.axvspan(0, DEFAULT_SHAFT_PARAMS.start_px / scale, color="0.9",
               label="jaws and wrist (not measured)")
    ax.set_xlabel("distance behind the tip (px)")
    ax.set_ylabel("shaft width (px)")
    ax.legend(fontsize=8)
    row = rows[0]
    ax.set_title(f"width {row['width_px']:.1f} px, disparity {row['disparity_px']:.1f} px"
                 f" -> D = w b / d = {row['diameter_mm']:.2f} mm")
    ax = axes[2]
    diam = np.array([r["diameter_mm"] for r in rows])
    ax.hist(diam, bins=np.arange(4.0, 12.01, 0.25), color="tab:gray")
    ax.axvline(8.0, color="k", lw=1.5, label="the da Vinci shaft, 8 mm")
    for f in (1 / 1.35, 1.35):
        ax.axvline(8.0 * f, color="tab:red", ls="--", lw=1)
    ax.plot([], [], color="tab:red", ls="--", label="the check's tolerance (x 1.35)")
    ax.set_xlabel("diameter that makes width and stereo agree (mm)")
    ax.set_ylabel("tips")
    ax.set_title(f"{len(diam)} tips of the 50 pairs: median {np.median(diam):.2f} mm")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DVRK_DIR), help="the dVRK folder (annotations.json)")
    ap.add_argument("--weights", default=None, help="segmenter weights (default: shipped)")
    ap.add_argument("--figure", default=None, help="write the figure here (PNG)")
    ap.add_argument("--json", default=None, help="write the per-tip rows here")
    args = ap.parse_args(argv)
    root = Path(args.data)
    if not (root / "annotations.json").is_file():
        print(f"shaft_check: {root / 'annotations.json'} not found", file=sys.stderr)
        return 2
    rows = dvrk_diameters(root, args.weights)
    if not rows:
        print("shaft_check: no tip had both a disparity and a shaft width", file=sys.stderr)
        return 1
    diam = np.array([r["diameter_mm"] for r in rows])
    inside = np.abs(np.log(diam / 8.0)) <= 0.3
    print(f"{len(rows)} tips of {len({r['pair'] for r in rows})} pairs: diameter that makes "
          f"width and stereo agree, mm: p5 {np.percentile(diam, 5):.2f}, median "
          f"{np.median(diam):.2f}, p95 {np.percentile(diam, 95):.2f}; within a factor 1.35 "
          f"of 8 mm: {int(inside.sum())}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    if args.figure:
        _figure(root, rows, Path(args.figure), args.weights)
        print(f"figure: {args.figure}")
    return 0
