"""The simulated station: `MakeSimStation(scenario)`.

A MultibodyPlant with the Virtuose-like arm holding the endoscope through the incision of the
trainer's top wall (the LASTT box trainer), the holder controller (stations.fixture), two
PD-driven graspers through their trocars moved by the simulated surgeon (stations.surgeon), the
stereo cameras (stations.camera), and the station ports of docs/design.md ("Ports"). World
frame: z up, the trainer's floor at z = 0; the incision frame {i} has z pointing into the
trainer.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import LightParameter, MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlantSceneGraph,
    ExternallyAppliedSpatialForce,
    MultibodyPlant,
)
from pydrake.multibody.tree import (
    BodyIndex,
    FixedOffsetFrame,
    Frame,
    ModelInstanceIndex,
    PdControllerGains,
)
from pydrake.solvers import Solve
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, ZeroOrderHold
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor, RgbdSensorDiscrete

from endo_drake.kinematics import camera_twist, endoscope_q
from endo_drake.paths import SDF_DIR, register_package
from endo_drake.scenario import Scenario
from endo_drake.signals import CAMERA_TWIST, WRENCH
from endo_drake.stations.camera import (
    EndoscopeOptics,
    ImageTime,
    TrueTips,
    camera_info,
    render_cameras,
)
from endo_drake.stations.fixture import (
    FixtureController,
    FixtureGains,
    TipReference,
    Workspace,
)
from endo_drake.stations.surgeon import SimulatedSurgeon
from endo_drake.surgeon import SurgeonPlan, plan_lastt

__all__ = ["EndoscopeState", "ExternalWrench", "MakeSimStation", "add_trainer_and_graspers",
           "body_labels", "fix_inputs", "incision_frame", "rendered_camera_info", "solve_arm",
           "surgeon_plan", "tip_reference", "tool_labels"]

#: the graspers' actuated joints, in the order of station.grasper_kp / grasper_kd and of
#: grasper_q (pivot_y, pivot_x, insertion, roll, jaw_a, jaw_b)
GRASPER_ACTUATORS = ("pivot_y", "pivot_x", "insertion", "roll", "jaw_a_joint", "jaw_b_joint")
_TORQUE, _FORCE = WRENCH.slice("torque"), WRENCH.slice("force")


def fix_inputs(station: Diagram, context, tip_velocity=(0.0, 0.0, 0.0), roll_rate: float = 0.0,
               mode: float = 0.0, wrench=(0.0,) * 6) -> None:
    """Fix the station's command inputs in `context` (default: hold still, track mode, no
    hand on the scope) for runs without a controller."""
    station.GetInputPort("tip_velocity_command").FixValue(context, np.asarray(tip_velocity,
                                                                              float))
    station.GetInputPort("roll_rate_command").FixValue(context, [float(roll_rate)])
    station.GetInputPort("mode_command").FixValue(context, [float(mode)])
    station.GetInputPort("applied_wrench").FixValue(context, np.asarray(wrench, float))


def incision_frame(scenario: Scenario) -> RigidTransform:
    """X_WI: the incision frame in the world, z pointing down into the trainer."""
    return RigidTransform(RotationMatrix.MakeXRotation(np.pi),
                          np.asarray(scenario.station.incision_position_m, float))


def _endoscope_sdf(length: float, diameter: float) -> str:
    """endoscope.sdf with the shaft length and diameter (m) of the scenario."""
    root = ET.parse(SDF_DIR / "endoscope.sdf").getroot()
    for visual in root.iter("visual"):
        if visual.get("name") == "shaft":
            visual.find("pose").text = f"0 0 {-length / 2} 0 0 0"
            visual.find("geometry/cylinder/length").text = str(length)
            visual.find("geometry/cylinder/radius").text = str(diameter / 2.0)
    for frame in root.iter("frame"):
        if frame.get("name") == "tip":
            frame.find("pose").text = f"0 0 {-length} 3.141592653589793 0 0"
    return ET.tostring(root, encoding="unicode")


class EndoscopeState(LeafSystem):
    """Endoscope state from the arm state: X_IT and X_IC (abstract), endoscope_q (4) =
    (theta1, theta2, l, roll) and camera_twist (signals.CAMERA_TWIST, [v; w] of {c} in
    {c})."""

    def __init__(self, plant: MultibodyPlant, arm, tip: Frame, camera: Frame,
                 X_WI: RigidTransform) -> None:
        super().__init__()
        self.plant, self.arm, self.tip, self.camera, self.X_WI = plant, arm, tip, camera, X_WI
        self.X_IW = X_WI.inverse()
        self.context = plant.CreateDefaultContext()
        self._x = b""  # the arm state last set in self.context (its bytes)
        self.n = plant.num_velocities(arm)
        self._arm_state = self.DeclareVectorInputPort("arm_state", 2 * self.n)
        self.DeclareAbstractOutputPort("tip_pose", lambda: AbstractValue.Make(RigidTransform()),
                                       self._tip_pose)
        self.DeclareAbstractOutputPort("camera_pose",
                                       lambda: AbstractValue.Make(RigidTransform()),
                                       self._camera_pose)
        self.DeclareVectorOutputPort("endoscope_q", 4, self._q)
        self.DeclareVectorOutputPort("camera_twist", CAMERA_TWIST.size, self._twist)

    def _set(self, context) -> None:
        x = self._arm_state.Eval(context)
        # Setting the state clears the plant's kinematics: only when it changed (the four
        # outputs read the same state).
        key = x.tobytes()
        if key != self._x:
            self.plant.SetPositionsAndVelocities(self.context, self.arm, x)
            self._x = key

    def _X_I(self, frame: Frame) -> RigidTransform:
        return self.X_IW @ self.plant.CalcRelativeTransform(
            self.context, self.plant.world_frame(), frame)

    def _tip_pose(self, context, output) -> None:
        self._set(context)
        output.set_value(self._X_I(self.tip))

    def _camera_pose(self, context, output) -> None:
        self._set(context)
        output.set_value(self._X_I(self.camera))

    def _q(self, context, output: BasicVector) -> None:
        self._set(context)
        X_IT = self._X_I(self.tip)
        output.SetFromVector(endoscope_q(X_IT.translation(), X_IT.rotation().matrix()))

    def _twist(self, context, output: BasicVector) -> None:
        self._set(context)
        V = self.plant.EvalBodySpatialVelocityInWorld(self.context, self.camera.body())
        X_WC = self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(),
                                                self.camera)
        # The body's twist at its origin, shifted to the camera's origin.
        p_BoCo_W = X_WC.translation() - self.plant.EvalBodyPoseInWorld(
            self.context, self.camera.body()).translation()
        output.SetFromVector(camera_twist(V.translational(), V.rotational(),
                                          X_WC.rotation().matrix(), p_BoCo_W))


class ExternalWrench(LeafSystem):
    """applied_wrench (signals.WRENCH) = [torque; force] in the world frame, N m and N,
    applied to the endoscope at its holder (the model frame) -> the plant's applied spatial
    force port, and external_wrench (signals.WRENCH): the same wrench expressed in {i}, as
    the holder's sensor reports it."""

    def __init__(self, body_index, R_WI: RotationMatrix) -> None:
        super().__init__()
        self.body_index = body_index
        self.R_IW = R_WI.inverse().matrix()
        self._applied = self.DeclareVectorInputPort("applied_wrench", WRENCH.size)
        self._last: tuple[bytes, list] = (b"", [])  # (input bytes, its spatial forces)
        # Both depend on the input only (not on time): computed again only when it changes.
        inputs = {self.all_input_ports_ticket()}
        self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
            self._calc, prerequisites_of_calc=inputs)
        self.DeclareVectorOutputPort("external_wrench", WRENCH.size, self._measured,
                                     prerequisites_of_calc=inputs)

    def _wrench(self, context) -> np.ndarray:
        w = np.asarray(self._applied.Eval(context), float)
        return w if np.all(np.isfinite(w)) else np.zeros(WRENCH.size)

    def _measured(self, context, output: BasicVector) -> None:
        w = self._wrench(context)
        output.SetFromVector(WRENCH.pack(torque=self.R_IW @ w[_TORQUE],
                                         force=self.R_IW @ w[_FORCE]))

    def _calc(self, context, output) -> None:
        # A constant source's output is recomputed at every time step (it depends on time for
        # Drake): the plant asks at every step, so the force of an unchanged wrench is reused.
        key = self._applied.Eval(context).tobytes()
        if key != self._last[0]:
            w = self._wrench(context)
            force = ExternallyAppliedSpatialForce()
            force.body_index = self.body_index
            force.p_BoBq_B = np.zeros(3)
            force.F_Bq_W = SpatialForce(w[_TORQUE], w[_FORCE])
            self._last = (key, [force])
        output.set_value(self._last[1])


def solve_arm(plant: MultibodyPlant, arm, tip: Frame, X_WT: RigidTransform,
               guess: np.ndarray) -> np.ndarray:
    """Arm joint angles that put the tip frame at X_WT.

    Raises:
        RuntimeError: no solution (the pose is outside the arm's reach).
    """
    ik = InverseKinematics(plant)
    ik.AddPositionConstraint(tip, np.zeros(3), plant.world_frame(),
                             X_WT.translation() - 1e-5, X_WT.translation() + 1e-5)
    ik.AddOrientationConstraint(tip, RotationMatrix(), plant.world_frame(), X_WT.rotation(),
                                1e-4)
    prog = ik.get_mutable_prog()
    q = ik.q()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, arm, guess)
    prog.SetInitialGuess(q, plant.GetPositions(context))
    result = Solve(prog)
    if not result.is_success():
        raise RuntimeError(f"the arm cannot put the endoscope tip at "
                           f"{np.round(X_WT.translation(), 4).tolist()} m")
    return plant.GetPositionsFromArray(arm, result.GetSolution(q))


def _add_cameras(builder: DiagramBuilder, plant: MultibodyPlant, scene_graph,
                 scenario: Scenario, camera: Frame, graspers: dict) -> None:
    """Left/right RgbdSensors on the endoscope's camera frames (1.6 mm apart along x of {c}),
    rendered at the scenario's rate with a light on the endoscope, through the optics.
    Exports the image ports."""
    st = scenario.station
    params = RenderEngineVtkParams()
    params.default_clear_color = [0.0, 0.0, 0.0]
    params.lights = [LightParameter(type="spot", frame="camera", position=[0.0, 0.0, 0.0],
                                    direction=[0.0, 0.0, 1.0], cone_angle=st.light_cone_deg,
                                    intensity=st.light_intensity,
                                    attenuation_values=[st.light_attenuation_constant,
                                                        st.light_attenuation_linear,
                                                        st.light_attenuation_quadratic])]
    scene_graph.AddRenderer("endoscope", MakeRenderEngineVtk(params))
    info = rendered_camera_info(scenario)
    width, height = info.width(), info.height()
    color, depth = render_cameras(info, "endoscope")
    body = camera.body()
    parent = plant.GetBodyFrameIdOrThrow(body.index())
    X_BC = camera.GetFixedPoseInBodyFrame()
    baseline = scenario.endoscope.stereo_baseline_mm / 1000.0
    period = 1.0 / st.render_rate_hz
    truth = st.render_truth_images
    # Colour only: the cameras render just the square around the content disc (the optics
    # blacks out the rest anyway): 56 % of the pixels of a 16:9 image.
    square = not truth and width > height
    if square:
        x0 = (width - height) // 2
        color, _ = render_cameras(CameraInfo(height, height, info.focal_x(), info.focal_y(),
                                             info.center_x() - x0, info.center_y()),
                                  "endoscope")
    for side, X in (("left", X_BC), ("right", X_BC @ RigidTransform([baseline, 0.0, 0.0]))):
        optics = builder.AddNamedSystem(f"{side}_optics", EndoscopeOptics(
            width, height, st.vignetting, rendered_width=height if square else None))
        if truth:
            sensor = RgbdSensorDiscrete(RgbdSensor(parent, X, color, depth), period, True)
            sensor = builder.AddNamedSystem(f"{side}_camera", sensor)
            builder.Connect(sensor.color_image_output_port(), optics.GetInputPort("color"))
            builder.Connect(sensor.label_image_output_port(), optics.GetInputPort("label"))
            builder.ExportOutput(optics.GetOutputPort("label_image"), f"{side}_label_image")
            if side == "left":
                builder.ExportOutput(sensor.depth_image_32F_output_port(), "depth_image")
        else:  # colour only: a hold samples the sensor's colour port; nothing asks for more
            sensor = builder.AddNamedSystem(f"{side}_camera", RgbdSensor(parent, X, color,
                                                                         depth))
            hold = builder.AddNamedSystem(f"{side}_color_hold", ZeroOrderHold(
                period, AbstractValue.Make(ImageRgba8U(optics.rendered_width, height))))
            builder.Connect(sensor.color_image_output_port(), hold.get_input_port())
            builder.Connect(hold.get_output_port(), optics.GetInputPort("color"))
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        builder.ExportOutput(optics.GetOutputPort("image"), f"{side}_image")
        if side == "left":
            clock = builder.AddNamedSystem("image_time", ImageTime(period))
            builder.ExportOutput(clock.GetOutputPort("image_time"), "image_time")


def _add_arm_and_scope(plant: MultibodyPlant, parser: Parser, scenario: Scenario
                       ) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """The Virtuose arm welded at its base and the endoscope welded to its flange."""
    st = scenario.station
    (arm,) = parser.AddModels(url="package://endo_drake/virtuose6d.sdf")
    (scope,) = parser.AddModelsFromString(_endoscope_sdf(
        st.endoscope_length_m, scenario.endoscope.shaft_diameter_mm / 1000.0), "sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base", arm),
                     RigidTransform(np.asarray(st.arm_base_position_m, float)))
    plant.WeldFrames(plant.GetFrameByName("flange", arm),
                     plant.GetFrameByName("endoscope", scope))
    # (The SDF's joint effort limits give each arm joint its actuator.)
    return arm, scope


def surgeon_plan(scenario: Scenario, seed: int | None = None) -> SurgeonPlan:
    """The scenario's LASTT plan for the simulated surgeon (seed: instead of surgeon.seed)."""
    sur = scenario.surgeon
    return plan_lastt(sur.seed if seed is None else seed, sur.pins, sur.speed_m_s, sur.pause_s,
                      sur.fast_move_probability, sur.fast_speed_m_s, sur.dominant)


def add_trainer_and_graspers(plant: MultibodyPlant, parser: Parser,
                             shaft_rgb: Sequence[float] | None = None) -> dict:
    """The LASTT trainer and the left and right graspers welded at their incisions, their
    shafts of diffuse colour shaft_rgb (RGB, 0..1; None: grasper.sdf's own); returns
    {side: model instance}."""
    (trainer,) = parser.AddModels(url="package://endo_drake/lastt_trainer.sdf")
    grasper_sdf = _grasper_sdf(shaft_rgb)
    graspers = {}
    for side in ("left", "right"):
        (g,) = parser.AddModelsFromString(
            grasper_sdf.replace('<model name="grasper">', f'<model name="{side}_grasper">'),
            "sdf")
        plant.WeldFrames(plant.GetFrameByName(f"{side}_incision", trainer),
                         plant.GetFrameByName("trocar", g))
        graspers[side] = g
    return graspers


def _grasper_sdf(shaft_rgb: Sequence[float] | None) -> str:
    """grasper.sdf with the shaft's diffuse colour set (None: as the file has it)."""
    if shaft_rgb is None:
        return (SDF_DIR / "grasper.sdf").read_text()
    root = ET.parse(SDF_DIR / "grasper.sdf").getroot()
    (diffuse,) = [v.find("material/diffuse") for v in root.iter("visual")
                  if v.get("name") == "shaft"]
    diffuse.text = " ".join(f"{float(c):g}" for c in shaft_rgb) + " 1"
    return ET.tostring(root, encoding="unicode")


def rendered_camera_info(scenario: Scenario) -> CameraInfo:
    """Intrinsics of the images the simulated cameras render (the camera's resolution times
    station.render_scale)."""
    st = scenario.station
    width = max(16, int(round(scenario.camera.width_px * st.render_scale)))
    height = max(16, int(round(scenario.camera.height_px * st.render_scale)))
    return camera_info(width, height, scenario.endoscope.field_of_view_deg)


def tip_reference(scenario: Scenario) -> TipReference:
    """The reference trajectory of the tip (fixture.TipReference) from the scenario: its
    speed and acceleration limits, the home and initial poses, the hardware workspace."""
    st = scenario.station
    model = scenario.endoscope.model()
    home, q_init = np.asarray(st.home_q, float), np.asarray(st.initial_q, float)
    return TipReference(st.time_step_s, scenario.servo.tip_speed_limit_m_per_s,
                        st.tip_acceleration_limit_m_s2, model.tip_position(home), home[3],
                        model.tip_position(q_init), q_init[3], Workspace.from_scenario(scenario))


def body_labels(plant: MultibodyPlant) -> dict[int, str]:
    """Render label value -> "model/body" it shows (MultibodyPlant labels each visual geometry
    with its body's index), e.g. "left_grasper/jaw_a"."""
    labels = {}
    for i in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        labels[i] = f"{plant.GetModelInstanceName(body.model_instance())}/{body.name()}"
    return labels


def tool_labels(plant: MultibodyPlant, part: str = "") -> list[int]:
    """The render labels of the graspers' bodies (body_labels), or of those whose body name
    starts with `part` (e.g. "jaw")."""
    return [v for v, n in body_labels(plant).items() if f"_grasper/{part}" in n]


def MakeSimStation(scenario: Scenario, reference_input: bool = False) -> Diagram:
    """The simulated station Diagram with the station ports of docs/design.md ("Ports"; see
    the module docstring).

    Inputs: tip_velocity_command (3), roll_rate_command (1), mode_command (1),
    applied_wrench (6). Outputs: endoscope_q (4), camera_pose (X_IC), tip_pose (X_IT),
    camera_twist (6), rcm_deviation (1), arm_state (12), reference (signals.REFERENCE),
    external_wrench (signals.WRENCH, in {i}); the simulator's truth: true_tips, query_object
    and, with cameras and station.render_truth_images, left/right_label_image and
    depth_image (without it only the colour images are rendered: the closed loop's
    setting).

    reference_input=True leaves the reference trajectory out (the robot's side of the link,
    stations.sim_driver): inputs reference (signals.REFERENCE, fixture.TipReference's) and
    tip_stiffness (1, N/m) instead of the three command inputs.
    """
    st = scenario.station
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, st.time_step_s)
    plant.set_name("plant")
    parser = Parser(plant)
    register_package(parser.package_map())
    arm, scope = _add_arm_and_scope(plant, parser, scenario)
    graspers = add_trainer_and_graspers(plant, parser, st.grasper_shaft_rgb)
    tip = plant.GetFrameByName("tip", scope)
    model = scenario.endoscope.model()
    camera = plant.AddFrame(FixedOffsetFrame("camera", tip, RigidTransform(model.X_TC)))
    for g in graspers.values():  # (actuator indices by model exist only after Finalize)
        for name, kp, kd in zip(GRASPER_ACTUATORS, st.grasper_kp, st.grasper_kd, strict=True):
            plant.GetJointActuatorByName(name, g).set_controller_gains(
                PdControllerGains(p=kp, d=kd))
    plant.Finalize()

    X_WI = incision_frame(scenario)
    q_init = np.asarray(st.initial_q, float)
    X_WT0 = X_WI @ RigidTransform(model.tip_pose(q_init))
    q_arm = solve_arm(plant, arm, tip, X_WT0, np.asarray(st.arm_ik_guess, float))
    plant.SetDefaultPositions(arm, q_arm)

    period = st.time_step_s
    if not reference_input:
        reference = builder.AddNamedSystem("tip_reference", tip_reference(scenario))
    fx = scenario.fixture
    gains = FixtureGains(tip_stiffness=fx.stiffness_n_per_mm * 1000.0,
                         rcm_stiffness=st.rcm_stiffness_n_per_mm * 1000.0,
                         damping_ratio=st.damping_ratio,
                         roll_stiffness=fx.roll_stiffness_n_m_per_rad,
                         joint_damping=fx.joint_damping_n_m_s_per_rad,
                         comanipulation_damping=st.comanipulation_damping)
    # The controller's model of the arm holds the arm and the scope only (6 joints, not the
    # plant's 18 with the graspers'): its mass matrix, gravity and Jacobians are 3x cheaper.
    control_plant = MultibodyPlant(0.0)
    control_parser = Parser(control_plant)
    register_package(control_parser.package_map())
    control_arm, control_scope = _add_arm_and_scope(control_plant, control_parser, scenario)
    control_tip = control_plant.GetFrameByName("tip", control_scope)
    control_camera = control_plant.AddFrame(FixedOffsetFrame("camera", control_tip,
                                                             RigidTransform(model.X_TC)))
    control_plant.Finalize()
    controller = builder.AddNamedSystem("fixture", FixtureController(
        control_plant, control_arm, control_tip, X_WI, gains, period,
        stiffness_input=reference_input,
        tip_speed_limit=scenario.servo.tip_speed_limit_m_per_s,
        max_tip_force=scenario.robot.peak_force_n))
    # The endoscope's poses and twist from the arm's state, on the same arm-and-scope model.
    state = builder.AddNamedSystem("endoscope_state", EndoscopeState(
        control_plant, control_arm, control_tip, control_camera, X_WI))
    wrench = builder.AddNamedSystem("external_wrench", ExternalWrench(
        plant.GetBodyByName("endoscope", scope).index(), X_WI.rotation()))

    sur = scenario.surgeon
    if sur.enabled:
        plan = surgeon_plan(scenario)
        context = plant.CreateDefaultContext()
        X_WG = {side: plant.CalcRelativeTransform(context, plant.world_frame(),
                                                  plant.GetFrameByName("trocar", g))
                for side, g in graspers.items()}
        surgeon = builder.AddNamedSystem("surgeon", SimulatedSurgeon(plan, X_WG))
    for side, g in graspers.items():
        if sur.enabled:
            source = surgeon.GetOutputPort(f"{side}_desired_state")
            q_d = surgeon.q(side, 0.0)
        else:
            q_d = np.asarray(getattr(st, f"{side}_grasper_q"), float)
            hold = builder.AddNamedSystem(
                f"{side}_grasper_hold", ConstantVectorSource(np.concatenate([q_d, np.zeros(6)])))
            source = hold.get_output_port()
        builder.Connect(source, plant.get_desired_state_input_port(g))
        plant.SetDefaultPositions(g, q_d)

    if st.render_cameras:
        _add_cameras(builder, plant, scene_graph, scenario, camera, graspers)
    # Ground-truth tips (in the rendered left image's pixels), with or without cameras.
    tips = {(side, jaw): plant.GetFrameByName(f"tip_{jaw}", g)
            for side, g in graspers.items() for jaw in ("a", "b")}
    truth = builder.AddNamedSystem("true_tips", TrueTips(plant, camera, tips,
                                                         rendered_camera_info(scenario)))
    builder.Connect(plant.get_state_output_port(), truth.GetInputPort("plant_state"))
    builder.ExportOutput(truth.GetOutputPort("true_tips"), "true_tips")

    arm_state = plant.get_state_output_port(arm)
    builder.Connect(arm_state, controller.GetInputPort("arm_state"))
    builder.Connect(arm_state, state.GetInputPort("arm_state"))
    builder.Connect(controller.GetOutputPort("arm_torque"), plant.get_actuation_input_port(arm))
    builder.Connect(wrench.GetOutputPort("spatial_forces"),
                    plant.get_applied_spatial_force_input_port())
    if reference_input:
        builder.ExportInput(controller.GetInputPort("reference"), "reference")
        builder.ExportInput(controller.GetInputPort("tip_stiffness"), "tip_stiffness")
    else:
        builder.Connect(reference.GetOutputPort("reference"), controller.GetInputPort("reference"))
        builder.Connect(state.GetOutputPort("tip_pose"), reference.GetInputPort("tip_pose"))
        for name in ("tip_velocity_command", "roll_rate_command", "mode_command"):
            builder.ExportInput(reference.GetInputPort(name), name)
        builder.ExportOutput(reference.GetOutputPort("reference"), "reference")
    builder.ExportInput(wrench.GetInputPort("applied_wrench"), "applied_wrench")
    for name in ("endoscope_q", "camera_pose", "tip_pose", "camera_twist"):
        builder.ExportOutput(state.GetOutputPort(name), name)
    builder.ExportOutput(controller.GetOutputPort("rcm_deviation"), "rcm_deviation")
    builder.ExportOutput(arm_state, "arm_state")
    builder.ExportOutput(wrench.GetOutputPort("external_wrench"), "external_wrench")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    diagram = builder.Build()
    diagram.set_name("sim_station")
    return diagram
