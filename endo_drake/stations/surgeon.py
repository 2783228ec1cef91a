"""The simulated surgeon as a system: desired grasper joint states from surgeon.SurgeonPlan."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from endo_drake.stations.grasper import grasper_q
from endo_drake.surgeon import SurgeonPlan

__all__ = ["SimulatedSurgeon"]


class SimulatedSurgeon(LeafSystem):
    """Outputs {side}_desired_state (12) = [q (6); v (6)] of each grasper (sdf/grasper.sdf's
    actuator order) at the current time; depends on time only (no feedthrough)."""

    def __init__(self, plan: SurgeonPlan, X_WG: dict[str, RigidTransform]) -> None:
        super().__init__()
        self.plan, self.X_GW = plan, {side: X.inverse() for side, X in X_WG.items()}
        for side in X_WG:
            self.DeclareVectorOutputPort(
                f"{side}_desired_state", 12,
                lambda context, output, side=side: self._calc(side, context, output),
                prerequisites_of_calc={self.time_ticket()})

    def q(self, side: str, t: float) -> np.ndarray:
        """Grasper joint values at time t."""
        p, _, opening = self.plan.evaluate(side, t)
        return grasper_q(self.X_GW[side] @ p, opening=opening)

    def _calc(self, side: str, context, output: BasicVector) -> None:
        t, h = context.get_time(), 1e-3
        q = self.q(side, t)
        v = (self.q(side, t + h) - self.q(side, max(t - h, 0.0))) / (h + min(t, h))
        output.SetFromVector(np.concatenate([q, v]))
