"""Where the loop is stable, and how well it tracks: `endo-drake analyze stability`.

For a grid of latency (0 to 600 ms), fixture stiffness (0.05 to 1 N/mm), servo gain and
measurement rate: the spectral radius of the linearized loop (stability.linearize; stable iff
< 1), the damping of its dominant mode, the largest stable gain (bisection), and, from the
nonlinear analysis loop, step responses (overshoot, settling time, time at the speed limit) at
the paper's operating point (340 ms, 9 Hz, 0.3 N/mm, 2 cm/s) and at one 60 Hz frame.
Writes stability.json (the contract of `--json`), stability_region.png, step_responses.png,
stability.md.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from endo_drake.scenario import Scenario
from endo_drake.stability import (
    AnalysisModel,
    LoopPoint,
    MakeAnalysisLoop,
    damping_of,
    linearize,
    max_stable_gain,
    spectral_radius,
    step_response,
)

__all__ = ["main", "operating_point", "region"]

PAPER = LoopPoint(delay_s=0.34, rate_hz=9.0, stiffness_n_per_mm=0.3, gain_per_s=1.0)
ONE_FRAME_60HZ = dataclasses.replace(PAPER, delay_s=1.0 / 60.0, rate_hz=60.0)


def operating_point(model: AnalysisModel, point: LoopPoint) -> dict:
    """Spectral radius, stability and dominant damping at a point."""
    A = linearize(*MakeAnalysisLoop(model, point))
    rho = spectral_radius(A)
    return {"delay_s": point.delay_s, "rate_hz": point.rate_hz,
            "stiffness_n_per_mm": point.stiffness_n_per_mm, "gain": point.gain_per_s,
            "spectral_radius": rho, "stable": bool(rho < 1.0),
            "dominant_damping": damping_of(A, point.period), "states": int(A.shape[0])}


def region(model: AnalysisModel, delays, stiffnesses, rates, progress: bool = True
           ) -> list[dict]:
    """max_stable_gain over delay x stiffness x rate."""
    rows = []
    total = len(delays) * len(stiffnesses) * len(rates)
    for rate in rates:
        for k in stiffnesses:
            for d in delays:
                point = dataclasses.replace(PAPER, delay_s=float(d), rate_hz=float(rate),
                                            stiffness_n_per_mm=float(k))
                rows.append({"delay_s": float(d), "rate_hz": float(rate),
                             "stiffness_n_per_mm": float(k),
                             "gain": max_stable_gain(model, point)})
                if progress:
                    print(f"\rstability region {len(rows)}/{total}", end="", file=sys.stderr,
                          flush=True)
    if progress:
        print(file=sys.stderr)
    return rows


def _plots(rows, steps, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    curves = [
        (axes[0], "stability region at 9 Hz: stable below each curve",
         [(f"{k:g} N/mm", [r for r in rows if r["rate_hz"] == 9.0
                           and r["stiffness_n_per_mm"] == k])
          for k in sorted({r["stiffness_n_per_mm"] for r in rows if r["rate_hz"] == 9.0})],
         [(340, "k*", "paper (340 ms, 9 Hz, gain 1)")]),
        (axes[1], "0.3 N/mm, by measurement rate",
         [(f"{rate:g} Hz", [r for r in rows if r["rate_hz"] == rate
                            and r["stiffness_n_per_mm"] == 0.3])
          for rate in sorted({r["rate_hz"] for r in rows})],
         [(340, "k*", "paper"), (1000 / 60, "r*", "one 60 Hz frame")]),
    ]
    for ax, title, lines, marks in curves:
        for label, sel in lines:
            if sel:
                ax.plot([1000 * r["delay_s"] for r in sel], [r["gain"] for r in sel], "o-",
                        ms=3, label=label)
        for x, style, label in marks:
            ax.plot([x], [PAPER.gain_per_s], style, ms=12, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("latency (ms)")
        ax.set_ylabel("largest stable gain (1/s)")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "stability_region.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, r in steps.items():
        ax.plot(r["t"], 1000 * np.asarray(r["error_m"]), label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("||s - s*|| (mm)")
    ax.set_title("step responses: the target jumps 2 cm sideways (2 cm/s limit)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "step_responses.png", dpi=110)
    plt.close(fig)


def main(scenario: Scenario, out: str | Path, quick: bool = False,
         json_path: str | Path | None = None, figures: str | Path | None = None) -> dict:
    """Run the study (module docstring); returns the JSON contract plus the grids."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = AnalysisModel.from_scenario(scenario)
    delays = np.linspace(0.0, 0.6, 4 if quick else 19)
    stiffnesses = (0.05, 0.3, 1.0) if quick else (0.05, 0.1, 0.3, 0.6, 1.0)
    rates = (9.0, 60.0) if quick else (9.0, 30.0, 60.0)
    rows = region(model, delays, stiffnesses, rates)
    # The contract's two required points, exactly.
    required = [{"delay_s": p.delay_s, "rate_hz": p.rate_hz,
                 "stiffness_n_per_mm": p.stiffness_n_per_mm,
                 "gain": max_stable_gain(model, p)} for p in (PAPER, ONE_FRAME_60HZ)]
    gains = (0.5, 1.0, 2.0, 4.0) if quick else (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 8.0)
    grid = []
    for g in gains:
        for r, d in ((9.0, 0.34), (60.0, 1.0 / 60.0)):
            point = dataclasses.replace(PAPER, gain_per_s=g, rate_hz=r, delay_s=d)
            row = operating_point(model, point)
            if row["stable"]:  # the nonlinear variant's step response at the speed limit
                step = step_response(model, dataclasses.replace(point, speed_limit_m_s=0.02),
                                     duration=15.0)
                row.update({k: step[k] for k in ("overshoot", "settling_time_s",
                                                 "saturation_time_s", "converged")})
            grid.append(row)
    limited = dataclasses.replace(PAPER, speed_limit_m_s=0.02)
    steps = {
        "paper: 340 ms, 9 Hz, gain 1": step_response(model, limited, duration=12.0),
        "one 60 Hz frame, gain 1": step_response(
            model, dataclasses.replace(limited, delay_s=1 / 60, rate_hz=60.0), duration=12.0),
        f"one 60 Hz frame, gain {required[1]['gain'] / 3:.1f} (a third of the limit)":
            step_response(model, dataclasses.replace(
                limited, delay_s=1 / 60, rate_hz=60.0, gain_per_s=required[1]["gain"] / 3),
                duration=12.0),
    }
    result = {"operating_point": {k: v for k, v in operating_point(model, PAPER).items()
                                  if k in ("delay_s", "rate_hz", "stiffness_n_per_mm", "gain",
                                           "spectral_radius", "stable")},
              "max_stable_gain": required + rows,
              "grid": grid,
              "step_responses": {k: {m: v for m, v in r.items() if m not in ("t", "error_m")}
                                 for k, r in steps.items()},
              "tip_inertia_kg": model.inertia.tolist(),
              "seconds": time.perf_counter() - t0}
    _plots(rows, steps, out)
    if figures is not None:
        Path(figures).mkdir(parents=True, exist_ok=True)
        _plots(rows, steps, Path(figures))
    (out / "stability.json").write_text(json.dumps(result, indent=1) + "\n")
    if json_path is not None:
        Path(json_path).write_text(json.dumps(result, indent=1) + "\n")
    lines = ["| latency | rate | stiffness | largest stable gain |", "|---|---|---|---|"]
    lines += [f"| {1000 * r['delay_s']:.1f} ms | {r['rate_hz']:g} Hz | "
              f"{r['stiffness_n_per_mm']:g} N/mm | {r['gain']:.2f} 1/s |" for r in required]
    lines += ["", "| latency | rate | gain | spectral radius | dominant damping | overshoot | "
              "settling (2 %) | at the speed limit |", "|---|---|---|---|---|---|---|---|"]
    for r in grid:
        step = (f"{100 * r['overshoot']:.0f} % | {r['settling_time_s']:.2f} s | "
                f"{r['saturation_time_s']:.2f} s" if "overshoot" in r else "- | - | -")
        lines.append(f"| {1000 * r['delay_s']:.1f} ms | {r['rate_hz']:g} Hz | {r['gain']:g} | "
                     f"{r['spectral_radius']:.4f} | {r['dominant_damping']:.2f} | {step} |")
    (out / "stability.md").write_text("\n".join(lines) + "\n")
    op = result["operating_point"]
    print(f"paper's point: spectral radius {op['spectral_radius']:.4f} "
          f"({'stable' if op['stable'] else 'unstable'}); largest stable gain "
          f"{required[0]['gain']:.2f} 1/s at 340 ms / 9 Hz, {required[1]['gain']:.2f} 1/s at "
          f"16.7 ms / 60 Hz ({result['seconds']:.0f} s)")
    return result
