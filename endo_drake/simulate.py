"""`endo-drake simulate`: the closed loop in the simulated trainer, its report, plots and a
Meshcat replay (the paper, "Results and discussion"; the paper's closed-loop metrics).

The simulated surgeon does the LASTT exercise; the endoscope tracks the scenario's target
(the right hand, as in the paper's study) from t = 0. Writes to the output folder:
index.html (open it: the page of the run, endo_drake.run_page), report.json (the contract
keys below), summary.txt, measurements.csv, image_trajectory.png, zone_presence.png,
correction_times.png, depth_over_time.png, tip_path_3d.png, view.webm (the endoscope's view
with the loop's overlay, endo_drake.loop_view; vision loops) and replay.html (the Meshcat
replay; open it in a browser: it needs no server).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from endo_drake.diagram import ClosedLoop, MakeClosedLoop
from endo_drake.loop_options import LoopOptions
from endo_drake.report import (
    MEASUREMENT_COLUMNS,
    RunLog,
    belief_report,
    compute_report,
    measurement_rows,
    tracked_truth,
)
from endo_drake.scenario import Scenario
from endo_drake.signals import tip_estimate
from endo_drake.supervision import TrackTool
from endo_drake.systems.supervisor import TimedInstruction

log = logging.getLogger(__name__)

__all__ = ["PAPER", "RCM_BOUND_M", "TRAINER_WALLS", "LoopRun", "advance_run", "build_run",
           "replay_session", "run_report", "see_through_walls", "simulate", "write_plots",
           "write_run"]

#: the maximum RCM deviation the simulated station guarantees (the scene's bound)
RCM_BOUND_M = 0.001
#: the paper's closed-loop results (its Table / Fig. of the user study)
PAPER = {"image": {"A": 0.46, "B": 0.23, "C": 0.31}, "depth": {"A": 0.66, "B": 0.22, "C": 0.12},
         "correction_time_s": {"image": 3.0, "depth": 2.0}}


class _Progress:
    def __init__(self, duration: float, enabled: bool) -> None:
        self.duration, self.enabled = duration, enabled
        self.start = time.perf_counter()
        self.shown = -1e9

    def show(self, t: float, mode: str) -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.shown < 0.5 and t < self.duration):
            return
        self.shown = now
        wall = now - self.start
        done = int(30 * t / self.duration) if self.duration > 0 else 30
        print(f"\r[{'#' * done}{'-' * (30 - done)}] {t:6.1f}/{self.duration:g} s sim, "
              f"{t / wall if wall > 0 else 0:.2f}x real time, {mode:<14}", end="",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def _advance(simulator, loop, duration: float, progress: bool, chunk_s: float = 0.5,
             chunk_walls: list[float] | None = None) -> tuple[float, bool]:
    """Advance the loop's simulator (its context is the root) to `duration` in chunks, with
    the progress bar (sim time, real-time factor, mode). Ctrl-C stops early. Returns the wall
    time (s) and whether it was interrupted; appends each chunk's wall time to chunk_walls."""
    context = simulator.get_context()
    bar = _Progress(duration, progress)
    wall = time.perf_counter()
    interrupted = False
    try:
        t = context.get_time()
        while t < duration - 1e-9:
            t = min(duration, t + chunk_s)
            started = time.perf_counter()
            simulator.AdvanceTo(t)
            if chunk_walls is not None:
                chunk_walls.append(time.perf_counter() - started)
            bar.show(t, loop.supervisor().stage(context).supervisor.mode.value)
        # the events at the end time (the recorders' last samples among them)
        simulator.AdvancePendingEvents()
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted at %.2f s sim time: reporting what ran", context.get_time())
    wall = time.perf_counter() - wall
    bar.close()
    return wall, interrupted


@dataclasses.dataclass
class LoopRun:
    """A closed loop built for a run (`build_run`) and, once `advance_run` ran it, its
    simulator, wall time (s) and whether Ctrl-C stopped it."""

    loop: ClosedLoop
    options: LoopOptions
    simulator: object
    meshcat: object | None = None
    visualizer: object | None = None
    wall_s: float = 0.0
    interrupted: bool = False

    @property
    def context(self):
        return self.simulator.get_context()


def build_run(scenario: Scenario, options: LoopOptions,
              instructions: Sequence[TimedInstruction] = (), segment=None,
              out_dir: str | Path | None = None) -> LoopRun:
    """The closed loop of a run and its simulator, initialized: the scenario's target tracked
    from 0 s, then `instructions`; Meshcat recording when options.replay with an output
    folder on the arm; the view recorder when options.plots with an output folder."""
    from pydrake.systems.analysis import Simulator

    if options.seed is not None:
        scenario = dataclasses.replace(scenario, surgeon=dataclasses.replace(
            scenario.surgeon, seed=options.seed))
    config = scenario.supervisor_config()
    script = [TimedInstruction(0.0, TrackTool(config.target)), *instructions]
    meshcat = visualizer = None
    if options.replay and out_dir is not None and options.plant == "arm":
        from pydrake.geometry import Meshcat, MeshcatParams
        meshcat = Meshcat(MeshcatParams(host="localhost"))
    loop = MakeClosedLoop(scenario, oracle=options.oracle, method=options.method,
                          instructions=script, segment=segment, seed=scenario.surgeon.seed,
                          meshcat=meshcat, plant=options.plant, hardware=options.hardware,
                          sim_driver=options.sim_driver, record=options.record,
                          view=options.plots and out_dir is not None)
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer
        visualizer = next(s for s in loop.diagram.GetSystems()
                          if isinstance(s, MeshcatVisualizer))
        visualizer.StartRecording(False)
    simulator = Simulator(loop.diagram)
    if options.hardware and not options.sim_driver:
        simulator.set_target_realtime_rate(1.0)  # the robot lives in real time
    simulator.Initialize()
    return LoopRun(loop, options, simulator, meshcat, visualizer)


def advance_run(run: LoopRun, chunk_walls: list[float] | None = None) -> LoopRun:
    """Run it for options.duration_s (the progress bar; Ctrl-C stops it early). The vision
    worker runs on: loop.close() stops it once the run is reported."""
    o = run.options
    run.wall_s, run.interrupted = _advance(run.simulator, run.loop, o.duration_s, o.progress,
                                           o.chunk_s, chunk_walls)
    return run


def run_report(run: LoopRun, run_log: RunLog | None = None) -> dict:
    """The report of a run that ran (the contract keys of the module docstring); run_log:
    the loop's RunLog of the run's context, if already read (loop.run_log)."""
    loop, context, o = run.loop, run.context, run.options
    scenario = loop.scenario
    config = scenario.supervisor_config()
    sim_time = context.get_time()
    stage = loop.supervisor().stage(context)
    run_log = run_log if run_log is not None else loop.run_log(context)
    report = compute_report(run_log, config, scenario.servo.tip_speed_limit_m_per_s,
                            RCM_BOUND_M)
    camera = loop.camera
    report.update(belief_report(
        run_log, config,
        [(tr.time, tr.cause) for tr in stage.supervisor.transitions],
        None if camera is None else (camera.fx, camera.fy, camera.cx, camera.cy),
        baseline_m=None if camera is None else camera.baseline))
    report.update({
        "real_time_factor": sim_time / run.wall_s if run.wall_s > 0 else float("inf"),
        "wall_time_s": run.wall_s,
        "sim_time_s": sim_time,
        "interrupted": run.interrupted,
        "mode_changes": [{"t": tr.time, "from": tr.previous.value, "to": tr.mode.value,
                          "cause": tr.cause} for tr in stage.supervisor.transitions],
        "instructions_refused": [{"t": t_, "why": why} for t_, why in stage.refused],
        "zone_c_held_back": dict(stage.supervisor.zone_c_held_back),
        "degraded": loop.diagnostics(context),
        "loop": {"oracle": o.oracle or "vision", "method": o.method or scenario.servo.method,
                 "segmenter": ("none" if o.oracle else "true masks" if loop.true_masks
                               else "U-Net"),
                 "plant": o.plant, "station": "hardware+sim-driver" if o.hardware else "sim",
                 "measurement_rate_hz": scenario.measurement.rate_hz,
                 "delay_s": scenario.measurement.delay_s,
                 "station_overrides": loop.overrides or {}},
        # the scenario the loop ran: the given one with the loop's station_overrides
        "scenario": json.loads(json.dumps(dataclasses.asdict(scenario), default=str)),
        "seed": scenario.surgeon.seed,
        "paper": PAPER,
    })
    if o.hardware:
        from endo_drake.stations.hardware import link_report
        report["link"] = link_report(loop, context)
    return report


def write_run(run: LoopRun, report: dict, out_dir: str | Path,
              run_log: RunLog | None = None) -> Path:
    """Write a run's folder: report.json, summary.txt, measurements.csv, the plots, the view
    video, replay.html and index.html (a second Ctrl-C skips only the pictures); run_log as
    in run_report."""
    loop, context, o = run.loop, run.context, run.options
    scenario, camera = loop.scenario, loop.camera
    config = scenario.supervisor_config()
    run_log = run_log if run_log is not None else loop.run_log(context)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "summary.txt").write_text(summary(report) + "\n")
    if camera is not None:
        _write_measurements(out / "measurements.csv", run_log, camera)
    try:  # the report is written: a second Ctrl-C skips only the pictures
        if o.plots:
            write_plots(run_log, config, scenario, report, out)
        if loop.view_recorder is not None and camera is not None:
            from endo_drake.loop_view import write_view_video
            write_view_video(loop.views(context), run_log, config,
                             (camera.fx, camera.fy, camera.cx, camera.cy), out / "view",
                             scenario.measurement.rate_hz, scenario.estimation.max_gap_s)
        if run.visualizer is not None:
            _add_tip_markers(run.visualizer, loop, scenario, run_log)
            see_through_walls(run.meshcat)
            # the replay opens on the arm and the trainer (world frame, m)
            run.meshcat.SetCameraPose(np.array([0.35, -0.75, 0.75]),
                                      np.array([-0.1, 0.0, 0.15]))
            run.visualizer.PublishRecording()
            (out / "replay.html").write_text(run.meshcat.StaticHtml())
    except KeyboardInterrupt:
        log.warning("interrupted again: plots and replay skipped; the report is in %s", out)
    from endo_drake.run_page import write_run_page
    write_run_page(out, report, summary(report))
    return out


def simulate(scenario: Scenario, duration: float | LoopOptions,
             out_dir: str | Path | None = None, *,
             instructions: Sequence[TimedInstruction] = (), segment=None,
             chunk_walls: list[float] | None = None, **options) -> dict:
    """Run the closed loop and return its report (also written to out_dir): build_run,
    advance_run, run_report, write_run.

    Args:
        duration: the run's LoopOptions, or its duration (s) with the other options as
            keywords (`seed`, `oracle`, `method`, `plant`, `hardware`, `sim_driver`,
            `record`, `replay`, `plots`, `progress`, `chunk_s`: loop_options.LoopOptions).
        instructions: more instructions (the first, at 0 s, tracks the scenario's target).
        segment: bgr -> mask, or a Segmenter (e.g. Segmenter.load(other weights)), instead
            of the shipped segmenter; or systems.oracle.TrueMasks(): the renderer's tool
            masks.
        chunk_walls: gets the wall time of each chunk_s of simulated time (the bench).
    Ctrl-C stops the run early; the report then covers what ran.
    """
    if isinstance(duration, LoopOptions):
        if options:
            raise TypeError(f"simulate: give the options in the LoopOptions or as keywords, "
                            f"not both ({', '.join(options)})")
        opts = duration
    else:
        opts = LoopOptions(duration, **options)
    run = build_run(scenario, opts, instructions, segment, out_dir)
    try:
        advance_run(run, chunk_walls)
        run_log = run.loop.run_log(run.context)  # read once, for the report and the folder
        report = run_report(run, run_log)
    finally:
        run.loop.close()  # the vision worker
    if run.loop.session is not None:
        report["session"] = {"folder": str(opts.record), **run.loop.session.close()}
    if out_dir is not None:
        write_run(run, report, out_dir, run_log)
    return report


def replay_session(scenario: Scenario, session: str | Path, method: str | None = None,
                   duration: float | None = None, out_dir: str | Path | None = None,
                   segment=None, progress: bool = True) -> dict:
    """Rerun a recorded hardware session (stations.session) through the hardware station and
    a controller (the scenario's, or another servo `method`) offline: the recorded robot
    status is played back on a memq:// link and the recorded video through the capture path.
    The robot does not move: the controller's commands are compared with the recorded ones.

    Returns (and writes to out_dir/replay_report.json) the commands' agreement: RMS and max
    difference of the reference velocity (m/s) at the recorded commands' times, and the
    link's counts.
    """
    from pydrake.lcm import DrakeLcm
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from endo_drake.stations.hardware import link_report
    from endo_drake.stations.link import LcmLogReader, decode_command
    from endo_drake.stations.session import (
        LOG_NAME,
        LogPlayback,
        SessionRecorder,
        read_session,
        session_video,
    )

    folder = Path(session)
    info = read_session(folder)
    if not info.get("image_size"):
        raise ValueError(f"{folder}: the session has no camera video to replay")
    hw = dataclasses.replace(scenario.hardware, lcm_url="memq://",
                             camera=str(session_video(folder)), camera_layout="side-by-side",
                             calibration_file="")
    scenario = dataclasses.replace(scenario, hardware=hw)
    lcm = DrakeLcm("memq://")
    config = scenario.supervisor_config()
    script = [TimedInstruction(0.0, TrackTool(config.target))]
    loop = MakeClosedLoop(scenario, hardware=True, sim_driver=False, lcm=lcm, method=method,
                          instructions=script, segment=segment)
    builder = DiagramBuilder()
    builder.AddNamedSystem("closed_loop", loop.diagram)
    playback = builder.AddNamedSystem("playback", LogPlayback(
        folder / LOG_NAME, [hw.status_channel], lcm, scenario.station.time_step_s))
    rerun = Path(out_dir) / "rerun" if out_dir is not None else folder / "rerun"
    recorder = builder.AddNamedSystem("rerun_recorder", SessionRecorder(
        lcm, [hw.command_channel], rerun, period=scenario.station.time_step_s,
        name=scenario.name))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    end = duration if duration is not None else playback.end_time
    _, interrupted = _advance(simulator, loop, end, progress)
    end = context.get_time()
    recorder.close()

    def commands(path: Path) -> dict[float, np.ndarray]:
        got = {}
        for _, channel, data in LcmLogReader(path):
            if channel == hw.command_channel:
                c = decode_command(data, 10.0, 10.0, 1e9)
                got[round(c.time, 6)] = c.v_ref
        return got

    recorded, rerun_commands = commands(folder / LOG_NAME), commands(rerun / LOG_NAME)
    common = sorted(set(recorded) & set(rerun_commands))
    diff = np.array([np.linalg.norm(recorded[k] - rerun_commands[k]) for k in common])
    speeds = np.array([np.linalg.norm(recorded[k]) for k in common])
    report = {
        "session": str(folder), "duration_s": end, "interrupted": interrupted,
        "method": method or scenario.servo.method,
        "commands_compared": len(common),
        "velocity_difference_rms_m_s": float(np.sqrt(np.mean(diff ** 2))) if diff.size else None,
        "velocity_difference_max_m_s": float(diff.max()) if diff.size else None,
        "recorded_speed_rms_m_s": float(np.sqrt(np.mean(speeds ** 2))) if diff.size else None,
        "link": link_report(loop, context),
    }
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "replay_report.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


#: the trainer's visuals that the replay shows see-through (sdf/lastt_trainer.sdf), and how
TRAINER_WALLS = ("wall_front", "wall_back", "wall_left", "wall_right", "top")
WALL_OPACITY = 0.15


def see_through_walls(meshcat, opacity: float = WALL_OPACITY) -> list[str]:
    """Make the trainer's walls and top see-through in Meshcat (so one watches the scope
    inside); returns the paths changed (MeshcatVisualizer's: model/body/model/visual)."""
    paths = [f"/drake/visualizer/lastt_trainer/box/lastt_trainer/{name}"
             for name in TRAINER_WALLS]
    for path in paths:
        if meshcat.HasPath(path):
            meshcat.SetProperty(path, "modulated_opacity", opacity)
    return [p for p in paths if meshcat.HasPath(p)]


def _add_tip_markers(visualizer, loop, scenario: Scenario, run_log) -> None:
    """The EKF's tip estimates as spheres in the replay (green: right, blue: left) and the
    camera's view as a frustum (yellow, to z*)."""
    from pydrake.geometry import Rgba, Sphere
    from pydrake.math import RigidTransform

    from endo_drake.stations.sim import incision_frame
    animation = visualizer.get_mutable_recording()
    model = scenario.endoscope.model()
    X_WI = incision_frame(scenario).GetAsMatrix4()
    fps = animation.frames_per_second()
    mc = loop.meshcat
    for side, color in (("left", Rgba(0.2, 0.4, 1.0, 0.9)), ("right", Rgba(0.1, 0.9, 0.2, 0.9))):
        mc.SetObject(f"estimates/{side}", Sphere(0.003), color)
    # The camera's view: a frustum to z* (8 cm) with the field of view of the scenario.
    half = np.tan(np.deg2rad(scenario.endoscope.field_of_view_deg) / 2.0)
    z = scenario.servo.depth_target_m
    corners = [np.array([x, y, z]) for x, y in ((half * z, 0), (0, half * z), (-half * z, 0),
                                                 (0, -half * z))]
    starts = np.array([np.zeros(3)] * 4 + corners).T
    ends = np.array(corners + corners[1:] + corners[:1]).T
    mc.SetLineSegments("estimates/camera_view", starts, ends, 2.0, Rgba(1.0, 0.8, 0.1, 1.0))
    for sample in run_log.samples[::2]:
        X_WC = X_WI @ model.camera_pose(sample.q)
        frame = int(round(sample.t * fps))
        animation.SetTransform(frame, "/drake/estimates/camera_view", RigidTransform(X_WC))
        for side in ("left", "right"):
            s, age = tip_estimate(sample.estimates, side)
            visible = age < scenario.estimation.max_gap_s
            p = (X_WC @ np.append(s, 1.0))[:3] if visible else np.array([0.0, 0.0, -1.0])
            animation.SetTransform(frame, f"/drake/estimates/{side}", RigidTransform(p))


def summary(report: dict) -> str:
    """A readable summary of a report, with the paper's numbers beside ours."""
    zp, ct = report["zone_presence"], report["correction_times_s"]
    loc = report["localization"]

    def med(x):
        return f"{np.median(x):.2f} s (n = {len(x)})" if x else "none"
    lines = [
        f"closed loop: {report['loop']['oracle']}"
        + (" with true masks" if report["loop"].get("segmenter") == "true masks" else "")
        + f", servo {report['loop']['method']}, "
        f"{report['sim_time_s']:.1f} s simulated in {report['wall_time_s']:.1f} s "
        f"(real-time factor {report['real_time_factor']:.2f}), seed {report['seed']}"
        + (" [interrupted]" if report.get("interrupted") else ""),
        "zone presence of the tracked tip (ours | paper):",
    ]
    for group in ("image", "depth"):
        ours = " ".join(f"{k} {100 * zp[group][k]:4.1f} %" for k in "ABC")
        paper = " ".join(f"{k} {100 * PAPER[group][k]:.0f} %" for k in "ABC")
        lines.append(f"  {group:<6} {ours}   | {paper}")
    lines += [
        f"correction time, median: image {med(ct['image'])}, depth {med(ct['depth'])} "
        f"(paper ~3 s, ~2 s)",
        f"violations: {report['violations']} ({report['violations_by_group']}), uncorrected "
        f"at the end {report['uncorrected_violations']}",
        f"tracked tip out of view: {report['time_lost_s']:.1f} s",
        f"localization: precision {loc['precision']:.3f}, recall {loc['recall']:.3f} over "
        f"{report['measurements']['frames']} measurements {report['measurements']['status']}",
        *_belief_lines(report),
        f"max tip speed {1000 * report['max_tip_speed_m_s']:.1f} mm/s, max RCM deviation "
        f"{1000 * report['max_rcm_deviation_m']:.3f} mm, safety violations "
        f"{report['safety_violations']}",
        f"mode changes: {len(report['mode_changes'])}",
    ]
    for m in report["mode_changes"][:40]:
        lines.append(f"  {m['t']:7.2f} s  {m['from']:>14} -> {m['to']:<14} {m['cause']}")
    return "\n".join(lines)


def _write_measurements(path: Path, run_log, camera) -> None:
    """measurements.csv: each side's measurement beside the truth (report.measurement_rows)."""
    import csv
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(MEASUREMENT_COLUMNS)
        for row in measurement_rows(run_log, camera.fx, camera.fy, camera.cx, camera.cy,
                                    camera.baseline):
            w.writerow([f"{x:.4f}" if isinstance(x, float) else x for x in row])


def _belief_lines(report: dict) -> list[str]:
    """The summary's lines of what the loop believed against the truth (belief_report)."""
    if "false_corrections" not in report:
        return []
    fc, ee = report["false_corrections"], report["estimate_error"]

    def mm(v):
        return "n/a" if v is None else f"{v:.1f}"
    return [f"corrections the truth does not confirm: image {fc['image']}, depth "
            f"{fc['depth']}; estimate error: depth {mm(ee['depth_mm_median'])} mm median, "
            f"{mm(ee['depth_mm_p95'])} p95; image {mm(ee['image_px_median'])} px median, "
            f"{mm(ee['image_px_p95'])} p95 (tool in view without an estimate to act on: "
            f"{ee.get('unestimated_s', 0.0):.1f} s, left out)",
            f"scope path {1000 * report['scope_path_m']:.0f} mm, moving "
            f"{report['scope_motion_s']:.1f} s; measured tips more than "
            f"{report['measurement_outliers']['within_px']:.0f} px from the truth: "
            f"{100 * report['measurement_outliers']['share']:.0f} %" + _outliers_3d(
                report['measurement_outliers'])]


def _outliers_3d(o: dict) -> str:
    """The summary's words on the stereo measurements against the truth (or nothing)."""
    if o.get("share_3d") is None:
        return ""
    return (f"; stereo measurements more than {o['within_mm']:g} mm off: "
            f"{100 * o['share_3d']:.0f} % of {o['stereo_measurements']} (depth error "
            f"{o['depth_mm_median']:.1f} mm median, {o['depth_mm_p95']:.1f} p95)")


def write_plots(run_log, config, scenario: Scenario, report: dict, out: Path) -> None:
    """image_trajectory.png, zone_presence.png, correction_times.png, depth_over_time.png,
    tip_path_3d.png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = run_log.samples
    t = np.array([s.t for s in samples])
    pts = [tracked_truth(s) for s in samples]
    r = config.image_radius

    fig, ax = plt.subplots(figsize=(6, 6))
    for frac, color in ((config.image_target_fraction, "tab:green"),
                        (config.image_target_fraction + config.image_transition_fraction,
                         "tab:orange"), (1.0, "k")):
        ax.add_patch(plt.Circle((0, 0), frac, fill=False, color=color, lw=1.5))
    xy = np.array([[p[0] / p[2] / r, p[1] / p[2] / r] if p is not None and p[2] > 0
                   else [np.nan, np.nan] for p in pts])
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=t, s=3, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="time (s)")
    ax.set_xlim(-1.1, 1.1)
    ax.set_ylim(1.1, -1.1)
    ax.set_aspect("equal")
    ax.set_title("tracked tip in the image (normalized radius)\nzones A (green), B (orange), "
                 "C (outside)")
    ax.set_xlabel("x / r")
    ax.set_ylabel("y / r")
    fig.tight_layout()
    fig.savefig(out / "image_trajectory.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5), sharey=True)
    for ax, group in zip(axes, ("image", "depth"), strict=True):
        ours = [report["zone_presence"][group][k] for k in "ABC"]
        paper = [PAPER[group][k] for k in "ABC"]
        x = np.arange(3)
        ax.bar(x - 0.2, ours, 0.4, label="endo-drake (sim)")
        ax.bar(x + 0.2, paper, 0.4, label="paper (users)")
        ax.set_xticks(x, ["A", "B", "C"])
        ax.set_title(f"{group} zone presence")
    axes[0].set_ylabel("fraction of time in view")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "zone_presence.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ct = report["correction_times_s"]
    top = max([1.0, *ct["image"], *ct["depth"]])
    bins = np.linspace(0.0, top, 16)
    ax.hist([ct["image"], ct["depth"]], bins=bins, label=["image plane", "depth"])
    ax.axvline(3.0, color="tab:blue", ls="--", lw=1, label="paper ~3 s (image)")
    ax.axvline(2.0, color="tab:orange", ls="--", lw=1, label="paper ~2 s (depth)")
    ax.set_xlabel("correction time (s)")
    ax.set_ylabel("violations")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "correction_times.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    z_true = np.array([p[2] if p is not None else np.nan for p in pts])
    # the supervisor's tracked point, as the report scores it (none while it holds stale)
    z_est = np.array([s.tracked_s[2] if s.tracked_s is not None else np.nan for s in samples])
    z_star = np.array([s.z_star for s in samples])
    half_a = config.depth_zone_a_half_width_m
    ax.fill_between(t, 100 * (z_star - half_a), 100 * (z_star + half_a), color="tab:green",
                    alpha=0.15, label="zone A")
    ax.fill_between(t, 100 * (z_star - config.depth_violation_m),
                    100 * (z_star + config.depth_violation_m), color="tab:orange", alpha=0.1,
                    label="zone B")
    ax.plot(t, 100 * z_true, lw=1.5, label="tracked tip, truth")
    ax.plot(t, 100 * z_est, lw=1, ls="--", label="estimate the supervisor acts on")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("depth along the view (cm)")
    ax.set_title("depth of the tracked tip")
    ax.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(out / "depth_over_time.png", dpi=110)
    plt.close(fig)

    p = np.array([s.tip_I for s in samples]) * 1000.0
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1)
    ax.scatter(*p[0], color="g", label="start")
    ax.scatter(*p[-1], color="r", label="end")
    ax.set_xlabel("x_i (mm)")
    ax.set_ylabel("y_i (mm)")
    ax.set_zlabel("z_i (mm, into the body)")
    ax.set_title("endoscope tip path in the incision frame")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "tip_path_3d.png", dpi=110)
    plt.close(fig)
