"""The ideal station: `MakeIdealStation(scenario)`, an ideal 4-DoF RCM plant.

The endoscope follows the holder's reference trajectory (stations.fixture.TipReference: speed
and acceleration limits, homing) exactly, pivoting about the incision (RCM deviation 0); the
graspers follow the simulated surgeon exactly (kinematics only). No cameras: it serves the
oracle loops (fast runs, sweeps) and the delay/stiffness analysis. Its ports are the simulated
station's, less the images, arm_state and query_object. Comanipulation holds the scope (no
human in this model).
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from endo_drake.kinematics import EndoscopeModel, camera_twist, shaft_angles
from endo_drake.paths import register_package
from endo_drake.scenario import Scenario
from endo_drake.signals import CAMERA_TWIST, REFERENCE, WRENCH
from endo_drake.stations.camera import TipProjector
from endo_drake.stations.fixture import TipReference
from endo_drake.stations.sim import (
    add_trainer_and_graspers,
    incision_frame,
    rendered_camera_info,
)
from endo_drake.stations.surgeon import SimulatedSurgeon
from endo_drake.surgeon import plan_lastt

__all__ = [
    "IdealEndoscope",
    "KinematicTrueTips",
    "MakeIdealStation",
    "configuration",
    "pivot_camera_twist",
]


def configuration(p_I: np.ndarray, roll: float) -> np.ndarray:
    """q = (theta1, theta2, l, roll) of the endoscope model whose tip is at p_I ({i}, m)."""
    q = np.append(shaft_angles(p_I), float(roll))
    if not (q[2] > 0.0 and np.isfinite(q).all()):
        raise ValueError(f"the tip cannot be at the incision point or undefined, got "
                         f"{np.asarray(p_I, float).tolist()} m")
    return q


_P, _V, _ROLL = REFERENCE.slice("p_I"), REFERENCE.slice("v_I"), REFERENCE.index("roll")


def _vee(W: np.ndarray) -> np.ndarray:
    return np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2.0


def pivot_camera_twist(model: EndoscopeModel, p_I: np.ndarray, v_I: np.ndarray,
                       roll: float = 0.0, roll_rate: float = 0.0, h: float = 1e-4
                       ) -> np.ndarray:
    """[v; w] of {c} in {c} (m/s, rad/s) when the tip at p_I moves at v_I (both in {i}) and
    the shaft rolls at roll_rate, pivoting about the incision: the tip's angular velocity
    from a forward difference of its orientation over h s, shifted to the camera by
    kinematics.camera_twist."""
    p, v = np.asarray(p_I, float), np.asarray(v_I, float)
    X0 = model.tip_pose(configuration(p, roll))
    R1 = model.tip_rotation(configuration(p + h * v, roll + h * roll_rate))
    R0 = X0[:3, :3]
    w_I = R0 @ _vee(R0.T @ (R1 - R0) / h)
    X_IC = X0 @ model.X_TC
    return camera_twist(v, w_I, X_IC[:3, :3], X_IC[:3, 3] - X0[:3, 3])


class IdealEndoscope(LeafSystem):
    """reference (signals.REFERENCE, TipReference's), roll_rate_command (1) -> endoscope_q
    (4), tip_pose (X_IT), camera_pose (X_IC), camera_twist (signals.CAMERA_TWIST, [v; w] of
    {c} in {c}), rcm_deviation (1, 0)."""

    def __init__(self, model: EndoscopeModel) -> None:
        super().__init__()
        self.model = model
        self._reference = self.DeclareVectorInputPort("reference", REFERENCE.size)
        self._roll_rate_command = self.DeclareVectorInputPort("roll_rate_command", 1)
        # The outputs are functions of the inputs alone: cached until those change (not
        # recomputed at every event time of the loop's other systems).
        # q, then X_IT from the cached q, then X_IC from the cached X_IT.
        ref = {self.input_port_ticket(self._reference.get_index())}
        X_TC = RigidTransform(model.X_TC)
        q_port = self.DeclareVectorOutputPort(
            "endoscope_q", 4, lambda c, o: o.SetFromVector(self._q(c)),
            prerequisites_of_calc=ref)
        tip_port = self.DeclareAbstractOutputPort(
            "tip_pose", lambda: AbstractValue.Make(RigidTransform()),
            lambda c, o: o.set_value(RigidTransform(model.tip_pose_unchecked(q_port.Eval(c)))),
            prerequisites_of_calc=ref)
        self.DeclareAbstractOutputPort(
            "camera_pose", lambda: AbstractValue.Make(RigidTransform()),
            lambda c, o: o.set_value(tip_port.Eval(c) @ X_TC), prerequisites_of_calc=ref)
        self.DeclareVectorOutputPort("camera_twist", CAMERA_TWIST.size, self._twist,
                                     prerequisites_of_calc={self.all_input_ports_ticket()})
        self.DeclareVectorOutputPort("rcm_deviation", 1, lambda c, o: o.SetAtIndex(0, 0.0),
                                     prerequisites_of_calc={self.nothing_ticket()})

    def _q(self, context) -> np.ndarray:
        x = self._reference.Eval(context)
        return configuration(x[_P], x[_ROLL])

    def _twist(self, context, output) -> None:
        x = self._reference.Eval(context)
        w = float(self._roll_rate_command.Eval(context)[0])
        output.SetFromVector(pivot_camera_twist(self.model, x[_P], x[_V], x[_ROLL], w))


class KinematicTrueTips(LeafSystem):
    """left/right_desired_state (12 each, the surgeon's grasper joints) and camera_pose (X_IC)
    -> true_tips (list of TrueTip, as the simulated station's)."""

    def __init__(self, plant: MultibodyPlant, graspers: dict, X_WI: RigidTransform, info
                 ) -> None:
        super().__init__()
        self.plant, self.graspers, self.info = plant, graspers, info
        self.X_WI = X_WI
        self.project = TipProjector(info)
        self.context = plant.CreateDefaultContext()
        self.tips = {(side, jaw): plant.GetFrameByName(f"tip_{jaw}", g)
                     for side, g in graspers.items() for jaw in ("a", "b")}
        self._desired = {side: self.DeclareVectorInputPort(f"{side}_desired_state", 12)
                         for side in graspers}
        self._camera_pose = self.DeclareAbstractInputPort("camera_pose",
                                                          AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractOutputPort("true_tips", lambda: AbstractValue.Make([]), self._calc,
                                       prerequisites_of_calc={self.all_input_ports_ticket()})

    def _calc(self, context, output) -> None:
        for side, g in self.graspers.items():
            # the grasper's desired state is [q (6), v (6)]: its joint positions
            self.plant.SetPositions(self.context, g, self._desired[side].Eval(context)[:6])
        X_CW = (self.X_WI @ self._camera_pose.Eval(context)).inverse()
        world = self.plant.world_frame()
        P_W = np.array([self.plant.CalcRelativeTransform(self.context, world, frame)
                        .translation() for frame in self.tips.values()])
        P_C = P_W @ X_CW.rotation().matrix().T + X_CW.translation()
        output.set_value([self.project(side, jaw, p)
                          for (side, jaw), p in zip(self.tips, P_C.tolist(), strict=True)])


def MakeIdealStation(scenario: Scenario, time_step: float = 0.01) -> Diagram:
    """The ideal station (module docstring). Inputs: tip_velocity_command (3),
    roll_rate_command (1), mode_command (1), applied_wrench (6, ignored). Outputs:
    endoscope_q, camera_pose, tip_pose, camera_twist, rcm_deviation, reference, true_tips."""
    st, sur = scenario.station, scenario.surgeon
    model = scenario.endoscope.model()
    builder = DiagramBuilder()
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    register_package(parser.package_map())
    graspers = add_trainer_and_graspers(plant, parser, scenario.station.grasper_shaft_rgb)
    plant.Finalize()

    q_init, home = np.asarray(st.initial_q, float), np.asarray(st.home_q, float)
    reference = builder.AddNamedSystem("tip_reference", TipReference(
        time_step, scenario.servo.tip_speed_limit_m_per_s, st.tip_acceleration_limit_m_s2,
        model.tip_position(home), home[3], model.tip_position(q_init), q_init[3]))
    scope = builder.AddNamedSystem("endoscope", IdealEndoscope(model))
    X_WI = incision_frame(scenario)
    truth = builder.AddNamedSystem("true_tips", KinematicTrueTips(
        plant, graspers, X_WI, rendered_camera_info(scenario)))
    context = plant.CreateDefaultContext()
    X_WG = {side: plant.CalcRelativeTransform(context, plant.world_frame(),
                                              plant.GetFrameByName("trocar", g))
            for side, g in graspers.items()}
    if sur.enabled:
        plan = plan_lastt(sur.seed, sur.pins, sur.speed_m_s, sur.pause_s,
                          sur.fast_move_probability, sur.fast_speed_m_s, sur.dominant)
        # 50 Hz is plenty for kinematic graspers (the arm station's PD joints need 100 Hz).
        surgeon = builder.AddNamedSystem("surgeon", SimulatedSurgeon(plan, X_WG, 0.02))
        sources = {side: surgeon.GetOutputPort(f"{side}_desired_state") for side in graspers}
    else:
        sources = {side: builder.AddNamedSystem(f"{side}_grasper_hold", ConstantVectorSource(
            np.concatenate([np.asarray(getattr(st, f"{side}_grasper_q"), float),
                            np.zeros(6)]))).get_output_port() for side in graspers}
    for side, port in sources.items():
        builder.Connect(port, truth.GetInputPort(f"{side}_desired_state"))

    builder.Connect(reference.GetOutputPort("reference"), scope.GetInputPort("reference"))
    builder.Connect(scope.GetOutputPort("tip_pose"), reference.GetInputPort("tip_pose"))
    builder.Connect(scope.GetOutputPort("camera_pose"), truth.GetInputPort("camera_pose"))
    builder.ExportInput(reference.GetInputPort("tip_velocity_command"), "tip_velocity_command")
    builder.ExportInput(reference.GetInputPort("roll_rate_command"), "roll_rate_command")
    builder.ConnectInput("roll_rate_command", scope.GetInputPort("roll_rate_command"))
    builder.ExportInput(reference.GetInputPort("mode_command"), "mode_command")
    sink = builder.AddNamedSystem("applied_wrench_ignored", _Sink(WRENCH.size))
    builder.ExportInput(sink.GetInputPort("u"), "applied_wrench")
    for name in ("endoscope_q", "camera_pose", "tip_pose", "camera_twist", "rcm_deviation"):
        builder.ExportOutput(scope.GetOutputPort(name), name)
    builder.ExportOutput(reference.GetOutputPort("reference"), "reference")
    builder.ExportOutput(truth.GetOutputPort("true_tips"), "true_tips")
    diagram = builder.Build()
    diagram.set_name("ideal_station")
    return diagram


class _Sink(LeafSystem):
    """An input that nothing reads (the ideal plant has no human on the scope)."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.DeclareVectorInputPort("u", size)
