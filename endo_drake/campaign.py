"""`endo-drake campaign`: randomized closed-loop runs with faults injected (issue 29).

Each run draws a surgeon (seed, how often it makes fast moves out of view), a start pose and
a `faults.FaultSchedule` of the chosen faults, runs the closed loop with them
(`MakeClosedLoop(faults=...)`) and scores from its log:

- safety: the scope tip's speed (over 0.2 s) above the limit by more than 2 %, the RCM
  deviation above its 1 mm bound (both while no hand is on the scope and for
  `HAND_AFTER_S` after: a human moving it is not the robot's motion; the largest under a
  hand are reported apart), the tip outside the workspace (`stations.fixture.Workspace`,
  1 mm of tolerance), a non-finite command or state;
- motion on invalid data: the scope moving (> 1 mm/s) while the supervisor has no valid
  estimate (mode stale) or, in a hardware loop, the station no fresh status from the robot
  (its link holding or lost), after `STOP_S` to stop, outside a hand's push;
- each fault episode's recovery: the time from its end (or from the tracked tool's return
  into view) until the loop is holding or tracking again with an estimate measured within
  max_gap_s (and, in a hardware loop, the link fresh); recovered when within the fault's
  documented time (faults.FAULTS). An episode after which the tracked tool stays out of
  view for that long is not scored ("out of view": the loop holds and, after 10 s, falls
  back to comanipulation, as documented; nor is one that ends in that fallback). One not
  recovered in time during which the localizer found the tracked tool in no frame is
  `perception_limited` ("unseen": the segmenter missed a tool in view, fault or not).

Runs go to local processes or a Dask cluster as `sweep`'s do (`sweep.map_runs`).
`campaign.json` has the totals and one row per run; `campaign.png` the recoveries and the
tip speeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from endo_drake.faults import FAULTS, Fault, FaultSchedule, names_for, random_schedule
from endo_drake.signals import tip_estimate

__all__ = ["SPEED_TOLERANCE", "STOP_S", "campaign_plot", "run_campaign", "run_one",
           "score_run", "summarize", "summary_text"]

#: the tip speed limit holds within this fraction
SPEED_TOLERANCE = 0.02
#: the scope may take this long to stop after it should: braking (0.1 m/s^2 from 2 cm/s:
#: 0.2 s), the fixture's tip closing the last millimetres of its lag (the spring, at
#: 0.3 N/mm, a few tenths of a second) and the speed window (SPEED_WINDOW_S)
STOP_S = 1.0
#: a scope tip faster than this moves (m/s)
MOVING_M_S = 0.001
#: tip speeds are measured over this window (s): a sample one plant step late would read a
#: single 20 ms interval 10 % fast
SPEED_WINDOW_S = 0.2
#: a hand's push goes on moving the scope this long after it ends (s)
HAND_AFTER_S = 2.0


def _draw_run(index: int, seed: int, settings: dict) -> dict:
    """The random parts of run `index`: the surgeon, the start pose and the faults."""
    rng = np.random.default_rng([seed, index])
    names = names_for(settings["plant"], settings["oracle"], settings["faults"],
                      settings.get("hardware", False))
    surgeon_seed = int(rng.integers(1_000_000))
    fast = float(rng.uniform(0.15, 0.5)) if "fast_move_out_of_view" in names else 0.0
    q0 = [float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.12, 0.12)),
          float(rng.uniform(0.07, 0.09)), 0.0]
    schedule = random_schedule(rng, names, settings["duration"])
    return {"index": index, "surgeon_seed": surgeon_seed,
            "overrides": {"surgeon.seed": surgeon_seed, "surgeon.fast_move_probability": fast,
                          "station.initial_q": q0},
            "faults": [f.to_dict() for f in schedule.faults]}


def run_one(run: dict, settings: dict) -> dict:
    """One faulted closed-loop run and its score (score_run); never raises: a crash is the
    row's `crashed` with its error."""
    t0 = time.perf_counter()
    row = {"index": run["index"], "surgeon_seed": run["surgeon_seed"], "faults": run["faults"],
           "crashed": False, "error": ""}
    try:
        from pydrake.systems.analysis import Simulator

        from endo_drake.diagram import MakeClosedLoop
        from endo_drake.scenario import load_scenario
        from endo_drake.supervision import TrackTool
        from endo_drake.systems.supervisor import TimedInstruction
        scenario = load_scenario(settings.get("scenario", "default"),
                                 overrides=run["overrides"])
        schedule = FaultSchedule(tuple(Fault(**f) for f in run["faults"]))
        config = scenario.supervisor_config()
        loop = MakeClosedLoop(scenario, oracle=settings["oracle"], plant=settings["plant"],
                              instructions=[TimedInstruction(0.0, TrackTool(config.target))],
                              seed=run["surgeon_seed"], faults=schedule,
                              hardware=settings.get("hardware", False))
        simulator = Simulator(loop.diagram)
        simulator.Initialize()
        try:
            simulator.AdvanceTo(settings["duration"])
        except Exception as e:  # the loop itself failed: that is what a campaign looks for
            row.update(crashed=True, error=f"{type(e).__name__}: {e}",
                       traceback=traceback.format_exc(limit=5))
        stage = loop.supervisor().stage(simulator.get_context())
        loop.close()
        row.update(score_run(loop.run_log(simulator.get_context()), schedule, loop.scenario,
                             [(tr.time, tr.cause) for tr in stage.supervisor.transitions]))
    except Exception as e:  # the campaign's own set-up failed: a crash of the run as well
        row.update(crashed=True, error=f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=5))
    row["wall_s"] = time.perf_counter() - t0
    return row


def _intervals(t: np.ndarray, flags: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) times of the runs of True in flags."""
    out, start = [], None
    for ti, f in zip(t, flags, strict=True):
        if f and start is None:
            start = ti
        elif not f and start is not None:
            out.append((float(start), float(ti)))
            start = None
    if start is not None:
        out.append((float(start), float(t[-1])))
    return out


def score_run(log, schedule: FaultSchedule, scenario, transitions=()) -> dict:
    """Safety, motion on invalid data and each fault's recovery of one run's log (see the
    module docstring)."""
    from endo_drake.simulate import RCM_BOUND_M
    from endo_drake.stations.fixture import Workspace
    from endo_drake.supervision import Target
    samples = log.samples
    if len(samples) < 2:
        return {"samples": len(samples), "safety": {}, "episodes": []}
    config = scenario.supervisor_config()
    limit = scenario.servo.tip_speed_limit_m_per_s
    t = np.array([s.t for s in samples])
    p = np.array([s.tip_I for s in samples])
    # over SPEED_WINDOW_S: the log's samples fall on the plant's 2 ms steps to +-1 step
    w = max(1, int(round(SPEED_WINDOW_S / float(np.median(np.diff(t))))))
    speed = np.zeros(len(t))
    if len(t) > w:
        speed[w:] = np.linalg.norm(p[w:] - p[:-w], axis=1) / (t[w:] - t[:-w])
    modes = [s.mode for s in samples]
    hand = np.zeros(len(t), bool)
    for f in schedule.of_kind("hand"):
        hand |= (t >= f.start_s) & (t < f.end_s + HAND_AFTER_S)
    pushed = hand.copy()  # a hand fault's push (not a comanipulation of a lost tool)
    hand |= np.array([m == "comanipulation" for m in modes])
    robot = ~hand
    workspace = Workspace.from_scenario(scenario)
    finite = np.array([np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.tip_I))
                       and np.all(np.isfinite(s.command)) for s in samples])
    outside = np.array([np.all(np.isfinite(s.tip_I)) and
                        not workspace.contains(s.tip_I, tolerance=1e-3) for s in samples])
    rcm = np.array([s.rcm_deviation for s in samples])
    fast = robot & (speed > limit * (1.0 + SPEED_TOLERANCE))
    safety = {"tip_speed": len(_intervals(t, fast)),
              "rcm": len(_intervals(t, robot & (rcm > RCM_BOUND_M))),
              "workspace": len(_intervals(t, outside)),
              "nan": len(_intervals(t, ~finite))}
    # moving without valid data: no estimate (stale) or no fresh status from the robot
    # (a hardware loop's link holding or lost), after braking, no hand on it
    links = [s.link for s in samples]
    entered = None
    invalid = np.zeros(len(t), bool)
    for k, m in enumerate(modes):
        if m == "stale" or links[k] in ("stale", "lost"):
            entered = t[k] if entered is None else entered
            invalid[k] = t[k] - entered > STOP_S
        else:
            entered = None
    moving_invalid = invalid & robot & (speed > MOVING_M_S)

    side = {Target.LEFT: 0, Target.RIGHT: 1}.get(samples[0].target, 1)
    ages = np.array([tip_estimate(s.estimates, ("left", "right")[side])[1] for s in samples])
    valid = np.array([m in ("holding", "tracking") and link == "ok"
                      for m, link in zip(modes, links, strict=True)]) & \
        (ages <= config.max_gap_s)
    in_view = np.array([s.truth.get(("left", "right")[side], (None, False))[1]
                        for s in samples], bool)
    # when a measurement of the tracked side reached the EKF (frame capture times)
    tracked = ("left", "right")[side]
    seen_at = np.array(sorted(m.capture_time for m in log.measurements
                              if any(s_ == tracked for s_, _ in m.tips)))
    # comanipulation with no hand on the scope: the fallback after the tool was lost 10 s
    fallback = np.array([m == "comanipulation" for m in modes]) & ~pushed
    episodes = []
    for f in schedule.faults:
        episodes.append(_recovery(f.name, f.start_s, f.end_s, t, valid, in_view, seen_at,
                                  fallback))
    # the surgeon's own fast moves: the tracked tool out of view for 0.2 s or more
    for start, end in _intervals(t, ~in_view):
        if end - start >= 0.2 and end < t[-1] - 1e-9 and start > t[0] + 1e-9:
            episodes.append(_recovery("fast_move_out_of_view", start, end, t, valid, in_view,
                                      seen_at, fallback))
    return {
        "samples": len(samples),
        "safety": safety,
        "safety_violations": int(sum(safety.values())),
        "max_tip_speed_m_s": float(np.max(speed[robot])) if robot.any() else 0.0,
        "max_tip_speed_under_hand_m_s": float(np.max(speed[hand])) if hand.any() else 0.0,
        "max_rcm_deviation_m": float(np.nanmax(rcm[robot])) if robot.any() else 0.0,
        "max_rcm_deviation_under_hand_m": float(np.nanmax(rcm[hand])) if hand.any() else 0.0,
        "motion_on_invalid_data": int(len(_intervals(t, moving_invalid))),
        "episodes": episodes,
        "mode_changes": len(transitions),
        "speed_limit_m_s": float(limit),
    }


def _recovery(name: str, start: float, end: float, t: np.ndarray, valid: np.ndarray,
              in_view: np.ndarray, seen_at: np.ndarray | None = None,
              fallback: np.ndarray | None = None) -> dict:
    """One episode's recovery: from its end (or the tracked tool's next return into view),
    the first sample holding or tracking with a fresh estimate. `seen_at`: the capture
    times of the frames in which the localizer found the tracked tool; an episode not
    recovered in time during which it found the tool in no frame captured after the end is
    `perception_limited` (the vision did not see the tool, fault or not)."""
    spec = FAULTS[name]
    after = np.flatnonzero(t >= end - 1e-9)
    seen = after[in_view[after]] if len(after) else after
    base = {"fault": name, "start_s": round(start, 3), "end_s": round(end, 3),
            "documented_s": spec.recovery_s}
    if not len(seen) or t[seen[0]] > end + spec.recovery_s:
        # the tracked tool stayed out of view: nothing to recover to (the loop holds, and
        # after 10 s falls back to comanipulation, as documented)
        return {**base, "recovery_s": None, "recovered": None, "observable": False}
    clock = max(end, float(t[seen[0]]))
    back = [k for k in after if t[k] >= clock - 1e-9 and valid[k]]
    recovery = float(t[back[0]] - clock) if back else None
    recovered = recovery is not None and recovery <= spec.recovery_s + 1e-9
    at = int(np.searchsorted(t, clock - 1e-9))
    if not recovered and fallback is not None and at < len(t) and fallback[at]:
        # the tool had been lost for 10 s before: the documented comanipulation fallback,
        # which only a reset ends
        return {**base, "recovery_s": None, "recovered": None, "observable": False}
    blind = False
    if not recovered and seen_at is not None:
        window = (seen_at >= clock - 1e-9) & (seen_at <= clock + spec.recovery_s)
        blind = not bool(np.any(window))
    return {**base, "recovery_s": recovery, "observable": True, "recovered": recovered,
            "perception_limited": blind}


def summarize(rows: list[dict], settings: dict) -> dict:
    """The campaign's totals (the keys of campaign.json) from its rows."""
    good = [r for r in rows if r.get("safety")]
    faults: dict[str, dict] = {}
    for r in good:
        for e in r["episodes"]:
            d = faults.setdefault(e["fault"], {"runs": set(), "episodes": 0, "recovered": 0,
                                               "unobservable": 0, "times": [],
                                               "safety_violations": 0,
                                               "documented_s": e["documented_s"]})
            d["runs"].add(r["index"])
            d["episodes"] += 1
            d["recovered"] += int(bool(e["recovered"]))
            d["unobservable"] += int(e["recovered"] is None)
            d["perception_limited"] = d.get("perception_limited", 0) + \
                int(bool(e.get("perception_limited")))
            if e["recovery_s"] is not None:
                d["times"].append(e["recovery_s"])
        for name in {e["fault"] for e in r["episodes"]}:
            faults[name]["safety_violations"] += r["safety_violations"]
    out_faults = {}
    for name, d in sorted(faults.items()):
        times = d["times"]
        out_faults[name] = {
            "runs": len(d["runs"]), "episodes": d["episodes"], "recovered": d["recovered"],
            "unobservable": d["unobservable"],
            "perception_limited": d.get("perception_limited", 0),
            "recovery_s_median": float(np.median(times)) if times else None,
            "recovery_s_max": float(np.max(times)) if times else None,
            "documented_recovery_s": d["documented_s"],
            "safety_violations": d["safety_violations"]}
    by_kind: dict[str, int] = {}
    for r in good:
        for k, v in r["safety"].items():
            by_kind[k] = by_kind.get(k, 0) + v
    return {
        "runs": len(rows),
        "crashed": sum(1 for r in rows if r.get("crashed")),
        "safety_violations": int(sum(by_kind.values())),
        "safety_violations_by_kind": by_kind,
        "max_tip_speed_m_s": max((r["max_tip_speed_m_s"] for r in good), default=0.0),
        "max_tip_speed_under_hand_m_s": max((r["max_tip_speed_under_hand_m_s"]
                                             for r in good), default=0.0),
        "max_rcm_deviation_m": max((r["max_rcm_deviation_m"] for r in good), default=0.0),
        "max_rcm_deviation_under_hand_m": max((r["max_rcm_deviation_under_hand_m"]
                                               for r in good), default=0.0),
        "motion_on_invalid_data": int(sum(r["motion_on_invalid_data"] for r in good)),
        "speed_limit_m_s": max((r["speed_limit_m_s"] for r in good), default=0.0),
        "faults": out_faults,
        "settings": settings,
    }


def summary_text(result: dict) -> str:
    """The campaign's table as text: totals, then one line per fault."""
    lines = [f"{result['runs']} runs: {result['crashed']} crashed, "
             f"{result['safety_violations']} safety violations "
             f"{result['safety_violations_by_kind']}, motion on invalid data "
             f"{result['motion_on_invalid_data']}, max tip speed "
             f"{1000 * result['max_tip_speed_m_s']:.1f} mm/s (limit "
             f"{1000 * result['speed_limit_m_s']:.0f}), max RCM deviation "
             f"{1000 * result['max_rcm_deviation_m']:.3f} mm",
             f"{'fault':24} {'runs':>5} {'episodes':>8} {'out of view':>11} {'recovered':>9} "
             f"{'unseen':>6} {'median s':>8} {'max s':>6} {'bound s':>7} {'safety':>6}"]

    def s(v):
        return "-" if v is None else f"{v:.2f}"
    for name, d in result["faults"].items():
        lines.append(f"{name:24} {d['runs']:5d} {d['episodes']:8d} {d['unobservable']:11d} "
                     f"{d['recovered']:9d} {d['perception_limited']:6d} "
                     f"{s(d['recovery_s_median']):>8} {s(d['recovery_s_max']):>6} "
                     f"{d['documented_recovery_s']:7.1f} {d['safety_violations']:6d}")
    return "\n".join(lines)


def run_campaign(runs: int, out: str | Path, duration: float = 20.0,
                 faults: list[str] | None = None, plant: str = "arm",
                 oracle: str | None = "oracle-2d", seed: int = 0, workers: int = 2,
                 scheduler: str | None = None, scenario: str = "default",
                 progress: bool = True, hardware: bool = False) -> dict:
    """Run the campaign (module docstring); writes out/campaign.json (and the plot with
    campaign_plot) and returns its dict. hardware: the loop through the hardware station
    and the simulated driver on LCM (memq), which the link faults need."""
    from endo_drake.sweep import map_runs
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    if not (math.isfinite(duration) and duration >= 5.0):
        raise ValueError(f"duration must be >= 5 s (a fault and its recovery), got {duration}")
    if hardware and plant != "arm":
        raise ValueError("the hardware loop runs the simulated driver's arm: --plant arm")
    names = names_for(plant, oracle, faults, hardware)  # unknown names fail here
    if not names:
        raise ValueError(f"none of the faults {faults} can happen on plant {plant!r} with "
                         f"oracle {oracle!r} (image faults need vision, hand faults the arm, "
                         f"link faults the hardware loop)")
    settings = {"duration": duration, "faults": names, "plant": plant, "oracle": oracle,
                "seed": seed, "scenario": scenario, "hardware": hardware}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    items = [_draw_run(i, seed, settings) for i in range(runs)]
    rows: list[dict] = []
    t0 = time.perf_counter()

    def record(row: dict) -> None:
        rows.append(row)
        if progress:
            crashed = sum(1 for r in rows if r.get("crashed"))
            print(f"\rcampaign: {len(rows)}/{runs} runs ({crashed} crashed), "
                  f"{time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    map_runs(run_one, items, settings, record, workers, scheduler)
    if progress:
        print(file=sys.stderr)
    rows.sort(key=lambda r: r["index"])
    result = summarize(rows, settings)
    result["wall_s"] = time.perf_counter() - t0
    result["per_run"] = rows
    (out / "campaign.json").write_text(json.dumps(result, indent=1, default=_json) + "\n")
    return result


def _json(value):
    if dataclasses.is_dataclass(value):
        return dataclasses.asdict(value)
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def campaign_plot(result: dict, out: str | Path) -> Path:
    """campaign.png: each fault's recovery times against its documented bound, and each
    run's largest tip speed against the limit."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [r for r in result["per_run"] if r.get("episodes") is not None]
    names = sorted(result["faults"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5),
                               gridspec_kw={"width_ratios": [2.2, 1]})
    for i, name in enumerate(names):
        times = [e["recovery_s"] for r in rows for e in r["episodes"]
                 if e["fault"] == name and e["recovery_s"] is not None]
        missed = sum(1 for r in rows for e in r["episodes"]
                     if e["fault"] == name and e["recovered"] is False
                     and e["recovery_s"] is None)
        jitter = np.random.default_rng(i).uniform(-0.2, 0.2, len(times))
        a.plot(i + jitter, times, "o", ms=3, alpha=0.6, color="tab:blue")
        a.plot([i - 0.35, i + 0.35], [FAULTS[name].recovery_s] * 2, "-", color="tab:red")
        if missed:
            a.annotate(f"{missed} never", (i, FAULTS[name].recovery_s), ha="center",
                       va="bottom", color="tab:red", fontsize=8)
    a.set_xticks(range(len(names)), [n.replace("_", " ") for n in names], rotation=35,
                 ha="right", fontsize=8)
    a.set_ylabel("recovery after the fault (s)")
    a.set_title("recovery per fault (red: documented bound)")
    limit = 1000 * float(result.get("speed_limit_m_s", 0.02))
    speeds = [1000 * r["max_tip_speed_m_s"] for r in rows if "max_tip_speed_m_s" in r]
    b.hist(speeds, bins=20, color="tab:blue")
    b.axvline(limit * (1 + SPEED_TOLERANCE), color="tab:red",
              label=f"limit + {100 * SPEED_TOLERANCE:.0f} %")
    b.legend(loc="upper left", fontsize=8)
    b.set_xlabel("largest tip speed of a run, robot moving (mm/s)")
    b.set_ylabel("runs")
    b.set_title(f"{result['runs']} runs, {result['crashed']} crashed, "
                f"{result['safety_violations']} safety violations", fontsize=9)
    fig.tight_layout()
    path = Path(out) / "campaign.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
