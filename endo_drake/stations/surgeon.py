"""The simulated surgeon as a system: desired grasper joint states from surgeon.SurgeonPlan."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.stations.grasper import grasper_q
from endo_drake.surgeon import SurgeonPlan

__all__ = ["SimulatedSurgeon"]


class SimulatedSurgeon(LeafSystem):
    """Outputs {side}_desired_state (12) = [q (6); v (6)] of each grasper (sdf/grasper.sdf's
    actuator order), sampled from the plan every `period` seconds (the PD joints smooth the
    steps; the plan's own velocity is fed forward)."""

    def __init__(self, plan: SurgeonPlan, X_WG: dict[str, RigidTransform],
                 period: float = 0.01) -> None:
        super().__init__()
        self.plan, self.X_GW = plan, {side: X.inverse() for side, X in X_WG.items()}
        self.sides = list(X_WG)
        x0 = np.concatenate([self.desired(side, 0.0) for side in self.sides])
        self._state = self.DeclareDiscreteState(x0)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._sample)
        for i, side in enumerate(self.sides):
            self.DeclareVectorOutputPort(
                f"{side}_desired_state", 12,
                lambda context, output, i=i: output.SetFromVector(
                    context.get_discrete_state(self._state).get_value()[12 * i:12 * i + 12]),
                prerequisites_of_calc={self.discrete_state_ticket(self._state)})

    def q(self, side: str, t: float) -> np.ndarray:
        """Grasper joint values at time t."""
        p, _, opening = self.plan.evaluate(side, t)
        return grasper_q(self.X_GW[side] @ p, opening=opening)

    def desired(self, side: str, t: float) -> np.ndarray:
        """[q; v] at time t, v by a central difference of q over 2 ms."""
        h = 1e-3
        q = self.q(side, t)
        v = (self.q(side, t + h) - self.q(side, max(t - h, 0.0))) / (h + min(t, h))
        return np.concatenate([q, v])

    def _sample(self, context, discrete_state) -> None:
        t = context.get_time()
        discrete_state.set_value(self._state, np.concatenate(
            [self.desired(side, t) for side in self.sides]))
