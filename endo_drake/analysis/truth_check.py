"""Is a video's truth what its frames show? Two checks on a set of the EndoVis'15 layout
(`video.avi`, `masks/NNNN.png`, `tips.json`) and a `track` run on it:

- `missed_jaw_clicks`: where the chain found one jaw of a clicked open pair and missed the
  other, is the missed click on a pixel that looks like the tissue or like the tool? Each is
  told by its CIELAB a* (red-green, -128..127; 5x5 blurred) against the frame's medians of
  the true mask's pixels (tool) and the rest (tissue): nearer the tissue's, the click lies
  where the video shows tissue (a jaw hidden behind the tissue, or one the truth has and the
  video does not), which no method that reads the image can find. "Found" is as the scoring
  has it: a tip of the run within the tolerance, of either instrument.
- `unseen_jaw_sheet`: the video beside its true mask and clicks, crops round one instrument's
  clicks over a few frames (the picture of the above).

Time alignment is `endo-drake evaluate segmentation --truth-offsets N`
(`segmentation_eval.offset_ious`). Pure numpy/OpenCV.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from endo_drake.analysis.segmentation_eval import TIP_TOLERANCE_PX_AT_720, merge_close_tips
from endo_drake.vision.track import open_frames

__all__ = ["missed_jaw_clicks", "unseen_jaw_sheet"]


def missed_jaw_clicks(root: str | Path, track_tips: str | Path) -> dict[str, dict]:
    """Per side: the clicked open pairs (two tips further apart than the tolerance, 20 px at
    720 px) of which the track run (its tips.json) found exactly one within the tolerance;
    how many of the missed clicks lie on tissue-like pixels (a* nearer the frame's tissue
    median than its tool median); and the median a* at the found and at the missed clicks."""
    root = Path(root)
    clicks = json.loads((root / "tips.json").read_text())["frames"]
    records = {int(r["index"]): r for r in json.loads(Path(track_tips).read_text())["frames"]}
    out: dict[str, dict] = {}
    a_values: dict[str, list[tuple[float, float, bool]]] = {}
    for frame in open_frames(str(root / "video.avi")):
        k, image = frame.index, frame.left
        key, record = f"{k:04d}", records.get(k)
        mask = cv2.imread(str(root / "masks" / f"{key}.png"), cv2.IMREAD_GRAYSCALE)
        if key not in clicks or record is None or mask is None or image is None:
            continue
        if mask.shape != image.shape[:2]:
            raise ValueError(f"{root / 'masks' / f'{key}.png'}: mask {mask.shape[1]}x"
                             f"{mask.shape[0]} for frame {k} of {image.shape[1]}x"
                             f"{image.shape[0]}")
        radius = TIP_TOLERANCE_PX_AT_720 * image.shape[1] / 720.0
        # OpenCV's 8-bit a is a* + 128
        a = cv2.cvtColor(cv2.GaussianBlur(image, (5, 5), 0),
                         cv2.COLOR_BGR2LAB)[..., 1].astype(np.float32) - 128.0
        tool = mask > 0
        if not tool.any() or tool.all():
            continue
        a_tool, a_tissue = float(np.median(a[tool])), float(np.median(a[~tool]))
        found = [np.asarray(p) for i in record["instruments"]
                 for p in merge_close_tips(i["tips"], radius)]
        h, w = a.shape
        for tool_clicks in clicks[key]:
            pair = merge_close_tips(tool_clicks["tips"], radius)
            if len(pair) != 2:
                continue
            hit = [min((float(np.hypot(*(np.asarray(p) - q))) for q in found), default=np.inf)
                   < radius for p in pair]
            if hit[0] == hit[1]:
                continue
            got, missed = (pair[0], pair[1]) if hit[0] else (pair[1], pair[0])
            a_got, a_missed = (float(a[min(max(int(round(p[1])), 0), h - 1),
                                       min(max(int(round(p[0])), 0), w - 1)])
                               for p in (got, missed))
            tissue_like = abs(a_missed - a_tissue) < abs(a_missed - a_tool)
            a_values.setdefault(tool_clicks["side"], []).append((a_got, a_missed, tissue_like))
    for side, values in sorted(a_values.items()):
        v = np.array(values, float)
        out[side] = {"pairs_one_found": len(v), "missed_on_tissue_like_pixels": int(v[:, 2].sum()),
                     "a_star_found_median": float(np.median(v[:, 0])),
                     "a_star_missed_median": float(np.median(v[:, 1]))}
    return out


def unseen_jaw_sheet(root: str | Path, side: str, rows: list[list[int]], out: str | Path,
                     half_size: tuple[int, int] = (60, 45), zoom: int = 2) -> Path:
    """A sheet of crops round one instrument's clicks (centred on its clicks in each row's
    middle frame): per frame the video above, its true mask's outline (cyan) and the clicks
    (green) below; one row of frames per list in `rows`. Writes `out` (JPEG or PNG)."""
    root = Path(root)
    clicks = json.loads((root / "tips.json").read_text())["frames"]
    wanted = {k for row in rows for k in row}
    frames = {f.index: f.left for f in open_frames(str(root / "video.avi"))
              if f.index in wanted and f.left is not None}
    missing = sorted(wanted - set(frames))
    if missing:
        raise ValueError(f"{root / 'video.avi'}: no frames {missing}")
    hw, hh = half_size
    lines = []
    for row in rows:
        centre = row[len(row) // 2]
        tips = [t["tips"] for t in clicks.get(f"{centre:04d}", []) if t["side"] == side]
        if not tips:
            raise ValueError(f"{root / 'tips.json'}: frame {centre} has no {side} instrument")
        cx, cy = np.mean(tips[0], axis=0).astype(int)
        tiles = []
        for k in row:
            image = frames[k]
            h, w = image.shape[:2]
            if w < 2 * hw or h < 2 * hh:
                raise ValueError(f"{root / 'video.avi'}: frames of {w}x{h} are smaller than "
                                 f"the crops ({2 * hw}x{2 * hh})")
            x0, y0 = min(max(cx - hw, 0), w - 2 * hw), min(max(cy - hh, 0), h - 2 * hh)
            annotated = image.copy()
            mask = cv2.imread(str(root / "masks" / f"{k:04d}.png"), cv2.IMREAD_GRAYSCALE)
            if mask is not None:
                contours, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_LIST,
                                               cv2.CHAIN_APPROX_NONE)
                cv2.drawContours(annotated, contours, -1, (255, 255, 0), 1)
            for t in clicks.get(f"{k:04d}", []):
                if t["side"] == side:
                    for p in t["tips"]:
                        cv2.circle(annotated, (int(p[0]), int(p[1])), 2, (0, 255, 0), -1)
            crops = [cv2.resize(im[y0: y0 + 2 * hh, x0: x0 + 2 * hw], None, fx=zoom, fy=zoom,
                                interpolation=cv2.INTER_NEAREST) for im in (image, annotated)]
            tile = np.vstack(crops)
            cv2.putText(tile, f"frame {k}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(np.pad(tile, ((0, 4), (0, 4), (0, 0))))
        lines.append(np.hstack(tiles))
    width = max(line.shape[1] for line in lines)
    sheet = np.vstack([np.pad(line, ((0, 0), (0, width - line.shape[1]), (0, 0)))
                       for line in lines])
    title = np.full((30, width, 3), 255, np.uint8)
    cv2.putText(title, f"{root.name}, {side} instrument: the video (top of each pair); its true "
                "mask (cyan) and clicked tips (green) below", (6, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 88] if out.suffix.lower() in (".jpg", ".jpeg") else []
    cv2.imwrite(str(out), np.vstack([title, sheet]), params)
    return out


def main(argv: list[str] | None = None) -> int:
    """`python analysis/truth_check.py --data SET --track RUN [--figure FILE --side S
    --rows 95,97,99;243,245]`."""
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a set: video.avi, masks/, tips.json")
    ap.add_argument("--track", required=True,
                    help="the folder of an `endo-drake track` / `evaluate track` run on it")
    ap.add_argument("--figure", default=None, help="also write the sheet of unseen_jaw_sheet")
    ap.add_argument("--side", default="left")
    ap.add_argument("--rows", default="95,97,99,101,103,105;243,245,247,249,251,253",
                    help="frames of the sheet: rows separated by ';', frames by ','")
    args = ap.parse_args(argv)
    result = missed_jaw_clicks(args.data, Path(args.track) / "tips.json")
    for side, r in result.items():
        print(f"{side}: {r['pairs_one_found']} clicked open pairs with one jaw found; the missed "
              f"click on a tissue-like pixel in {r['missed_on_tissue_like_pixels']} (a* median "
              f"{r['a_star_missed_median']:.0f} there, {r['a_star_found_median']:.0f} at the "
              "found one)")
    if args.figure:
        rows = [[int(k) for k in row.split(",")] for row in args.rows.split(";")]
        print(unseen_jaw_sheet(args.data, args.side, rows, args.figure))
    return 0
