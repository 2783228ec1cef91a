"""Servo stage: the supervisor's tracked point and goal -> the station's commands, stepped at
the measurement rate and held in between (seed: "Visual servoing").

Outputs (from state): tip_velocity_command (3, v^t_t in {t}, m/s, within the speed limit),
roll_rate_command (1, rad/s, the horizon controller), mode_command (1, the station's mode) and
servo_status (4) = [hybrid weight, ||e_n||, saturated (0/1), view solved (0/1)].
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
from endo_drake.supervision import HorizonController, Mode, SupervisorConfig
from endo_drake.systems.supervisor import initial_output

log = logging.getLogger(__name__)

__all__ = ["ServoSystem"]

#: modes in which the horizon controller may roll the scope
ROLLING = (Mode.HOLDING, Mode.TRACKING, Mode.STALE)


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
        self.failures = 0
        self.DeclareAbstractInputPort("supervisor_output",
                                      AbstractValue.Make(initial_output(config)))
        self.DeclareVectorInputPort("endoscope_q", 4)
        self.DeclareAbstractInputPort("tip_pose", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(RigidTransform()))
        self._v = self.DeclareDiscreteState(3)
        self._roll = self.DeclareDiscreteState(1)
        self._mode = self.DeclareDiscreteState([float(Mode.HOLDING.station_mode)])
        self._status = self.DeclareDiscreteState([0.0, 0.0, 0.0, 1.0])
        self.DeclarePeriodicDiscreteUpdateEvent(timing.period, timing.servo_offset, self._step)
        self.DeclareStateOutputPort("tip_velocity_command", self._v)
        self.DeclareStateOutputPort("roll_rate_command", self._roll)
        self.DeclareStateOutputPort("mode_command", self._mode)
        self.DeclareStateOutputPort("servo_status", self._status)
        self._inputs = tuple(self.get_input_port(i) for i in range(self.num_input_ports()))

    def _step(self, context, discrete_state) -> None:
        out = self._inputs[0].Eval(context)
        q = np.asarray(self._inputs[1].Eval(context), float)
        v, status = np.zeros(3), [0.0, 0.0, 0.0, 1.0]
        if out.move and out.s is not None and out.s_star is not None:
            try:
                cmd = servo_command(self.method, out.s, out.s_star, q, self.model, self.gain,
                                    self.v_max, self.blend)
                v = cmd.v
                status = [cmd.weight, cmd.image_error, float(cmd.saturated),
                          float(cmd.view_solved)]
            except ValueError as e:  # a broken q or point: stand still this period
                self.failures += 1
                log.warning("t=%.2f s: servo command failed: %s", context.get_time(), e)
        roll = 0.0
        if out.mode in ROLLING:
            X_IT = self._inputs[2].Eval(context).GetAsMatrix4()
            X_IC = self._inputs[3].Eval(context).GetAsMatrix4()
            roll = self.horizon.roll_rate(X_IT, X_IC, out.horizon_enabled)
        if not (np.all(np.isfinite(v)) and np.isfinite(roll)):
            self.failures += 1
            v, roll = np.zeros(3), 0.0
        discrete_state.get_mutable_vector(self._v).SetFromVector(v)
        discrete_state.get_mutable_vector(self._roll).SetFromVector([roll])
        discrete_state.get_mutable_vector(self._mode).SetFromVector([float(out.station_mode)])
        discrete_state.get_mutable_vector(self._status).SetFromVector(status)
