"""The closed loop: controller ports, re-centring, safety invariants, degraded inputs, the
simulate job (short runs)."""

import json

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from endo_drake.cli import main
from endo_drake.diagram import (
    CONTROLLER_INPUTS,
    CONTROLLER_OUTPUTS,
    MakeClosedLoop,
    MakeController,
)
from endo_drake.measurement import StageTiming
from endo_drake.report import compute_report, zones
from endo_drake.scenario import load_scenario
from endo_drake.simulate import RCM_BOUND_M, simulate
from endo_drake.supervision import Mode, Target, TrackTool, Zone
from endo_drake.systems.oracle import TrueMasks
from endo_drake.systems.supervisor import TimedInstruction

#: the held right tool sits in zone C of this initial view (radius fraction 0.79)
TOOL_IN_C = {"surgeon.enabled": False, "station.initial_q": [-0.45, 0.0, 0.08, 0.0]}
TRACK_RIGHT = [TimedInstruction(0.0, TrackTool(Target.RIGHT))]


def _ports(system, kind):
    n = system.num_input_ports() if kind == "in" else system.num_output_ports()
    get = system.get_input_port if kind == "in" else system.get_output_port
    out = {}
    for i in range(n):
        port = get(i)
        out[port.get_name()] = (port.size() if port.get_data_type().name == "kVectorValued"
                                else "abstract")
    return out


def test_controller_ports_are_fixed():
    scenario = load_scenario("default")
    vision = MakeController(scenario, segment=lambda bgr: np.zeros(bgr.shape[:2], bool))
    expected_in = {k: v for k, v in CONTROLLER_INPUTS.items()
                   if k not in ("true_tips", "left_true_mask")}
    assert _ports(vision, "in") == expected_in
    assert _ports(vision, "out") == CONTROLLER_OUTPUTS
    true_masks = MakeController(scenario, segment=TrueMasks())
    assert _ports(true_masks, "in") == {**expected_in, "left_true_mask": "abstract"}
    assert _ports(true_masks, "out") == CONTROLLER_OUTPUTS
    # the scenario's camera.entering_tips reaches the fast path's localizer
    entering = MakeController(load_scenario("default", overrides={"camera.entering_tips": True}),
                              segment=TrueMasks())
    for controller, flag in ((true_masks, False), (entering, True)):
        pipeline = controller.GetSubsystemByName("localizer").pipeline
        assert pipeline.localizer_params.entering_tips is flag
    # and camera.stereo_min_score its stereo
    strict = MakeController(load_scenario("default", overrides={"camera.stereo_min_score": 0.7}),
                            segment=TrueMasks())
    for controller, score in ((true_masks, 0.5), (strict, 0.7)):
        assert controller.GetSubsystemByName("localizer").pipeline.stereo_min_score == score
    # and camera.stereo_shaft_diameter_mm / _tolerance its shaft-width check (default 5 mm,
    # the simulated graspers'; 0: none)
    default = true_masks.GetSubsystemByName("localizer").pipeline
    assert default.shaft_diameter_m == pytest.approx(0.005) and default.shaft_tolerance == 0.3
    assert default.shaft_correction is False
    shaft = MakeController(load_scenario("default", overrides={
        "camera.stereo_shaft_diameter_mm": 8.0, "camera.stereo_shaft_tolerance": 0.4,
        "camera.stereo_shaft_correction": True}), segment=TrueMasks())
    checked = shaft.GetSubsystemByName("localizer").pipeline
    assert checked.shaft_diameter_m == pytest.approx(0.008) and checked.shaft_tolerance == 0.4
    assert checked.shaft_correction is True
    # and camera.complete_masks the mask completion (on by default)
    assert default.complete_masks is True
    plain = MakeController(load_scenario("default", overrides={
        "camera.complete_masks": False}), segment=TrueMasks())
    assert plain.GetSubsystemByName("localizer").pipeline.complete_masks is False
    off = MakeController(load_scenario("default", overrides={
        "camera.stereo_shaft_diameter_mm": 0.0}), segment=TrueMasks())
    assert off.GetSubsystemByName("localizer").pipeline.shaft_diameter_m is None
    oracle = MakeController(scenario, oracle="oracle-2d")
    assert _ports(oracle, "in") == {k: v for k, v in CONTROLLER_INPUTS.items()
                                    if k not in ("left_image", "right_image", "image_time",
                                                 "left_true_mask")}
    assert _ports(oracle, "out") == CONTROLLER_OUTPUTS
    with pytest.raises(ValueError, match="oracle must be"):
        MakeController(scenario, oracle="oracle-4d")


def _run(scenario, duration, **kw):
    loop = MakeClosedLoop(scenario, **kw)
    sim = Simulator(loop.diagram)
    sim.AdvanceTo(duration)
    return loop, sim.get_context()


def _zones(loop, ctx, scenario):
    return zones(loop.run_log(ctx).samples, scenario.supervisor_config())


@pytest.mark.parametrize("plant", ["ideal", "arm"])
def test_the_endoscope_recentres_a_tip_placed_in_zone_c(plant):
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    loop, ctx = _run(scenario, 6.0 if plant == "arm" else 10.0, oracle="oracle-3d",
                     plant=plant, instructions=TRACK_RIGHT)
    image, _ = _zones(loop, ctx, scenario)
    assert image[0] is Zone.C and image[-1] is Zone.A
    modes = [(tr.previous, tr.mode) for tr in loop.supervisor().stage(ctx).supervisor.transitions]
    assert (Mode.TRACKING, Mode.HOLDING) in modes
    report = compute_report(loop.run_log(ctx), scenario.supervisor_config(), 0.02, RCM_BOUND_M)
    assert len(report["correction_times_s"]["image"]) == 1
    assert 0.5 < report["correction_times_s"]["image"][0] < 5.0
    assert report["max_tip_speed_m_s"] <= 0.02 * 1.05
    assert report["safety_violations"] == 0


def test_the_run_log_records_the_supervisors_tracked_point():
    """Sample.tracked_s is the point the supervisor acts on (report.belief_report scores it):
    none before the first measurement arrives (340 ms), then, with exact measurements
    (oracle-3d), the true tracked point of a held tool in a still view."""
    scenario = load_scenario("default", overrides={"surgeon.enabled": False})
    loop, ctx = _run(scenario, 2.0, oracle="oracle-3d", plant="ideal",
                     instructions=TRACK_RIGHT)
    samples = loop.run_log(ctx).samples
    from endo_drake.report import tracked_truth
    assert all(s.tracked_s is None for s in samples if s.t < 0.3)
    late = [s for s in samples if s.t > 1.0]
    assert late and all(s.tracked_s is not None for s in late)
    errors = [np.linalg.norm(s.tracked_s - tracked_truth(s)) for s in late]
    assert max(errors) < 1e-4


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_safety_invariants_in_randomized_runs(seed):
    rng = np.random.default_rng(seed)
    q0 = [rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.06, 0.1), 0.0]
    scenario = load_scenario("default", overrides={
        "station.initial_q": q0, "surgeon.seed": seed,
        "surgeon.fast_move_probability": 0.5, "servo.gain_per_s": float(rng.uniform(0.5, 3))})
    loop, ctx = _run(scenario, 40.0, oracle="oracle-2d", plant="ideal",
                     instructions=TRACK_RIGHT, seed=seed)
    log = loop.run_log(ctx)
    speeds = [np.linalg.norm(b.tip_I - a.tip_I) / (b.t - a.t)
              for a, b in zip(log.samples, log.samples[1:], strict=False)]
    assert max(speeds) <= 0.02 * (1 + 1e-6)
    assert all(np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.estimates))
               and np.all(np.isfinite(s.command)) for s in log.samples)
    assert max(np.linalg.norm(s.command) for s in log.samples) <= 0.02 + 1e-9


def test_rcm_holds_with_the_arm():
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    loop, ctx = _run(scenario, 3.0, oracle="oracle-3d", instructions=TRACK_RIGHT)
    rcm = max(s.rcm_deviation for s in loop.run_log(ctx).samples)
    assert rcm < RCM_BOUND_M


def test_lost_instrument_holds_then_comanipulation_after_10_s():
    # The right tool far outside the view of the initial pose.
    scenario = load_scenario("default", overrides={
        "surgeon.enabled": False, "station.initial_q": [0.0, 0.6, 0.08, 0.0]})
    loop, ctx = _run(scenario, 12.0, oracle="oracle-2d", plant="ideal",
                     instructions=TRACK_RIGHT)
    image, _ = _zones(loop, ctx, scenario)
    assert all(z is None for z in image)  # never in view
    log = loop.run_log(ctx).samples
    assert all(np.allclose(s.command, 0.0) for s in log)  # the scope holds
    moved = max(np.linalg.norm(s.tip_I - log[0].tip_I) for s in log)
    assert moved < 1e-6
    transitions = loop.supervisor().stage(ctx).supervisor.transitions
    lost = [tr for tr in transitions if tr.mode is Mode.COMANIPULATION]
    assert len(lost) == 1 and 10.0 <= lost[0].time <= 10.2
    assert all(s.mode in ("stale", "holding") for s in log if s.t < 9.9)


def test_stop_halts_the_command_within_one_control_period():
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    stop_at = 1.0
    loop, ctx = _run(scenario, 2.5, oracle="oracle-3d", plant="ideal",
                     instructions=[*TRACK_RIGHT, TimedInstruction(stop_at, "stop tracking")])
    period = StageTiming(scenario.measurement.rate_hz, scenario.measurement.delay_s).period
    samples = loop.run_log(ctx).samples
    before = [s for s in samples if 0.5 < s.t < stop_at]
    assert any(np.linalg.norm(s.command) > 1e-3 for s in before)  # it was moving
    after = [s for s in samples if s.t >= stop_at + period + 0.01]
    assert after and all(np.allclose(s.command, 0.0) for s in after)
    assert all(s.mode == "stopped" for s in after)


def test_full_vision_loop_survives_failing_and_corrupt_frames():
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    calls = {"n": 0}

    def flaky_segmenter(bgr):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise RuntimeError("simulated model failure")
        if calls["n"] % 3 == 1:
            return np.zeros((3, 3), bool)  # the wrong size
        # A crude tool mask: the instruments are grey (low saturation) and bright.
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        return (hsv[..., 1] < 40) & (hsv[..., 2] > 60)
    loop, ctx = _run(scenario, 1.6, segment=flaky_segmenter, instructions=TRACK_RIGHT)
    seg = loop.diagnostics(ctx)["segmenter"]
    assert seg["segmenter failed"] >= 3 and seg["segmented"] >= 3
    statuses = {m.status.split(":")[0] for m in loop.run_log(ctx).measurements}
    assert "segmenter failed" in statuses
    assert all(np.all(np.isfinite(s.command)) for s in loop.run_log(ctx).samples)


def test_a_frame_whose_vision_overruns_its_budget_is_dropped_and_the_loop_goes_on():
    """Issue 29: one frame's segmentation takes 1.5 s of wall clock against a budget of
    0.5 s: that frame gives no tips ("vision over budget"), counted, and the loop measures
    on."""
    import time
    scenario = load_scenario("default", overrides={**TOOL_IN_C,
                                                   "measurement.vision_budget_s": 0.5})
    calls = {"n": 0}

    def slow_once(bgr):
        calls["n"] += 1
        if calls["n"] == 3:
            time.sleep(1.5)
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        return (hsv[..., 1] < 40) & (hsv[..., 2] > 60)
    # The budget is wall clock: the simulation runs no faster than real time, so that the
    # frames after the slow one (the last 1.5 s of wall clock) come whatever this machine's
    # speed (faster than real time, the whole run could fit in the slow frame's 1.5 s).
    loop = MakeClosedLoop(scenario, segment=slow_once, instructions=TRACK_RIGHT)
    sim = Simulator(loop.diagram)
    sim.set_target_realtime_rate(1.0)
    sim.AdvanceTo(3.0)
    ctx = sim.get_context()
    statuses = [m.status.split(":")[0] for m in loop.run_log(ctx).measurements]
    assert statuses.count("vision over budget") >= 1
    assert statuses[-1] != "vision over budget" and len(statuses) >= 8
    assert loop.diagnostics(ctx)["localizer"]["over budget"] >= 1
    assert all(np.all(np.isfinite(s.command)) for s in loop.run_log(ctx).samples)


def test_prefetched_vision_measures_what_the_stages_measure_in_line():
    """The default vision loop (shipped segmenter, masks at the localization size) starts
    each frame's vision at its capture in a worker thread: the same measurements as without
    the prefetch, every frame done by its release."""
    scenario = load_scenario("default")
    runs = []
    for prefetch in (True, False):
        loop = MakeClosedLoop(scenario, instructions=TRACK_RIGHT, prefetch=prefetch)
        assert (loop.prefetcher() is not None) == prefetch
        simulator = Simulator(loop.diagram)
        simulator.AdvanceTo(1.5)
        runs.append(loop.run_log(simulator.get_context()).measurements)
        if prefetch:
            counts = loop.diagnostics(simulator.get_context())["vision_worker"]
            assert counts["computed in line"] == 0 and counts["submitted"] >= 10
        loop.close()
    with_prefetch, in_line = runs
    assert len(with_prefetch) == len(in_line) >= 8
    assert any(m.tips for m in in_line)
    for a, b in zip(with_prefetch, in_line, strict=True):
        assert (a.frame, a.status, a.tips) == (b.frame, b.status, b.tips)


def test_simulate_job_writes_report_plots_and_replay(tmp_path):
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    report = simulate(scenario, 3.0, tmp_path, oracle="oracle-2d", progress=False)
    data = json.loads((tmp_path / "report.json").read_text())
    for key in ("zone_presence", "correction_times_s", "violations", "time_lost_s",
                "localization", "max_tip_speed_m_s", "max_rcm_deviation_m", "real_time_factor",
                "safety_violations", "mode_changes", "scenario", "seed"):
        assert key in data, key
    for group in ("image", "depth"):
        assert set(data["zone_presence"][group]) == {"A", "B", "C"}
        assert abs(sum(data["zone_presence"][group].values()) - 1.0) < 1e-9
    assert set(data["localization"]) >= {"precision", "recall"}
    assert data["mode_changes"] and set(data["mode_changes"][0]) == {"t", "from", "to", "cause"}
    assert data["scenario"]["station"]["initial_q"] == [-0.45, 0.0, 0.08, 0.0]
    # what the loop set in the station is said, and the report's scenario is what ran
    assert data["loop"]["station_overrides"] == {
        "station.render_rate_hz": 9.0, "station.render_cameras": False,
        "station.render_truth_images": False}
    assert data["scenario"]["station"]["render_cameras"] is False
    assert report["seed"] == 0
    assert "zone presence" in (tmp_path / "summary.txt").read_text()
    for name in ("image_trajectory.png", "zone_presence.png", "correction_times.png",
                 "depth_over_time.png", "tip_path_3d.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
    html = (tmp_path / "replay.html").read_text()
    assert html.lstrip().startswith("<") and "meshcat" in html.lower()
    page = (tmp_path / "index.html").read_text()
    assert 'href="replay.html"' in page and 'src="depth_over_time.png"' in page
    assert "<video" not in page  # an oracle loop renders no images
    # each measurement beside the truth at its capture (the oracle's: a pixel or so off)
    import csv

    from endo_drake.report import MEASUREMENT_COLUMNS
    rows = list(csv.DictReader((tmp_path / "measurements.csv").open()))
    assert rows and tuple(rows[0]) == MEASUREMENT_COLUMNS
    scored = [r for r in rows if r["true_d_px"] != "nan" and r["d_px"] != "nan"]
    assert len(scored) >= len(rows) // 2
    for r in scored:
        assert abs(float(r["u_px"]) - float(r["true_u_px"])) < 10.0
        assert abs(float(r["d_px"]) - float(r["true_d_px"])) < 3.0
    assert data["measurement_outliers"]["stereo_measurements"] == len(scored)


def test_simulate_cli(tmp_path, capsys):
    assert main(["simulate", "--oracle", "--plant", "ideal", "--duration", "2", "--quiet",
                 "--set", "surgeon.enabled=false", "--instruct", "1:zoom in",
                 "--out", str(tmp_path)]) == 0
    assert "zone presence" in capsys.readouterr().out
    assert (tmp_path / "report.json").is_file() and not (tmp_path / "replay.html").exists()
    assert main(["simulate", "--plant", "ideal", "--duration", "1", "--out",
                 str(tmp_path)]) == 2
    with pytest.raises(SystemExit):
        main(["simulate", "--instruct", "soon:zoom in", "--out", str(tmp_path)])


def test_simulate_runs_the_loop_with_other_weights(tmp_path, capsys):
    """--weights / segment=Segmenter: that U-Net on the loop's fast path; a missing file is a
    clear error, not a traceback."""
    from endo_drake.paths import MODELS_DIR
    from endo_drake.vision.segmentation import Segmenter
    seg = Segmenter.load(MODELS_DIR / "unet_compact_context.pt")
    controller = MakeController(load_scenario("default"), segment=seg)
    assert controller.GetSubsystemByName("localizer").pipeline.segmenter is seg
    missing = tmp_path / "none.pt"
    assert main(["simulate", "--weights", str(missing), "--duration", "1", "--quiet",
                 "--out", str(tmp_path)]) == 2
    assert f"{missing}: no such weights file" in capsys.readouterr().err
    assert main(["evaluate", "segmentation", "--data", str(tmp_path), "--weights",
                 str(missing)]) == 2
    assert "no such weights file" in capsys.readouterr().err


def test_a_loop_with_true_masks_localizes_from_the_renderers_masks(tmp_path, capsys):
    """--true-masks / segment=TrueMasks(): the renderer's tool mask of each frame replaces the
    U-Net's, the rest of the vision loop runs as it is; only on the simulated station."""
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    report = simulate(scenario, 1.6, None, segment=TrueMasks(), progress=False,
                      replay=False, plots=False)
    assert report["loop"]["segmenter"] == "true masks"
    assert report["scenario"]["station"]["render_truth_images"] is True  # label images too
    loc = report["localization"]
    assert report["measurements"]["frames"] >= 8 and loc["tp"] >= 8
    assert loc["precision"] >= 0.9 and loc["recall"] >= 0.9
    with pytest.raises(ValueError, match="simulated station"):
        MakeClosedLoop(scenario, segment=TrueMasks(), oracle="oracle-2d")
    with pytest.raises(ValueError, match="vision loop"):
        MakeController(scenario, segment=TrueMasks(), oracle="oracle-3d")
    assert main(["simulate", "--true-masks", "--weights", "models/unet_compact.pt",
                 "--duration", "1", "--out", str(tmp_path)]) == 2
    assert "--true-masks replaces the segmenter" in capsys.readouterr().err


def test_a_vision_run_writes_the_view_video_and_its_page(tmp_path):
    scenario = load_scenario("default", overrides=TOOL_IN_C)

    def dark_pixels(bgr):  # the shafts are black plastic: a stand-in for the U-Net
        return bgr.max(axis=2) < 25
    simulate(scenario, 1.5, tmp_path, segment=dark_pixels, progress=False, replay=False)
    capture = cv2.VideoCapture(str(tmp_path / "view.webm"))
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert 10 <= frames <= 14  # a frame per capture: 9 per second
    assert 'src="view.webm"' in (tmp_path / "index.html").read_text()


@pytest.mark.parametrize("oracle", ["oracle-2d", None])
def test_a_context_cloned_mid_run_runs_on_by_itself_to_the_same_report(oracle):
    """Everything the loop counts and logs is Context state: a context cloned mid-run and
    advanced beside the original gives the same log, report, counts and mode changes."""
    scenario = load_scenario("default", overrides=TOOL_IN_C)

    def dark_pixels(bgr):
        return bgr.max(axis=2) < 25
    kw = ({"oracle": oracle, "plant": "ideal"} if oracle else
          {"segment": dark_pixels, "prefetch": False})
    loop = MakeClosedLoop(scenario, instructions=TRACK_RIGHT, **kw)
    split, end = (2.0, 4.0) if oracle else (0.8, 1.6)
    simulator = Simulator(loop.diagram)
    simulator.AdvanceTo(split)
    twin = Simulator(loop.diagram, simulator.get_context().Clone())
    simulator.AdvanceTo(end)
    twin.AdvanceTo(end)
    contexts = (simulator.get_context(), twin.get_context())
    config = scenario.supervisor_config()
    logs = [loop.run_log(c) for c in contexts]
    assert len(logs[0].samples) == len(logs[1].samples) == round(end * 50) + 1 - 1
    reports = [compute_report(log, config, 0.02, RCM_BOUND_M) for log in logs]
    assert reports[0] == reports[1]
    assert loop.diagnostics(contexts[0]) == loop.diagnostics(contexts[1])
    assert loop.diagnostics(contexts[0])["estimator"]["frames"] >= 5
    modes = [[(tr.time, tr.mode) for tr in loop.supervisor().stage(c).supervisor.transitions]
             for c in contexts]
    assert modes[0] == modes[1] and modes[0]


def test_frozen_frames_while_the_scope_moves_give_no_measurement():
    """Issue 29: the camera frozen while the scope re-centres: the repeated frames are told
    by the camera's motion (FrameLatency's camera_pose) and give no tips, counted."""
    from endo_drake.faults import Fault, FaultSchedule
    scenario = load_scenario("default", overrides=TOOL_IN_C)

    def dark_pixels(bgr):
        return bgr.max(axis=2) < 25
    loop, ctx = _run(scenario, 2.4, segment=dark_pixels, instructions=TRACK_RIGHT,
                     faults=FaultSchedule((Fault("frozen_frames", 0.8, 1.0, 3),)),
                     prefetch=False)
    frozen = loop.diagnostics(ctx)["segmenter"]["frozen frame"]
    statuses = [m.status.split(":")[0] for m in loop.run_log(ctx).measurements]
    assert frozen >= 5 and statuses.count("frozen frame") == frozen
    assert statuses[-1] == "ok"  # measuring again after it


def test_ctrl_c_stops_cleanly_and_still_reports(tmp_path):
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    calls = {"n": 0}

    def interrupted_segmenter(bgr):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return np.zeros(bgr.shape[:2], bool)
    report = simulate(scenario, 5.0, tmp_path, segment=interrupted_segmenter, progress=False,
                      replay=False, plots=False)
    assert report["interrupted"] and 0.3 < report["sim_time_s"] < 1.5
    assert json.loads((tmp_path / "report.json").read_text())["interrupted"] is True


def test_a_second_ctrl_c_while_plotting_keeps_the_report(tmp_path, monkeypatch):
    """Issue 29, item 8: a second Ctrl-C while the plots were drawn gave a traceback; the
    report is written before the pictures, and the interrupt skips only them."""
    from endo_drake import simulate as sim_module

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(sim_module, "write_plots", interrupted)
    report = sim_module.simulate(load_scenario("default"), 0.5, tmp_path, oracle="oracle-3d",
                                 plant="ideal", progress=False, replay=False, plots=True)
    assert report["sim_time_s"] == pytest.approx(0.5)
    assert json.loads((tmp_path / "report.json").read_text())["sim_time_s"] == pytest.approx(0.5)


def test_delay_compensation_follows_the_camera_while_it_re_centres():
    """estimation.compensate_delay: the held right tool is still while the scope re-centres
    on it (oracle-3d, exact measurements 340 ms late). The paper's filter takes each as of
    its arrival and trails the camera's motion; the compensated one corrects the state of
    the capture and carries it through the camera motion since, so its estimate of the tip
    in the moving camera's frame is nearer the truth."""
    from endo_drake.signals import tip_estimate
    errors = {}
    for compensate in (False, True):
        scenario = load_scenario("default", overrides={
            **TOOL_IN_C, "estimation.compensate_delay": compensate})
        loop, ctx = _run(scenario, 3.0, oracle="oracle-3d", plant="ideal",
                         instructions=TRACK_RIGHT)
        counts = loop.diagnostics(ctx)["estimator"]
        delayed = loop.controller.GetSubsystemByName("estimator").estimator_state(
            ctx).filters["right"].counts["delayed"]
        assert (delayed > 10) == compensate and counts["age out of range"] == 0
        e = []
        for s in loop.run_log(ctx).samples:
            est, age = tip_estimate(s.estimates, "right")
            truth, visible = s.truth["right"]
            if visible and age < 1.0 and np.linalg.norm(s.command) > 1e-3:
                e.append(np.linalg.norm(est - truth))
        assert len(e) > 30  # the scope moved for a while
        errors[compensate] = float(np.median(e))
    assert errors[True] < 0.5 * errors[False]  # measured: 2.0 against 14.0 mm
