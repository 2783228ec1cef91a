"""Accuracy of the tip EKF against raw stereo triangulation (`endo-drake analyze ekf`).

A static simulated Tipcam (fx = fy = 1400 px at 1920x1080, 1.6 mm baseline: disparity about
28 px at 8 cm) measures a moving tip at 9 Hz with Gaussian pixel noise on (u, v, d). For each
motion we compare the depth RMS error of raw triangulation and of the EKF, and the EKF's image
error; then the error after a 1 s measurement gap, dead reckoning vs holding the last estimate.
Pure numpy; writes ekf_accuracy.md / .json and a figure.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from endo_drake.estimation import EKFNoise, TipEKF, project, triangulate

__all__ = ["TIPCAM", "Motion", "gap_error", "main", "motions", "pooled_errors", "run_motion"]

#: Simulated Tipcam intrinsics: fx, fy, cx, cy (px), baseline (m).
TIPCAM = (1400.0, 1400.0, 960.0, 540.0, 0.0016)
RATE_HZ = 9.0
WARMUP = 20  # samples left out of the RMS while the filter converges


@dataclasses.dataclass(frozen=True)
class Motion:
    """A tip path in {c}: position(t) (m) for an array of times (s)."""

    name: str
    speed_m_s: float  # typical speed, for the table
    position: Callable[[np.ndarray], np.ndarray]


def _circle(freq_hz: float, depth_amp_m: float) -> Callable[[np.ndarray], np.ndarray]:
    w = 2 * np.pi * freq_hz
    return lambda t: np.stack([0.02 * np.cos(w * t), 0.015 * np.sin(w * t),
                               0.08 + depth_amp_m * np.sin(0.5 * w * t)], axis=1)


def _reach(speed: float) -> Callable[[np.ndarray], np.ndarray]:
    """3 s out at `speed`, 3 s still, 3 s back, 3 s still: abrupt starts and stops."""
    d = np.array([0.8, 0.5, 0.33]) / np.linalg.norm([0.8, 0.5, 0.33])

    def position(t: np.ndarray) -> np.ndarray:
        ph = t % 12.0
        s = np.where(ph < 3, ph, np.where(ph < 6, 3.0, np.where(ph < 9, 9.0 - ph, 0.0))) * speed
        return np.array([-0.015, -0.01, 0.075]) + np.outer(s, d)
    return position


def motions() -> list[Motion]:
    """The motions of the study, slow to fast."""
    ellipse = 2 * np.pi * np.sqrt((0.02**2 + 0.015**2) / 2)  # mean circumference, m
    return [
        Motion("ellipse in the image plane", ellipse * 0.08, _circle(0.08, 0.0)),
        Motion("ellipse + 1 cm depth swing", ellipse * 0.08, _circle(0.08, 0.01)),
        Motion("ellipse + depth, faster", ellipse * 0.2, _circle(0.2, 0.01)),
        Motion("ellipse in the image plane, fast", ellipse * 0.3, _circle(0.3, 0.0)),
        Motion("reach and hold (abrupt)", 0.01, _reach(0.01)),
        Motion("reach and hold (abrupt), fast", 0.02, _reach(0.02)),
    ]


def make_ekf(noise: EKFNoise | None = None) -> TipEKF:
    """The EKF of the study: the simulated Tipcam at 9 Hz with the default noise model."""
    fx, fy, cx, cy, b = TIPCAM
    return TipEKF(fx, fy, cx, cy, b, dt=1.0 / RATE_HZ, noise=noise)


def run_motion(motion: Motion, seed: int = 0, duration_s: float = 60.0,
               pixel_noise_px: float = 0.5, noise: EKFNoise | None = None) -> dict:
    """Measure `motion` with noise and filter it. Returns RMS errors and the traces."""
    fx, fy, cx, cy, b = TIPCAM
    rng = np.random.default_rng(seed)
    ekf = make_ekf(noise)
    t = np.arange(round(duration_s * RATE_HZ)) / RATE_HZ
    truth = motion.position(t)
    raw, est = np.zeros_like(truth), np.zeros_like(truth)
    for k, p in enumerate(truth):
        if k:
            ekf.predict()
        z = project(p, fx, fy, cx, cy, b) + rng.normal(0.0, pixel_noise_px, 3)
        ekf.update(z)
        raw[k], est[k] = triangulate(z, fx, fy, cx, cy, b), ekf.position

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e[WARMUP:] ** 2)))

    def pixels(s: np.ndarray) -> np.ndarray:
        return np.array([project(p, fx, fy, cx, cy, b)[:2] for p in s])

    return {"t": t, "truth": truth, "raw": raw, "ekf": est,
            "raw_depth_rms_m": rms(raw[:, 2] - truth[:, 2]),
            "ekf_depth_rms_m": rms(est[:, 2] - truth[:, 2]),
            "raw_image_rms_px": rms(np.linalg.norm(pixels(raw) - pixels(truth), axis=1)),
            "ekf_image_rms_px": rms(np.linalg.norm(pixels(est) - pixels(truth), axis=1)),
            "gated": ekf.counts["gate"], "reinitialized": ekf.counts["reinitialized"]}


def gap_error(speed_m_s: float, gap_s: float = 1.0, seed: int = 0,
              pixel_noise_px: float = 0.5) -> dict:
    """A tip moving at constant speed, measured for 10 s, then not for gap_s: the EKF's error
    at the end of the gap (dead reckoning) vs the error of holding the last estimate, m."""
    fx, fy, cx, cy, b = TIPCAM
    rng = np.random.default_rng(seed)
    ekf = make_ekf()
    direction = np.array([1.0, 0.4, 0.2]) / np.linalg.norm([1.0, 0.4, 0.2])
    start = np.array([-0.02, -0.01, 0.075])
    dt = 1.0 / RATE_HZ
    n_meas, n_gap = round(10.0 * RATE_HZ), round(gap_s * RATE_HZ)
    for k in range(n_meas):
        if k:
            ekf.predict()
        p = start + direction * speed_m_s * k * dt
        ekf.update(project(p, fx, fy, cx, cy, b) + rng.normal(0.0, pixel_noise_px, 3))
    held = ekf.position
    for _ in range(n_gap):
        ekf.predict()
    truth = start + direction * speed_m_s * (n_meas - 1 + n_gap) * dt
    predicted, stale = ekf.position, ekf.stale
    after = ekf.update(project(truth, fx, fy, cx, cy, b))
    return {"speed_m_s": speed_m_s, "gap_s": gap_s,
            "dead_reckoning_error_m": float(np.linalg.norm(predicted - truth)),
            "hold_error_m": float(np.linalg.norm(held - truth)),
            "stale_at_end_of_gap": bool(stale), "first_measurement_after_gap": after.reason}


def pooled_errors(motion: Motion, seeds: int = 4, duration_s: float = 60.0) -> dict:
    """RMS errors of raw triangulation and the EKF pooled over `seeds` runs of `motion`."""
    runs = [run_motion(motion, seed, duration_s) for seed in range(seeds)]
    row: dict = {"motion": motion.name, "speed_m_s": round(motion.speed_m_s, 4)}
    for key in ("raw_depth_rms_m", "ekf_depth_rms_m", "raw_image_rms_px", "ekf_image_rms_px"):
        row[key] = float(np.sqrt(np.mean([r[key] ** 2 for r in runs])))  # equal-length runs
    row["ratio"] = row["raw_depth_rms_m"] / row["ekf_depth_rms_m"]
    row["ratio_min"] = float(min(r["raw_depth_rms_m"] / r["ekf_depth_rms_m"] for r in runs))
    row["gated"] = int(sum(r["gated"] for r in runs))
    return row


def main(out_dir: Path, seeds: int = 4, duration_s: float = 60.0) -> dict[str, Path]:
    """Run the study, print the tables, write the outputs."""
    rows = [pooled_errors(motion, seeds, duration_s) for motion in motions()]
    for row in rows:
        print(f"  {row['motion']}: depth RMS raw {1000 * row['raw_depth_rms_m']:.2f} mm, "
              f"EKF {1000 * row['ekf_depth_rms_m']:.2f} mm", file=sys.stderr, flush=True)
    gaps = [gap_error(v) for v in (0.005, 0.01, 0.02)]

    out_dir.mkdir(parents=True, exist_ok=True)
    lines = ["| motion | speed (cm/s) | depth RMS raw (mm) | depth RMS EKF (mm) | raw / EKF "
             "(pooled, worst seed) | image RMS raw (px) | image RMS EKF (px) | gated |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['motion']} | {100 * r['speed_m_s']:.1f} | "
                     f"{1000 * r['raw_depth_rms_m']:.2f} | {1000 * r['ekf_depth_rms_m']:.2f} | "
                     f"{r['ratio']:.2f}, {r['ratio_min']:.2f} | "
                     f"{r['raw_image_rms_px']:.2f} | {r['ekf_image_rms_px']:.2f} | {r['gated']} |")
    lines += ["", f"RMS pooled over {seeds} seeds of {duration_s:g} s at {RATE_HZ:g} Hz, 0.5 px "
              "noise on u, v and d; 'gated': measurements the Mahalanobis gate rejected.", "",
              "| tip speed (cm/s) | error after a 1 s gap, EKF (mm) | holding the last estimate "
              "(mm) | first measurement after the gap |", "|---|---|---|---|"]
    for g in gaps:
        lines.append(f"| {100 * g['speed_m_s']:.1f} | {1000 * g['dead_reckoning_error_m']:.2f} | "
                     f"{1000 * g['hold_error_m']:.2f} | {g['first_measurement_after_gap']} |")
    table = "\n".join(lines) + "\n"
    paths = {"table": out_dir / "ekf_accuracy.md", "json": out_dir / "ekf_accuracy.json",
             "figure": out_dir / "ekf_accuracy.png"}
    paths["table"].write_text(table)
    paths["json"].write_text(json.dumps({"motions": rows, "gaps": gaps}, indent=2) + "\n")
    _plot(motions()[1], paths["figure"])
    print(table, end="")
    for kind, p in paths.items():
        print(f"{kind}: {p}")
    return paths


def _plot(motion: Motion, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = run_motion(motion, seed=0, duration_s=25.0)
    fig, axs = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, k, label in ((axs[0], 2, "depth z (mm)"), (axs[1], 0, "x (mm)")):
        ax.plot(r["t"], 1000 * r["raw"][:, k], ".", ms=3, color="0.6", label="triangulated")
        ax.plot(r["t"], 1000 * r["ekf"][:, k], color="tab:blue", label="EKF")
        ax.plot(r["t"], 1000 * r["truth"][:, k], color="black", lw=1, label="truth")
        ax.set_ylabel(label)
    axs[0].set_title(f"Tip EKF at 9 Hz, 0.5 px noise: {motion.name}")
    axs[0].legend(fontsize=8)
    axs[1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
