"""Stereo on real pairs: `endo-drake analyze stereo` on ../shared/realdata/dvrk-stereo-tips.

For each of the 50 rectified dVRK pairs, the hand-clicked left tip is matched in the right
image by NCC (vision.stereo.match_disparity); we compare the disparity with the hand-clicked
one, triangulate, fit a rigid transform to the robot's own tip positions (PSM2, robot base) and
report the RMS residual, beside the same figure for the hand clicks alone.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from endo_drake.paths import REALDATA_DIR
from endo_drake.vision.stereo import match_disparity, triangulate

__all__ = ["DVRK_DIR", "evaluate", "main", "rigid_fit_rms"]

DVRK_DIR = REALDATA_DIR / "dvrk-stereo-tips"


def rigid_fit_rms(A: np.ndarray, B: np.ndarray) -> float:
    """RMS residual (same unit as the points) of the best rigid transform taking A onto B,
    rows with NaN left out (Kabsch)."""
    ok = np.all(np.isfinite(A), axis=1) & np.all(np.isfinite(B), axis=1)
    A, B = A[ok], B[ok]
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    residual = A @ R.T + (cb - R @ ca) - B
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def evaluate(root: Path = DVRK_DIR, window: int = 64) -> dict:
    """Disparity errors against the hand clicks and 3D RMS after a rigid fit to the robot.

    Raises:
        FileNotFoundError: the data set is not there.
    """
    ann = root / "annotations.json"
    if not ann.is_file():
        raise FileNotFoundError(f"{ann} not found: the dVRK stereo set lives in "
                                "../shared/realdata/dvrk-stereo-tips")
    data = json.loads(ann.read_text())
    cal = data["calibration"]
    args = (cal["fx"], cal["fy"], cal["cx"], cal["cy"], cal["baseline_m"])
    rows = []
    for pair in data["pairs"]:
        left = cv2.imread(str(root / pair["left"]))
        right = cv2.imread(str(root / pair["right"]))
        if left is None or right is None:
            raise FileNotFoundError(f"{root / pair['left']} or its right image is unreadable")
        xl, xr = pair["tip_left_px"], pair["tip_right_px"]
        d = match_disparity(left, right, xl, window=window)
        hand = xl[0] - xr[0]
        rows.append({"pair": pair["pair"], "disparity": d.value, "reason": d.reason,
                     "score": d.score, "hand_disparity": hand,
                     "ours_3d": triangulate(xl, d.value, *args),
                     "hand_3d": triangulate(xl, hand, *args),
                     "robot_3d": np.asarray(pair["psm_pose_in_robot_base"])[:3, 3]})
    ok = [r for r in rows if r["reason"] == "ok"]
    errors = np.array([r["disparity"] - r["hand_disparity"] for r in ok])
    robot = np.array([r["robot_3d"] for r in rows])
    return {
        "pairs": len(rows), "matched": len(ok),
        "failures": {r["pair"]: r["reason"] for r in rows if r["reason"] != "ok"},
        "median_abs_disparity_error_px": float(np.median(np.abs(errors))),
        "mean_disparity_error_px": float(np.mean(errors)),
        "rms_3d_ours_m": rigid_fit_rms(np.array([r["ours_3d"] for r in rows]), robot),
        "rms_3d_hand_clicks_m": rigid_fit_rms(np.array([r["hand_3d"] for r in rows]), robot),
        "window_px": window, "rows": rows,
    }


def main(out_dir: Path, window: int = 64, root: Path = DVRK_DIR) -> dict[str, Path]:
    """Run the evaluation, print the figures and write them as JSON and Markdown."""
    result = evaluate(root, window)
    lines = [
        "| pairs matched | median abs. disparity error vs hand clicks (px) | mean error (px) | "
        "3D RMS after rigid fit, ours (mm) | hand clicks alone (mm) |",
        "|---|---|---|---|---|",
        f"| {result['matched']}/{result['pairs']} | "
        f"{result['median_abs_disparity_error_px']:.2f} | {result['mean_disparity_error_px']:+.2f}"
        f" | {1000 * result['rms_3d_ours_m']:.2f} | {1000 * result['rms_3d_hand_clicks_m']:.2f} |",
    ]
    table = "\n".join(lines) + f"\n\nNCC window {window} px; dVRK pairs 640x480.\n"
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"table": out_dir / "stereo_dvrk.md", "json": out_dir / "stereo_dvrk.json"}
    paths["table"].write_text(table)
    summary = {k: v for k, v in result.items() if k != "rows"}
    summary["per_pair"] = [{"pair": r["pair"], "disparity": r["disparity"], "reason": r["reason"],
                            "hand_disparity": r["hand_disparity"]} for r in result["rows"]]
    paths["json"].write_text(json.dumps(summary, indent=2, default=float) + "\n")
    print(table, end="")
    if result["failures"]:
        print(f"unmatched: {result['failures']}", file=sys.stderr)
    for kind, p in paths.items():
        print(f"{kind}: {p}")
    return paths
