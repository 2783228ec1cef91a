"""Servo stage: the supervisor's tracked point and goal -> the station's commands, stepped at
the measurement rate and held in between (the paper, "Visual servoing for robotic endoscope
control").

Outputs (from state): tip_velocity_command (3, v^t_t in {t}, m/s, within the speed limit),
roll_rate_command (1, rad/s, the horizon controller), mode_command (1, the station's mode) and
servo_status (signals.SERVO_STATUS, 4) = [hybrid weight, ||e_n||, saturated (0/1), view solved
(0/1)].
"""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.kinematics import EndoscopeModel
from endo_drake.measurement import StageTiming
from endo_drake.servo import METHODS, servo_command
from endo_drake.signals import SERVO_STATUS
from endo_drake.supervision import HorizonController, Mode, SupervisorConfig
from endo_drake.systems.supervisor import initial_output

log = logging.getLogger(__name__)

__all__ = ["IDLE_STATUS", "ServoSystem"]

#: modes in which the horizon controller may roll the scope
ROLLING = (Mode.HOLDING, Mode.TRACKING, Mode.STALE)
#: servo_status while the servo does not move the scope
IDLE_STATUS = SERVO_STATUS.pack(hybrid_weight=0.0, image_error=0.0, saturated=0.0,
                                view_solved=1.0)
IDLE_STATUS.setflags(write=False)


class ServoSystem(LeafSystem):
    """supervisor_output (SupervisorOutput), endoscope_q (4), tip_pose (X_IT), camera_pose
    (X_IC) -> the commands (see the module docstring)."""

    def __init__(self, timing: StageTiming, method: str, model: EndoscopeModel, gain: float,
                 v_max: float, blend: tuple[float, float], horizon: HorizonController,
                 config: SupervisorConfig) -> None:
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"unknown servo method {method!r}; choose one of "
                             f"{', '.join(METHODS)}")
        self.method, self.model, self.gain, self.v_max, self.blend = (method, model, gain,
                                                                      v_max, blend)
        self.horizon = horizon
        self._supervisor = self.DeclareAbstractInputPort(
            "supervisor_output", AbstractValue.Make(initial_output(config)))
        self._q = self.DeclareVectorInputPort("endoscope_q", 4)
        self._tip_pose = self.DeclareAbstractInputPort("tip_pose",
                                                       AbstractValue.Make(RigidTransform()))
        self._camera_pose = self.DeclareAbstractInputPort("camera_pose",
                                                          AbstractValue.Make(RigidTransform()))
        self._v = self.DeclareDiscreteState(3)
        self._roll = self.DeclareDiscreteState(1)
        self._mode = self.DeclareDiscreteState([float(Mode.HOLDING.station_mode)])
        self._status = self.DeclareDiscreteState(IDLE_STATUS)
        #: the periods whose command could not be computed (the scope stood still)
        self._failures = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(timing.period, timing.servo_offset, self._step)
        self.DeclareStateOutputPort("tip_velocity_command", self._v)
        self.DeclareStateOutputPort("roll_rate_command", self._roll)
        self.DeclareStateOutputPort("mode_command", self._mode)
        self.DeclareStateOutputPort("servo_status", self._status)

    def failures(self, root_context) -> int:
        """The periods whose command failed (the scope stood still), in a (root) context."""
        return int(self.GetMyContextFromRoot(root_context).get_discrete_state(
            self._failures).get_value()[0])

    def _step(self, context, discrete_state) -> None:
        out = self._supervisor.Eval(context)
        q = np.asarray(self._q.Eval(context), float)
        v, status = np.zeros(3), IDLE_STATUS
        failures = float(context.get_discrete_state(self._failures).get_value()[0])
        if out.move and out.s is not None and out.s_star is not None:
            try:
                cmd = servo_command(self.method, out.s, out.s_star, q, self.model, self.gain,
                                    self.v_max, self.blend)
                v = cmd.v
                status = SERVO_STATUS.pack(
                    hybrid_weight=cmd.weight, image_error=cmd.image_error,
                    saturated=float(cmd.saturated), view_solved=float(cmd.view_solved))
            except ValueError as e:  # a broken q or point: stand still this period
                failures += 1
                log.warning("t=%.2f s: servo command failed: %s", context.get_time(), e)
        roll = 0.0
        if out.mode in ROLLING:
            X_IT = self._tip_pose.Eval(context).GetAsMatrix4()
            X_IC = self._camera_pose.Eval(context).GetAsMatrix4()
            roll = self.horizon.roll_rate(X_IT, X_IC, out.horizon_enabled)
        if not (np.all(np.isfinite(v)) and np.isfinite(roll)):
            failures += 1
            v, roll = np.zeros(3), 0.0
        discrete_state.get_mutable_vector(self._failures).SetFromVector([failures])
        discrete_state.get_mutable_vector(self._v).SetFromVector(v)
        discrete_state.get_mutable_vector(self._roll).SetFromVector([roll])
        discrete_state.get_mutable_vector(self._mode).SetFromVector([float(out.station_mode)])
        discrete_state.get_mutable_vector(self._status).SetFromVector(status)
