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
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR
from endo_drake.vision.shaft_width import DEFAULT_TOLERANCE, disparity_disagrees

__all__ = ["DA_VINCI_SHAFT_MM", "DVRK_DIR", "dvrk_diameters", "main"]

DVRK_DIR = REALDATA_DIR / "dvrk-stereo-tips"
#: the dVRK instruments' shaft diameter (mm)
DA_VINCI_SHAFT_MM = 8.0


def _measured_tips(root: Path, weights: str | None):
    """Each pair's tips with a disparity and a shaft line, in the pairs' order: (pair's
    annotation, left view, the square's mask, the crop, tip and entry (px of the square),
    the TipMeasurement, (width at the tip, slope) of vision.shaft_width.shaft_line, the
    baseline (m), the camera in the square's px (shaft_width.Optics), the square's content
    area)."""
    from endo_drake.vision.frame_to_measurement import (
        FrameToMeasurement,
        RectifiedPair,
        StereoIntrinsics,
    )
    from endo_drake.vision.segmentation import Segmenter
    from endo_drake.vision.shaft_width import shaft_line
    ann = json.loads((root / "annotations.json").read_text())
    cal = ann["calibration"]
    k = StereoIntrinsics(cal["fx"], cal["fy"], cal["cx"], cal["cy"], cal["baseline_m"])
    segmenter = Segmenter.load(weights)
    f2m = FrameToMeasurement(segmenter, None, k, size=segmenter.model.config.input_size)
    for pair in ann["pairs"]:
        left, right = (cv2.imread(str(root / pair[v])) for v in ("left", "right"))
        if left is None or right is None:
            raise FileNotFoundError(f"{root}: pair {pair['pair']}: cannot read its images")
        square = f2m.segment_left(left)
        result = f2m.localize(RectifiedPair(left, right), square)
        # result.tips follow the instruments' tips in order (moved onto lost jaws, maybe)
        found = [(inst, tip) for inst in result.localization.instruments for tip in inst.tips]
        optics = f2m.square_optics()  # this pair's square
        for (inst, tip), measured in zip(found, result.tips, strict=True):
            line = shaft_line(square.mask, tip, inst.entry, optics=optics,
                              content=f2m.content_square)
            d = measured.disparity
            if line is not None and d is not None and d.ok:
                yield pair, left, square.mask, f2m.crop, tip, inst.entry, measured, line, \
                    k.baseline, optics, f2m.content_square


def _row(pair: dict, crop, measured, line: tuple[float, float], baseline: float) -> dict:
    w_full = line[0] / crop.scale
    d = measured.disparity.value
    return {"pair": pair["pair"],
            "tip_px": [round(measured.xy[0], 1), round(measured.xy[1], 1)],
            "disparity_px": round(d, 2), "width_px": round(w_full, 2),
            "diameter_mm": round(1e3 * w_full * baseline / d, 2)}


def dvrk_diameters(root: str | Path = DVRK_DIR, weights: str | None = None) -> list[dict]:
    """Per pair and tip: the tip (px), its disparity (px), the shaft width at it (px) and the
    diameter (mm) that makes them agree; pairs without a measured tip are left out."""
    return [_row(pair, crop, measured, line, baseline) for pair, _, _, crop, _, _, measured,
            line, baseline, _, _ in _measured_tips(Path(root), weights)]


def _figure(root: Path, rows: list[dict], path: Path, weights: str | None) -> None:
    """The first measured tip's widths and line (the first of `rows`), and every row's D."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from endo_drake.vision.shaft_width import DEFAULT_SHAFT_PARAMS, shaft_widths
    pair, left, mask, crop, tip, entry, measured, (w0, slope), baseline, optics, content = \
        next(_measured_tips(root, weights))
    row = _row(pair, crop, measured, (w0, slope), baseline)
    s, w = shaft_widths(mask, tip, entry, optics=optics, content=content)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    ax.imshow(cv2.cvtColor(left, cv2.COLOR_BGR2RGB))
    full = crop.to_frame(mask, left.shape[:2])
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
    ax.set_title(f"dVRK pair {pair['pair']}: widths across the shaft (cyan), tip (red)")
    ax.axis("off")
    ax = axes[1]
    scale = crop.scale
    ax.plot(s / scale, w / scale, "o", color="tab:cyan",
            label="width across the mask (off-axis stretch removed)")
    xs = np.linspace(0, s.max(), 50)
    ax.plot(xs / scale, (w0 + slope * xs) / scale, "-", color="tab:blue",
            label="Theil-Sen line, extrapolated to the tip")
    ax.plot([0], [w0 / scale], "r*", ms=14, label=f"at the tip: {w0 / scale:.1f} px")
    ax.axvspan(0, DEFAULT_SHAFT_PARAMS.start_px / scale, color="0.9",
               label="jaws and wrist (not measured)")
    ax.set_xlabel("distance behind the tip (px)")
    ax.set_ylabel("shaft width (px)")
    ax.legend(fontsize=8)
    ax.set_title(f"width {row['width_px']:.1f} px, disparity {row['disparity_px']:.1f} px"
                 f" -> D = w b / d = {row['diameter_mm']:.2f} mm")
    ax = axes[2]
    diam = np.array([r["diameter_mm"] for r in rows])
    factor = math.exp(DEFAULT_TOLERANCE)
    ax.hist(diam, bins=np.arange(4.0, 12.01, 0.25), color="tab:gray")
    ax.axvline(DA_VINCI_SHAFT_MM, color="k", lw=1.5,
               label=f"the da Vinci shaft, {DA_VINCI_SHAFT_MM:g} mm")
    for f in (1 / factor, factor):
        ax.axvline(DA_VINCI_SHAFT_MM * f, color="tab:red", ls="--", lw=1)
    ax.plot([], [], color="tab:red", ls="--", label=f"the check's tolerance (x {factor:.2f})")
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
    # the diameters' ratio is the disparities' (D = w b / d)
    inside = sum(not disparity_disagrees(DA_VINCI_SHAFT_MM, float(v), DEFAULT_TOLERANCE)
                 for v in diam)
    print(f"{len(rows)} tips of {len({r['pair'] for r in rows})} pairs: diameter that makes "
          f"width and stereo agree, mm: p5 {np.percentile(diam, 5):.2f}, median "
          f"{np.median(diam):.2f}, p95 {np.percentile(diam, 95):.2f}; within a factor "
          f"{math.exp(DEFAULT_TOLERANCE):.2f} of {DA_VINCI_SHAFT_MM:g} mm: {inside}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    if args.figure:
        _figure(root, rows, Path(args.figure), args.weights)
        print(f"figure: {args.figure}")
    return 0
