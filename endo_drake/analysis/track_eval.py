"""`endo-drake track` measured on real data the project did not make: `endo-drake evaluate
track`.

- A video with clicked tips (EndoVis'15: `video.avi` beside `tips.json`): the whole chain's
  tips against the clicks, within 20 px at 720 px of width, closed jaws one tip
  (`segmentation_eval.TIP_TOLERANCE_PX_AT_720`, `merge_close_tips`): precision, recall, the
  fraction of frames with a correct tip, side accuracy.
- The dVRK stereo pairs (`annotations.json`): fully automatic (segmenter -> tips -> NCC stereo
  -> 3D), the tip nearest the clicked one within 20 px per left frame, and those tips' 3D
  positions against the robot's own tip positions after a rigid fit (RMS, mm).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from endo_drake.analysis.segmentation_eval import (
    TIP_TOLERANCE_PX_AT_720,
    _Tool,
    merge_close_tips,
    read_tips,
)
from endo_drake.analysis.stereo_dvrk import rigid_fit_rms
from endo_drake.vision.metrics import evaluate_frames

__all__ = ["evaluate_dvrk", "evaluate_video", "frame_key", "score_track"]


def frame_key(record: dict, names: set[str]) -> str | None:
    """The name a tips file gives a tracked frame: the image's stem, or the frame number
    (as 0001, 1 or 000001) of a video; None if the file has none of them."""
    source = str(record["source"]).split("|")[0]
    candidates = [Path(source).stem] if ":" not in source else []
    k = int(record["index"])
    candidates += [f"{k:04d}", str(k), f"{k:06d}", f"{k:05d}"]
    return next((c for c in candidates if c in names), None)


def score_track(track: dict | str | Path, truth: str | Path, width: int,
                shift: int = 0) -> dict:
    """Tips of a `track` run (its tips.json, or the dict) against a tips file, on the frames
    the file names: precision, recall, frames with a correct tip, side accuracy (within
    TIP_TOLERANCE_PX_AT_720 scaled to `width`, closed jaws one tip on both sides), and the
    per-frame errors (px) of the matched tips. `shift` (a diagnostic for video whose truth is
    not time-aligned with it, `evaluate segmentation --truth-offsets`): frame k is scored
    against the clicks of frame k + shift."""
    if not isinstance(track, dict):
        track = json.loads(Path(track).read_text())
    clicks = read_tips(truth)
    radius = TIP_TOLERANCE_PX_AT_720 * width / 720.0
    frames, scored, missing = [], [], 0
    for record in track["frames"]:
        if shift:
            if ":" not in str(record["source"]):
                raise ValueError(f"{record['source']}: a shift of the truth needs video "
                                 "frames (numbered), not named images")
            record = {**record, "index": int(record["index"]) + shift}
        key = frame_key(record, set(clicks))
        if key is None:
            missing += 1
            continue
        true_tools = [_Tool(t.side, tuple(merge_close_tips(t.tips, radius)))
                      for t in clicks[key]]
        found = [_Tool(i["side"], tuple(merge_close_tips(i["tips"], radius)))
                 for i in record["instruments"]]
        frames.append((found, true_tools, (0, width)))
        scored.append(key)
    counts = evaluate_frames(frames, "distance", TIP_TOLERANCE_PX_AT_720 / 720.0)
    return {**counts.summary(), "frames_scored": len(scored),
            "frames_without_clicks": missing, "tolerance_px": radius, "truth_shift": shift}


def evaluate_video(video: str | Path, weights: str | Path | None, out: str | Path,
                   tips: str | Path | None = None, overlay: bool = True,
                   progress: bool = True, true_masks: bool = False,
                   truth_shift: int = 0, complete_masks: bool = True) -> dict:
    """Track a video (`run_track`) into `out` and score it against its tips file (default:
    tips.json beside the video). `true_masks`: the video's own masks (masks/NNNN.png beside
    it) in place of the segmenter (`Tracker(masks=)`): the localizer's share of the error.
    `truth_shift`: score_track's `shift` (a diagnostic). `complete_masks`: False for
    `track --no-complete-masks`."""
    from endo_drake.vision import track
    from endo_drake.vision.segmentation import Segmenter
    video = Path(video)
    tips = Path(tips) if tips else video.parent / "tips.json"
    if not tips.is_file():
        raise FileNotFoundError(f"{tips}: no tips file to score {video} against")
    masks = track.mask_folder(video.parent / "masks") if true_masks else None
    source = track.open_frames(str(video))
    width = track.first_frame(source).shape[1]
    tracker = track.Tracker(Segmenter.load(weights), fps=source.fps or 25.0, masks=masks,
                            complete_masks=complete_masks)
    label = "true masks" if true_masks else str(weights)
    summary = track.run_track(source, tracker, out, overlay=overlay,
                              progress=_progress(video.parent.name) if progress else None,
                              inputs={"left": str(video), "weights": label})
    if progress:
        print(file=sys.stderr)
    score = score_track(Path(out) / "tips.json", tips, width, truth_shift)
    return {"video": str(video), "weights": label, "tips": score,
            "failed_frames": summary["failed_frames"], "timings_ms": summary["timings_ms"],
            "frames": summary["frames"]}


def _progress(label: str):
    def step(done, total, record):
        print(f"\r{label}: {done}/{total or '?'} frames", end="", file=sys.stderr, flush=True)
    return step


def evaluate_dvrk(root: str | Path, weights: str | Path | None, out: str | Path,
                  overlay: bool = True, progress: bool = True,
                  shaft_diameter_mm: float | None = None,
                  complete_masks: bool = True) -> dict:
    """The dVRK pairs through `track` (left and right views, --rectified from
    annotations.json): per pair, the found tip nearest the clicked left tip, whether it lies
    within 20 px at 720 px (scaled to the width), its 3D position; and the RMS (mm) of a rigid
    fit of the correct tips' 3D positions to the robot's tip positions, beside the same fit
    of the hand clicks triangulated. shaft_diameter_mm: `track --shaft-diameter-mm` (None: no
    check). complete_masks: False for `track --no-complete-masks`."""
    from endo_drake.vision import track
    from endo_drake.vision.segmentation import Segmenter
    from endo_drake.vision.stereo import triangulate
    root = Path(root)
    ann = json.loads((root / "annotations.json").read_text())
    cal = ann["calibration"]
    k = (cal["fx"], cal["fy"], cal["cx"], cal["cy"], cal["baseline_m"])
    pairs = ann["pairs"]
    out = Path(out)
    lefts, rights = out / "left", out / "right"
    for folder in (lefts, rights):
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.iterdir():
            old.unlink()
    # the pairs in the annotations' order, as links the readers sort by name
    for n, pair in enumerate(pairs):
        for folder, key in ((lefts, "left"), (rights, "right")):
            (folder / f"{n:04d}{Path(pair[key]).suffix}").symlink_to((root / pair[key])
                                                                     .resolve())
    source = track.open_frames(str(lefts), str(rights))
    intrinsics = track.parse_rectified(",".join(str(v) for v in k))
    tracker = track.Tracker(Segmenter.load(weights), intrinsics, fps=1.0,
                            shaft_diameter_m=None if shaft_diameter_mm is None
                            else shaft_diameter_mm / 1000.0,
                            complete_masks=complete_masks)
    track.run_track(source, tracker, out, overlay=overlay,
                    progress=_progress("dvrk") if progress else None,
                    inputs={"left": str(root), "weights": str(weights),
                            "shaft_diameter_mm": shaft_diameter_mm})
    if progress:
        print(file=sys.stderr)
    records = json.loads((out / "tips.json").read_text())["frames"]
    width = int(cal["image_size"][0])
    radius = TIP_TOLERANCE_PX_AT_720 * width / 720.0
    rows, auto, robot, hand = [], [], [], []
    for pair, rec in zip(pairs, records, strict=True):
        click = np.asarray(pair["tip_left_px"], float)
        best, best_d = None, np.inf
        for inst in rec["instruments"]:
            for j, tip in enumerate(inst["tips"]):
                d = float(np.hypot(*(np.asarray(tip) - click)))
                if d < best_d:
                    xyz = None if inst["tips_xyz_m"] is None else inst["tips_xyz_m"][j]
                    best, best_d = (tip, xyz), d
        ok = best is not None and best_d <= radius
        rows.append({"pair": pair["pair"], "status": rec["status"],
                     "error_px": None if best is None else round(best_d, 2), "correct": ok,
                     "xyz_m": None if best is None else best[1]})
        p_robot = np.asarray(pair["psm_pose_in_robot_base"], float)[:3, 3]
        d_hand = pair["tip_left_px"][0] - pair["tip_right_px"][0]
        hand.append(triangulate(pair["tip_left_px"], d_hand, *k))
        robot.append(p_robot)
        auto.append(np.asarray(best[1], float) if ok and best[1] is not None
                    else np.full(3, np.nan))
    auto, robot, hand = np.array(auto), np.array(robot), np.array(hand)
    with_3d = int(np.all(np.isfinite(auto), axis=1).sum())
    return {"pairs": len(rows), "correct_within_px": radius,
            "correct": sum(r["correct"] for r in rows), "correct_with_3d": with_3d,
            "rms_mm": 1e3 * rigid_fit_rms(auto, robot) if with_3d >= 4 else None,
            "hand_clicks_rms_mm": 1e3 * rigid_fit_rms(hand, robot),
            "median_error_px": float(np.median([r["error_px"] for r in rows
                                                if r["error_px"] is not None] or [np.nan])),
            "per_pair": rows}
