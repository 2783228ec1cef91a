"""The simulated station's speed and fixture: `endo-drake analyze station`.

Real-time factor (median over runs) of the station alone and with both cameras rendering at
10 and 30 Hz, the RCM deviation while the tip moves at the speed limit, and the picture of one
rendered left image beside its label image.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import Simulator

from endo_drake.scenario import Scenario, load_scenario
from endo_drake.stations.sim import MakeSimStation, fix_inputs

__all__ = ["main", "rcm_at_speed_limit", "real_time_factor", "snapshot"]


def _context(station, v=(0.0, 0.0, 0.0)):
    ctx = station.CreateDefaultContext()
    fix_inputs(station, ctx, tip_velocity=v)
    return ctx


def real_time_factor(scenario: Scenario, duration: float = 2.0, runs: int = 3) -> float:
    """Median simulated / wall time of the station holding still."""
    station = MakeSimStation(scenario)
    factors = []
    for _ in range(runs):
        sim = Simulator(station, _context(station))
        sim.Initialize()
        t0 = time.perf_counter()
        sim.AdvanceTo(duration)
        factors.append(duration / (time.perf_counter() - t0))
    return float(np.median(factors))


def rcm_at_speed_limit(scenario: Scenario, duration: float = 3.0) -> dict:
    """Max RCM deviation (m) and tip speeds while commanding more than the speed limit."""
    station = MakeSimStation(scenario)
    ctx = _context(station, (0.05, 0.02, 0.0))
    sim = Simulator(station, ctx)
    tips, rcm = [], []
    for k in range(61):
        sim.AdvanceTo(duration * k / 60)
        tips.append(station.GetOutputPort("tip_pose").Eval(ctx).translation().copy())
        rcm.append(station.GetOutputPort("rcm_deviation").Eval(ctx)[0])
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) / (duration / 60)
    return {"max_rcm_deviation_m": float(max(rcm)), "max_speed_m_s": float(speeds.max()),
            "median_speed_m_s": float(np.median(speeds[20:]))}


def snapshot(scenario: Scenario, path: Path) -> Path:
    """The left image and its label image (labels in random colours), side by side."""
    station = MakeSimStation(scenario)
    ctx = _context(station)
    Simulator(station, ctx).AdvanceTo(0.05)
    img = station.GetOutputPort("left_image").Eval(ctx).data[..., :3]
    label = station.GetOutputPort("left_label_image").Eval(ctx).data[..., 0].astype(np.int64)
    lut = np.random.default_rng(3).integers(60, 255, (65536, 3)).astype(np.uint8)
    lut[np.unique(label[label > 30000])] = 0  # empty / background labels black
    sheet = np.hstack([cv2.cvtColor(img, cv2.COLOR_RGB2BGR), lut[label % 65536]])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.resize(sheet, None, fx=1.5, fy=1.5,
                                      interpolation=cv2.INTER_NEAREST))
    return path


def main(out_dir: Path, figures_dir: Path | None = None) -> dict:
    """Measure, print, write JSON (and the picture into figures_dir when given)."""
    base = load_scenario("default")
    results = {}
    for label, overrides in (("station alone", {"station.render_cameras": False}),
                             ("cameras at 10 Hz", {"station.render_rate_hz": 10.0}),
                             ("cameras at 30 Hz", {"station.render_rate_hz": 30.0})):
        print(f"  {label} ...", file=sys.stderr, flush=True)
        results[label] = real_time_factor(load_scenario("default", overrides=overrides))
    rcm = rcm_at_speed_limit(load_scenario("default",
                                           overrides={"station.render_cameras": False}))
    lines = ["| station | real-time factor (median of 3 runs of 2 s) |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in results.items()]
    lines += ["", f"At the speed limit ({100 * base.servo.tip_speed_limit_m_per_s:g} cm/s): "
              f"max RCM deviation {1000 * rcm['max_rcm_deviation_m']:.3f} mm, tip speed max "
              f"{100 * rcm['max_speed_m_s']:.2f} cm/s, median {100 * rcm['median_speed_m_s']:.2f} "
              "cm/s (50 ms samples)."]
    table = "\n".join(lines) + "\n"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "station.md").write_text(table)
    (out_dir / "station.json").write_text(json.dumps({"rtf": results, "rcm": rcm}, indent=2))
    print(table, end="")
    if figures_dir is not None:
        print(f"figure: {snapshot(base, figures_dir / 'sim_left_image_and_labels.png')}")
    return {"rtf": results, "rcm": rcm}
