"""Hysteresis supervisor stage: tip estimates, the human's force and instructions ->
`SupervisorOutput` (mode, tracked point s, goal s*), stepped at the measurement rate.

Instructions arrive on an abstract input port as a tuple of `TimedInstruction` (time, typed
instruction or text); each is applied once, at the first step at or after its time. A phrase
that does not parse is logged and counted, never fatal.
"""

from __future__ import annotations

import copy
import dataclasses
import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from endo_drake.kinematics import EndoscopeModel
from endo_drake.measurement import StageTiming
from endo_drake.signals import TIP_ESTIMATES, TIP_UNCERTAINTY, WRENCH
from endo_drake.supervision import (
    Instruction,
    InstructionError,
    Mode,
    Supervisor,
    SupervisorConfig,
    SupervisorOutput,
    TipObservation,
)
from endo_drake.systems.estimator import NEVER, unpack_estimates, unpack_uncertainty

log = logging.getLogger(__name__)

_FORCE = WRENCH.slice("force")

__all__ = ["SupervisorStage", "SupervisorSystem", "TimedInstruction", "initial_output"]


@dataclasses.dataclass(frozen=True)
class TimedInstruction:
    """An instruction (typed, or a phrase for supervision.parse_instruction) at time_s."""

    time_s: float
    instruction: Instruction | str


@dataclasses.dataclass
class SupervisorStage:
    """The supervisor, how many instructions it has applied, and the ones it refused."""

    supervisor: Supervisor
    applied: int = 0
    refused: list[tuple[float, str]] = dataclasses.field(default_factory=list)

    def __deepcopy__(self, memo) -> SupervisorStage:
        return SupervisorStage(copy.deepcopy(self.supervisor, memo), self.applied,
                               list(self.refused))


def initial_output(config: SupervisorConfig) -> SupervisorOutput:
    """What the supervisor says before its first step: hold, nothing tracked."""
    return SupervisorOutput(Mode.HOLDING, Mode.HOLDING.station_mode, False, None, None, None,
                            None, False, False, config.target, config.dominance,
                            config.z_star_m, "none yet", config.horizon_enabled)


class SupervisorSystem(LeafSystem):
    """tip_estimates (signals.TIP_ESTIMATES), external_wrench (signals.WRENCH: [torque;
    force], N m and N), endoscope_q (4), instructions (tuple of TimedInstruction),
    tip_uncertainty (signals.TIP_UNCERTAINTY, optional: the estimator's covariances and track
    ages; unconnected, the estimates are taken as certain) ->
    supervisor_output (SupervisorOutput, from state). Home is reached when the tip is within
    `home_tolerance_m` of home_q's tip."""

    def __init__(self, timing: StageTiming, config: SupervisorConfig, model: EndoscopeModel,
                 home_q: np.ndarray, home_tolerance_m: float = 0.002) -> None:
        super().__init__()
        self.timing, self.model = timing, model
        self.home_tip = model.tip_position(np.asarray(home_q, float))
        self.home_tolerance = home_tolerance_m
        self._estimates = self.DeclareVectorInputPort("tip_estimates", TIP_ESTIMATES.size)
        self._wrench = self.DeclareVectorInputPort("external_wrench", WRENCH.size)
        self._q = self.DeclareVectorInputPort("endoscope_q", 4)
        self._instructions = self.DeclareAbstractInputPort("instructions",
                                                           AbstractValue.Make(()))
        self._uncertainty = self.DeclareVectorInputPort("tip_uncertainty",
                                                        TIP_UNCERTAINTY.size)
        self._stage = self.DeclareAbstractState(AbstractValue.Make(SupervisorStage(
            Supervisor(config))))
        self._out = self.DeclareAbstractState(AbstractValue.Make(initial_output(config)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.supervisor_offset,
                                                    self._step)
        self.DeclareStateOutputPort("supervisor_output", self._out)

    def stage(self, root_context) -> SupervisorStage:
        """The supervisor's state (transitions, counts, refusals) in the diagram's context."""
        return self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._stage).get_value()

    def _step(self, context, state) -> None:
        t = context.get_time()
        # `state` starts as a copy of the context's state: change the supervisor in place.
        stage = state.get_mutable_abstract_state(self._stage).get_mutable_value()
        sup = stage.supervisor
        pending = self._instructions.Eval(context) if self._instructions.HasValue(
            context) else ()
        while stage.applied < len(pending) and pending[stage.applied].time_s <= t + 1e-9:
            item = pending[stage.applied]
            stage.applied += 1
            try:
                sup.instruct(item.instruction, t)
            except InstructionError as e:
                stage.refused.append((t, str(e)))
                log.warning("t=%.2f s: instruction %r refused: %s", t, item.instruction, e)
        observations = {}
        uncertainty = (unpack_uncertainty(self._uncertainty.Eval(context))
                       if self._uncertainty.HasValue(context) else {})
        for side, (s, age) in unpack_estimates(self._estimates.Eval(context)).items():
            if age < NEVER:
                P, accepted = uncertainty.get(side, (None, None))
                observations[side] = TipObservation(s, age, P, accepted)
        wrench = np.asarray(self._wrench.Eval(context), float)
        force = float(np.linalg.norm(wrench[_FORCE])) if np.all(np.isfinite(wrench)) else 0.0
        q = np.asarray(self._q.Eval(context), float)
        home = bool(np.all(np.isfinite(q)) and np.linalg.norm(
            self.model.tip_position(q) - self.home_tip) < self.home_tolerance)
        out = sup.step(t, observations.get("left"), observations.get("right"), force,
                       home_reached=home)
        state.get_mutable_abstract_state(self._out).set_value(out)
