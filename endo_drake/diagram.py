"""The controller and the closed loop, wired with one DiagramBuilder each (docs/design.md,
"The loop").

    MakeController(scenario)      camera frames -> latency -> segmenter -> localizer (+ stereo)
                                  -> tip EKFs -> supervisor -> servo, a Diagram whose ports
                                  match the station's (CONTROLLER_INPUTS / CONTROLLER_OUTPUTS)
    MakeClosedLoop(scenario)      station (sim) + controller + recorder (+ Meshcat)
    MakeClosedLoop(scenario, hardware=True)
                                  the hardware station (LCM + camera) + the same controller
                                  (+ the simulated driver on the same LCM, by default)

Oracle variants replace the vision stages by the simulator's truth: "oracle-2d" (projected tips
with noise, dropout and the same delay) and "oracle-3d" (exact s^c, as (u, v, d), into the EKF).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
    ZeroOrderHold,
)

from endo_drake.estimation import TipEKF
from endo_drake.faults import FaultSchedule
from endo_drake.loop_options import ORACLES, PLANTS
from endo_drake.measurement import StageTiming
from endo_drake.scenario import Scenario
from endo_drake.signals import CAMERA_TWIST, SERVO_STATUS, TIP_ESTIMATES, WRENCH
from endo_drake.stations.sim import MakeSimStation, rendered_camera_info
from endo_drake.systems.camera_source import FrameLatency
from endo_drake.systems.diagnostics import VisionCounts
from endo_drake.systems.estimator import TipEstimator
from endo_drake.systems.fault_injection import HandOnScope, ImageFaults, MeasurementFaults
from endo_drake.systems.localizer import TooltipLocalizer, dropped_frame
from endo_drake.systems.oracle import OracleNoise, OracleTips, TrueMasks, TrueToolMask
from endo_drake.systems.prefetch import FramePrefetcher
from endo_drake.systems.recorder import LoopRecorder
from endo_drake.systems.segmenter import ToolMask, ToolSegmenter
from endo_drake.systems.servo import ServoSystem
from endo_drake.systems.supervisor import SupervisorSystem, TimedInstruction

log = logging.getLogger(__name__)

__all__ = ["CONTROLLER_INPUTS", "CONTROLLER_OUTPUTS", "ORACLES", "PLANTS", "CameraModel",
           "ClosedLoop", "MakeClosedLoop", "MakeController", "closed_loop_overrides",
           "closed_loop_scenario"]

#: closed jaws are one tip when their tips are closer than this fraction of the image width
#: (the detection protocol's distance tolerance)
MERGE_FRACTION = 0.025

#: the controller's input ports: name -> vector size, or "abstract"
CONTROLLER_INPUTS = {
    "left_image": "abstract", "right_image": "abstract", "image_time": 1,  # vision only
    "true_tips": "abstract",  # oracle only
    "left_true_mask": "abstract",  # true-mask loops only (systems.oracle.TrueMasks)
    "endoscope_q": 4, "camera_pose": "abstract", "tip_pose": "abstract",
    "camera_twist": CAMERA_TWIST.size, "external_wrench": WRENCH.size, "instructions": "abstract",
}
#: the controller's output ports
CONTROLLER_OUTPUTS = {
    "tip_velocity_command": 3, "roll_rate_command": 1, "mode_command": 1,
    "servo_status": SERVO_STATUS.size, "tip_estimates": TIP_ESTIMATES.size,
    "supervisor_output": "abstract", "tip_measurements": "abstract",
    "tool_mask": "abstract",  # the segmenter's ToolMask (an oracle's: no frame)
}


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """The rectified left camera of the images the controller gets: intrinsics (px), size,
    stereo baseline (m), the scale of its pixels to the scenario camera's (the EKF's noise is
    given in the latter) and the content disc (cx, cy, r) in px when it is known."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    baseline: float
    pixel_scale: float = 1.0
    content_circle: tuple[float, float, float] | None = None

    def content(self):
        """The content area (vision.content.ContentArea), or None when unknown."""
        if self.content_circle is None:
            return None
        from endo_drake.vision.content import content_from_circle
        return content_from_circle((self.height, self.width), *self.content_circle)

    @classmethod
    def from_calibration(cls, calibration, scenario: Scenario) -> CameraModel:
        """The rectified left view of a StereoCalibration (vision.preprocess); the content
        disc is found in each frame."""
        width, height = calibration.image_size
        return cls(calibration.fx, calibration.fy, calibration.cx, calibration.cy, width,
                   height, calibration.baseline, height / scenario.camera.height_px)

    @classmethod
    def for_hardware(cls, scenario: Scenario) -> CameraModel:
        """The camera of the hardware station: the calibration file's, else (the simulated
        driver's LCM images) the simulated one."""
        path = scenario.hardware.calibration_file
        if not path:
            return cls.simulated(scenario)
        from endo_drake.vision.preprocess import StereoCalibration
        return cls.from_calibration(StereoCalibration.load(path), scenario)

    @classmethod
    def simulated(cls, scenario: Scenario) -> CameraModel:
        """The simulated station's rendered cameras."""
        info = rendered_camera_info(scenario)
        return cls(info.focal_x(), info.focal_y(), info.center_x(), info.center_y(),
                   info.width(), info.height(), scenario.endoscope.stereo_baseline_mm / 1000.0,
                   info.height() / scenario.camera.height_px,
                   ((info.width() - 1) / 2.0, (info.height() - 1) / 2.0, info.height() / 2.0))


def _timing(scenario: Scenario) -> StageTiming:
    return StageTiming(scenario.measurement.rate_hz, scenario.measurement.delay_s,
                       scenario.station.time_step_s)


def _filter_factory(scenario: Scenario, camera: CameraModel, dt: float) -> Callable[[],
                                                                                     TipEKF]:
    def make() -> TipEKF:
        return scenario.estimation.tip_filter(camera.fx, camera.fy, camera.cx, camera.cy,
                                              camera.baseline, dt, camera.pixel_scale)
    return make


def MakeController(scenario: Scenario, oracle: str | None = None, method: str | None = None,
                   camera: CameraModel | None = None,
                   segment: Callable[[np.ndarray], np.ndarray] | None = None,
                   oracle_noise: OracleNoise | None = None, seed: int = 0,
                   faults: FaultSchedule | None = None, prefetch: bool = True) -> Diagram:
    """The controller Diagram (ports: CONTROLLER_INPUTS / CONTROLLER_OUTPUTS; the vision
    variant has no true_tips input, an oracle variant no image inputs).

    Args:
        oracle: None (full vision), "oracle-2d" or "oracle-3d".
        method: servo law (default: the scenario's servo.method).
        camera: the images' camera (default: the simulated station's).
        segment: bgr -> bool mask, or a Segmenter (its U-Net on the fast path below;
            default: the shipped one, Segmenter.load()), or TrueMasks(): the frames' true
            tool masks (the left_true_mask input) instead of a model, on the same fast path.
        oracle_noise: oracle-2d's noise (default OracleNoise()); oracle-3d is exact.
        seed: oracle-2d's noise seed.
        faults: its measurement faults drop tip measurements before the EKF
            (systems.fault_injection.MeasurementFaults; the tip_measurements output keeps
            them all).
        prefetch: with a delay, run each frame's vision from its capture on in a worker
            thread (systems.prefetch; the same results as in line). ClosedLoop.close()
            stops the worker.
    """
    if oracle not in (None, *ORACLES):
        raise ValueError(f"oracle must be None or one of {', '.join(ORACLES)}, got {oracle!r}")
    true_masks = isinstance(segment, TrueMasks)
    if true_masks and oracle is not None:
        raise ValueError(f"true masks are a segmenter of the vision loop, not of {oracle}")
    camera = camera or CameraModel.simulated(scenario)
    timing = _timing(scenario)
    model = scenario.endoscope.model()
    config = scenario.supervisor_config()
    sv = scenario.servo
    builder = DiagramBuilder()

    if oracle is None:
        half = scenario.camera.stereo_window_px / 2.0
        window = max(8, 2 * round(half * camera.height / 1080.0))
        size, content = scenario.camera.localization_size_px, camera.content()
        pipeline = None
        from endo_drake.vision.segmentation import Segmenter
        if segment is None or isinstance(segment, (Segmenter, TrueMasks)):
            from endo_drake.vision.frame_to_measurement import (
                FrameToMeasurement,
                StereoIntrinsics,
            )
            from endo_drake.vision.tooltips import LocalizerParams
            # The fast path: masks stay at the localization size (the content disc found in
            # the frames when the camera does not know it). With true masks the U-Net is
            # never run (its input size sets the square's).
            unet = segment if isinstance(segment, Segmenter) else Segmenter.load()
            pipeline = FrameToMeasurement(
                unet, content, StereoIntrinsics(
                    camera.fx, camera.fy, camera.cx, camera.cy, camera.baseline),
                size=size, window=window,
                stereo_consistency=scenario.camera.stereo_consistency or None,
                stereo_shrink=scenario.camera.stereo_shrink_window,
                localizer_params=LocalizerParams(
                    entering_tips=scenario.camera.entering_tips),
                stereo_min_score=scenario.camera.stereo_min_score,
                shaft_diameter_m=scenario.camera.shaft_diameter_m,
                shaft_tolerance=scenario.camera.stereo_shaft_tolerance,
                shaft_correction=scenario.camera.stereo_shaft_correction,
                complete_masks=scenario.camera.complete_masks)
        model_for_masks = pipeline or segment
        prefetcher = None
        if prefetch and scenario.measurement.delay_s > 0.0:
            # Each frame's vision starts at its capture, in a worker thread (prefetch.py):
            # the stages' own computations (the stages below, built before any capture).
            def vision(frame):
                tool_mask = segmenter.compute(frame)
                return tool_mask, localizer.compute(tool_mask)
            prefetcher = FramePrefetcher(vision, budget_s=scenario.measurement.vision_budget_s,
                                         overrun=dropped_frame)
        latency = builder.AddNamedSystem("frame_latency", FrameLatency(
            timing, camera.width, camera.height,
            on_capture=None if prefetcher is None else prefetcher.submit))
        # The released frame, held from its release to the next one: the segmenter's and
        # the localizer's outputs (functions of it alone) are computed once a frame.
        release = builder.AddNamedSystem("released_frame", ZeroOrderHold(
            timing.period, AbstractValue.Make(None), offset_sec=timing.release_offset))
        segmenter = builder.AddNamedSystem("segmenter", ToolSegmenter(
            model_for_masks, camera.height, camera.width, prefetch=prefetcher,
            true_masks=true_masks))
        localizer = builder.AddNamedSystem("localizer", TooltipLocalizer(
            size, window, content, pipeline, prefetch=prefetcher))
        counts = builder.AddNamedSystem("vision_counts", VisionCounts(timing))
        builder.Connect(latency.GetOutputPort("frame"), release.get_input_port())
        builder.Connect(release.get_output_port(), segmenter.GetInputPort("frame"))
        builder.Connect(segmenter.GetOutputPort("mask"), localizer.GetInputPort("mask"))
        builder.Connect(localizer.GetOutputPort("tip_measurements"),
                        counts.GetInputPort("tip_measurements"))
        for name in ("left_image", "right_image", "image_time"):
            builder.ExportInput(latency.GetInputPort(name), name)
        if true_masks:
            builder.ExportInput(latency.GetInputPort("left_true_mask"), "left_true_mask")
        measurements = localizer.GetOutputPort("tip_measurements")
        tool_mask = segmenter.GetOutputPort("mask")
    else:
        noise = OracleNoise(0.0, 0.0, 0.0) if oracle == "oracle-3d" else (oracle_noise
                                                                           or OracleNoise())
        source = builder.AddNamedSystem("oracle", OracleTips(
            timing, camera.fx, camera.baseline, (camera.height, camera.width), noise, seed,
            merge_px=MERGE_FRACTION * camera.width))
        builder.ExportInput(source.GetInputPort("true_tips"), "true_tips")
        measurements = source.GetOutputPort("tip_measurements")
        no_mask = builder.AddNamedSystem("no_tool_mask", ConstantValueSource(
            AbstractValue.Make(ToolMask(None, None, f"{oracle}: no images"))))
        tool_mask = no_mask.get_output_port()

    estimator = builder.AddNamedSystem("estimator", TipEstimator(
        timing, _filter_factory(scenario, camera, timing.period)))
    supervisor = builder.AddNamedSystem("supervisor", SupervisorSystem(
        timing, config, model, np.asarray(scenario.station.home_q, float)))
    servo = builder.AddNamedSystem("servo", ServoSystem(
        timing, method or sv.method, model, sv.gain_per_s, sv.tip_speed_limit_m_per_s,
        (sv.blend_start, sv.blend_end), scenario.horizon_controller(), config))

    if faults is not None and faults.of_kind("measurement"):
        lossy = builder.AddNamedSystem("measurement_faults", MeasurementFaults(
            faults, timing.period, timing.estimator_offset))
        builder.Connect(measurements, lossy.GetInputPort("tip_measurements"))
        builder.Connect(lossy.GetOutputPort("tip_measurements"),
                        estimator.GetInputPort("tip_measurements"))
    else:
        builder.Connect(measurements, estimator.GetInputPort("tip_measurements"))
    builder.Connect(estimator.GetOutputPort("tip_estimates"),
                    supervisor.GetInputPort("tip_estimates"))
    builder.Connect(estimator.GetOutputPort("tip_uncertainty"),
                    supervisor.GetInputPort("tip_uncertainty"))
    builder.Connect(supervisor.GetOutputPort("supervisor_output"),
                    servo.GetInputPort("supervisor_output"))
    builder.ExportInput(estimator.GetInputPort("camera_twist"), "camera_twist")
    builder.ExportInput(estimator.GetInputPort("camera_pose"), "camera_pose")
    if oracle is None:  # frozen frames are told by the camera's motion
        builder.ConnectInput("camera_pose", latency.GetInputPort("camera_pose"))
    builder.ConnectInput("camera_pose", servo.GetInputPort("camera_pose"))
    builder.ExportInput(supervisor.GetInputPort("endoscope_q"), "endoscope_q")
    builder.ConnectInput("endoscope_q", servo.GetInputPort("endoscope_q"))
    builder.ExportInput(servo.GetInputPort("tip_pose"), "tip_pose")
    builder.ExportInput(supervisor.GetInputPort("external_wrench"), "external_wrench")
    builder.ExportInput(supervisor.GetInputPort("instructions"), "instructions")
    for name in ("tip_velocity_command", "roll_rate_command", "mode_command", "servo_status"):
        builder.ExportOutput(servo.GetOutputPort(name), name)
    builder.ExportOutput(estimator.GetOutputPort("tip_estimates"), "tip_estimates")
    builder.ExportOutput(supervisor.GetOutputPort("supervisor_output"), "supervisor_output")
    builder.ExportOutput(measurements, "tip_measurements")
    builder.ExportOutput(tool_mask, "tool_mask")
    diagram = builder.Build()
    diagram.set_name("controller")
    return diagram


def closed_loop_overrides(scenario: Scenario, oracle: str | None,
                          true_masks: bool = False) -> dict[str, object]:
    """The station settings the closed loop sets, by dotted name, where they differ from the
    scenario's: the cameras render colour only (station.render_truth_images false; with
    true masks their label images too), at station.closed_loop_render_scale and the
    measurement rate (each capture takes a fresh frame), and not at all with an oracle
    (whose pixels stay at station.render_scale)."""
    st = scenario.station
    vision = oracle is None
    wanted = {"render_rate_hz": scenario.measurement.rate_hz, "render_cameras": vision,
              "render_scale": st.closed_loop_render_scale if vision else st.render_scale,
              "render_truth_images": vision and true_masks}
    return {f"station.{k}": v for k, v in wanted.items() if getattr(st, k) != v}


def closed_loop_scenario(scenario: Scenario, oracle: str | None,
                         true_masks: bool = False) -> Scenario:
    """The scenario with closed_loop_overrides applied (MakeClosedLoop logs them, and
    ClosedLoop.overrides and simulate's report keep them)."""
    changes = {k.split(".", 1)[1]: v for k, v in closed_loop_overrides(
        scenario, oracle, true_masks).items()}
    return dataclasses.replace(scenario, station=dataclasses.replace(scenario.station,
                                                                     **changes))


@dataclasses.dataclass
class ClosedLoop:
    """The closed-loop Diagram and its parts."""

    diagram: Diagram
    station: Diagram
    controller: Diagram
    recorder: LoopRecorder
    scenario: Scenario
    oracle: str | None
    meshcat: object | None = None
    driver: Diagram | None = None  # the simulated robot driver (hardware loops)
    lcm: object | None = None  # the DrakeLcm of the hardware link
    session: object | None = None  # the SessionRecorder of a recorded hardware loop
    camera: CameraModel | None = None  # the rectified left camera of the controller's images
    overrides: dict | None = None  # the station settings the loop set (closed_loop_overrides)
    view_recorder: object | None = None  # the ViewRecorder (MakeClosedLoop(view=True))
    true_masks: bool = False  # the segmenter replaced by the renderer's tool masks

    def supervisor(self) -> SupervisorSystem:
        return self.controller.GetSubsystemByName("supervisor")

    def run_log(self, root_context):
        """The loop recorder's RunLog in a (root) context."""
        return self.recorder.run_log(root_context)

    def views(self, root_context) -> list:
        """The view recorder's views in a (root) context (none without one)."""
        return [] if self.view_recorder is None else self.view_recorder.views(root_context)

    def diagnostics(self, root_context) -> dict[str, dict]:
        """What the stages counted in a (root) context: the segmenter's and the localizer's
        statuses (vision), the estimator's, the servo's failures and, with the vision worker,
        its counts (a resource outside the diagram)."""
        c = self.controller
        out = {}
        if c.HasSubsystemNamed("vision_counts"):
            out.update(c.GetSubsystemByName("vision_counts").counts(root_context))
        out["estimator"] = dict(c.GetSubsystemByName("estimator").estimator_state(
            root_context).counts)
        out["servo"] = {"failures": c.GetSubsystemByName("servo").failures(root_context)}
        prefetcher = self.prefetcher()
        if prefetcher is not None:
            out["vision_worker"] = dict(prefetcher.counts)
        return out

    def prefetcher(self):
        """The vision worker (systems.prefetch.FramePrefetcher), or None."""
        if not self.controller.HasSubsystemNamed("segmenter"):
            return None
        return self.controller.GetSubsystemByName("segmenter").prefetch

    def close(self) -> None:
        """Stop the vision worker (idempotent; a session recording closes on its own,
        loop.session.close())."""
        prefetcher = self.prefetcher()
        if prefetcher is not None:
            prefetcher.close()


def MakeClosedLoop(scenario: Scenario, hardware: bool = False, oracle: str | None = None,
                   method: str | None = None, plant: str = "arm",
                   instructions: Sequence[TimedInstruction] = (),
                   segment: Callable[[np.ndarray], np.ndarray] | None = None,
                   oracle_noise: OracleNoise | None = None, seed: int = 0,
                   log_rate_hz: float = 50.0, meshcat=None, sim_driver: bool = True,
                   lcm=None, record=None, faults: FaultSchedule | None = None,
                   view: bool = False, prefetch: bool = True) -> ClosedLoop:
    """Station + controller + recorder (+ a MeshcatVisualizer when `meshcat` is given).

    Args:
        hardware: the hardware station (stations.hardware: LCM link + camera) instead of the
            simulated one; an oracle needs the simulated driver (the station has no truth).
        sim_driver: with hardware, add the simulated robot driver (stations.sim_driver) to
            the diagram, connected to the station only through LCM (the recorder gets its
            ground truth); False: a real driver answers on scenario.hardware.lcm_url.
        lcm: the hardware link's DrakeLcm (default: one on scenario.hardware.lcm_url).
        record: with hardware, a folder to record the session in (stations.session: the
            robot channels' LCM log + the camera video); call loop.session.close() at the end.
        plant: "arm" (the simulated Virtuose arm, MultibodyPlant) or "ideal" (the ideal RCM
            plant of stations.ideal: oracle loops only, no replay, much faster).
        instructions: the surgeon's instructions over the run.
        faults: faults to inject (endo_drake.faults): image faults between the station's
            cameras and the controller, measurement faults before the EKF, a hand on the
            scope at the simulator's applied_wrench (`endo-drake campaign`).
        view: keep each captured frame's left view and tool mask (loop.view_recorder,
            systems.view_recorder) for the run's overlay video (vision loops).
        Others: as MakeController.
    """
    if hardware and plant != "arm":
        raise ValueError("the hardware station drives one plant, the arm: plant='arm'")
    if hardware and oracle is not None and not sim_driver:
        raise ValueError("the hardware station has no ground truth for an oracle: use full "
                         "vision, or the simulated driver (its truth feeds the oracle)")
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {plant!r}")
    if plant == "ideal" and (oracle is None or meshcat is not None):
        raise ValueError("the ideal plant has no cameras and no geometry: use it with an "
                         "oracle and without Meshcat")
    true_masks = isinstance(segment, TrueMasks)
    if true_masks and (hardware or oracle is not None):
        raise ValueError("true masks come from the simulated station's renderer: a vision "
                         "loop on the simulated station (no hardware, no oracle)")
    overrides = closed_loop_overrides(scenario, oracle, true_masks)
    if overrides:
        log.info("the closed loop sets %s", ", ".join(f"{k}={v}" for k, v in
                                                      overrides.items()))
    scenario = closed_loop_scenario(scenario, oracle, true_masks)
    builder = DiagramBuilder()
    driver = None
    camera = CameraModel.simulated(scenario)
    if hardware:
        from endo_drake.stations.hardware import MakeHardwareStation, make_lcm
        lcm = lcm or make_lcm(scenario)
        station = builder.AddNamedSystem("station", MakeHardwareStation(scenario, lcm,
                                                                        faults))
        camera = CameraModel.for_hardware(scenario)
        if sim_driver:
            from endo_drake.stations.sim_driver import MakeSimDriver
            driver = builder.AddNamedSystem("sim_driver", MakeSimDriver(scenario, lcm, faults))
    elif plant == "ideal":
        from endo_drake.stations.ideal import MakeIdealStation
        station = builder.AddNamedSystem("station", MakeIdealStation(scenario))
    else:
        station = builder.AddNamedSystem("station", MakeSimStation(scenario))
    controller = builder.AddNamedSystem("controller", MakeController(
        scenario, oracle, method, camera=camera, segment=segment, oracle_noise=oracle_noise,
        seed=seed, faults=faults, prefetch=prefetch))
    timing = _timing(scenario)
    recorder = builder.AddNamedSystem("recorder", LoopRecorder(
        log_rate_hz, timing.period, timing.capture_offset, scenario.supervisor_config(),
        merge_px=MERGE_FRACTION * camera.width))

    # The simulator's side: its ground truth and the hand on the scope (the simulated driver
    # in a hardware loop, else the station).
    simulated = driver if driver is not None else station
    if oracle is None:
        images = station
        if faults is not None and faults.of_kind("image"):
            images = builder.AddNamedSystem("image_faults", ImageFaults(
                faults, camera.width, camera.height, timing.period, timing.capture_offset))
            for name in ("left_image", "right_image", "image_time"):
                builder.Connect(station.GetOutputPort(name), images.GetInputPort(name))
        for name in ("left_image", "right_image", "image_time"):
            builder.Connect(images.GetOutputPort(name), controller.GetInputPort(name))
        if true_masks:
            from endo_drake.stations.sim import tool_labels
            truth_mask = builder.AddNamedSystem("true_tool_mask", TrueToolMask(
                tool_labels(station.GetSubsystemByName("plant")), camera.width,
                camera.height))
            builder.Connect(station.GetOutputPort("left_label_image"),
                            truth_mask.GetInputPort("label_image"))
            builder.Connect(truth_mask.GetOutputPort("tool_mask"),
                            controller.GetInputPort("left_true_mask"))
    else:
        builder.Connect(simulated.GetOutputPort("true_tips"),
                        controller.GetInputPort("true_tips"))
    for name in ("endoscope_q", "camera_pose", "tip_pose", "camera_twist"):
        builder.Connect(station.GetOutputPort(name), controller.GetInputPort(name))
    for name in ("tip_velocity_command", "roll_rate_command", "mode_command"):
        builder.Connect(controller.GetOutputPort(name), station.GetInputPort(name))
    no_wrench = builder.AddNamedSystem("no_hand_on_scope", ConstantVectorSource(
        np.zeros(WRENCH.size))).get_output_port()
    if simulated.HasInputPort("applied_wrench"):
        hand_wrench = no_wrench
        if faults is not None and faults.of_kind("hand"):
            from endo_drake.stations.sim import incision_frame
            hand = builder.AddNamedSystem("hand_on_scope", HandOnScope(
                faults, incision_frame(scenario), scenario.station.endoscope_length_m,
                scenario.station.time_step_s))
            builder.Connect(station.GetOutputPort("tip_pose"), hand.GetInputPort("tip_pose"))
            hand_wrench = hand.GetOutputPort("applied_wrench")
        builder.Connect(hand_wrench, simulated.GetInputPort("applied_wrench"))
    if station.HasOutputPort("external_wrench"):
        builder.Connect(station.GetOutputPort("external_wrench"),
                        controller.GetInputPort("external_wrench"))
    else:
        builder.Connect(no_wrench, controller.GetInputPort("external_wrench"))
    if driver is not None:
        clutch = builder.AddNamedSystem("no_clutch", ConstantVectorSource(np.zeros(1)))
        builder.Connect(clutch.get_output_port(), driver.GetInputPort("buttons"))
    script = builder.AddNamedSystem("instructions", ConstantValueSource(
        AbstractValue.Make(tuple(sorted(instructions, key=lambda i: i.time_s)))))
    builder.Connect(script.get_output_port(), controller.GetInputPort("instructions"))

    if simulated.HasOutputPort("true_tips"):
        builder.Connect(simulated.GetOutputPort("true_tips"),
                        recorder.GetInputPort("true_tips"))
    else:  # a real robot: nothing to score the localization against
        none = builder.AddNamedSystem("no_ground_truth", ConstantValueSource(
            AbstractValue.Make([])))
        builder.Connect(none.get_output_port(), recorder.GetInputPort("true_tips"))
    for name in ("endoscope_q", "rcm_deviation"):
        builder.Connect(station.GetOutputPort(name), recorder.GetInputPort(name))
    # the tip as it is: the simulated driver's truth in a hardware loop (the station's comes
    # from the last valid status, which a lost link freezes)
    truth = driver if driver is not None else station
    builder.Connect(truth.GetOutputPort("tip_pose"), recorder.GetInputPort("tip_pose"))
    if station.HasOutputPort("link_status"):
        builder.Connect(station.GetOutputPort("link_status"),
                        recorder.GetInputPort("link_status"))
    for name in ("supervisor_output", "tip_velocity_command", "tip_estimates",
                 "tip_measurements"):
        builder.Connect(controller.GetOutputPort(name), recorder.GetInputPort(name))
    view_recorder = None
    if view and oracle is None:
        from endo_drake.systems.view_recorder import ViewRecorder
        view_recorder = builder.AddNamedSystem("view_recorder", ViewRecorder(
            1.0 / log_rate_hz))
        builder.Connect(controller.GetOutputPort("tool_mask"),
                        view_recorder.GetInputPort("mask"))
    session = None
    if record is not None:
        if not hardware:
            raise ValueError("record: sessions are recorded from the hardware station")
        from endo_drake.stations.session import SessionRecorder
        hw = scenario.hardware
        session = builder.AddNamedSystem("session_recorder", SessionRecorder(
            lcm, [hw.status_channel, hw.command_channel], record, (camera.width, camera.height),
            scenario.station.time_step_s, scenario.measurement.rate_hz, scenario.name))
        for name in ("left_image", "right_image", "image_time"):
            builder.Connect(station.GetOutputPort(name), session.GetInputPort(name))
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer
        geometry = driver if driver is not None else station
        if not geometry.HasOutputPort("query_object"):
            raise ValueError("Meshcat needs the simulator's geometry: a sim station or driver")
        from pydrake.geometry import MeshcatVisualizerParams
        # 30 frames per second of simulated time: a smooth replay at a third of the default
        # 64 Hz's cost (the recording is part of every `simulate` step).
        MeshcatVisualizer.AddToBuilder(builder, geometry.GetOutputPort("query_object"),
                                       meshcat, MeshcatVisualizerParams(publish_period=1 / 30))
    diagram = builder.Build()
    diagram.set_name("closed_loop")
    return ClosedLoop(diagram, station, controller, recorder, scenario, oracle, meshcat,
                      driver, lcm, session, camera, overrides, view_recorder, true_masks)
