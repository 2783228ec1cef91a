"""The simulated surgeon as a system: desired grasper joint states from surgeon.SurgeonPlan."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.stations.grasper import grasper_q_many
from endo_drake.surgeon import SurgeonPlan

__all__ = ["SimulatedSurgeon", "plan_grasper_q"]

#: Samples computed at once (vectorised) when the run reaches them.
_BLOCK = 256


def plan_grasper_q(plan: SurgeonPlan, side: str, X_GW: RigidTransform, times: np.ndarray
                   ) -> np.ndarray:
    """Grasper joint values (n, 6) of a hand of the plan at the times (n,), s; X_GW: the
    world in the grasper's trocar frame."""
    p_W, _, opening = plan.evaluate_many(side, times)
    p_G = p_W @ X_GW.rotation().matrix().T + X_GW.translation()
    return grasper_q_many(p_G, opening)


class SimulatedSurgeon(LeafSystem):
    """Outputs {side}_desired_state (12) = [q (6); v (6)] of each grasper (sdf/grasper.sdf's
    actuator order), sampled from the plan every `period` seconds (the PD joints smooth the
    steps; the plan's own velocity is fed forward). The samples are computed in blocks of
    256 at once, ahead of the run."""

    def __init__(self, plan: SurgeonPlan, X_WG: dict[str, RigidTransform],
                 period: float = 0.01) -> None:
        super().__init__()
        self.plan, self.period = plan, float(period)
        self.X_GW = {side: X.inverse() for side, X in X_WG.items()}
        self.sides = list(X_WG)
        self._blocks: dict[int, np.ndarray] = {}
        self._state = self.DeclareDiscreteState(self._sample_at(0))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._sample)
        for i, side in enumerate(self.sides):
            self.DeclareVectorOutputPort(
                f"{side}_desired_state", 12,
                lambda context, output, i=i: output.SetFromVector(
                    context.get_discrete_state(self._state).get_value()[12 * i:12 * i + 12]),
                prerequisites_of_calc={self.discrete_state_ticket(self._state)})

    def q_many(self, side: str, times: np.ndarray) -> np.ndarray:
        """Grasper joint values (n, 6) at the times (n,), s."""
        return plan_grasper_q(self.plan, side, self.X_GW[side], times)

    def desired_many(self, side: str, times: np.ndarray) -> np.ndarray:
        """[q; v] (n, 12) at the times, v by a central difference of q over 2 ms (forward
        at t < 1 ms)."""
        h = 1e-3
        t = np.asarray(times, float).reshape(-1)
        q = self.q_many(side, np.concatenate([t, t + h, np.maximum(t - h, 0.0)]))
        n = len(t)
        v = (q[n:2 * n] - q[2 * n:]) / (h + np.minimum(t, h))[:, None]
        return np.hstack([q[:n], v])

    def q(self, side: str, t: float) -> np.ndarray:
        """Grasper joint values at time t."""
        return self.q_many(side, np.array([t]))[0]

    def desired(self, side: str, t: float) -> np.ndarray:
        """[q; v] at time t (desired_many at one time)."""
        return self.desired_many(side, np.array([t]))[0]

    def _sample_at(self, k: int) -> np.ndarray:
        """The state at the k-th sample time, k * period (from its block)."""
        block = self._blocks.get(k // _BLOCK)
        if block is None:
            if len(self._blocks) > 8:  # the run only goes forward: keep a few
                self._blocks.clear()
            times = (k // _BLOCK * _BLOCK + np.arange(_BLOCK)) * self.period
            block = np.hstack([self.desired_many(side, times) for side in self.sides])
            self._blocks[k // _BLOCK] = block
        return block[k % _BLOCK]

    def _sample(self, context, discrete_state) -> None:
        t = context.get_time()
        k = round(t / self.period)
        if abs(k * self.period - t) < 1e-9:
            x = self._sample_at(k)
        else:  # not on the sampling grid (a context whose time was set by hand)
            x = np.concatenate([self.desired(side, t) for side in self.sides])
        discrete_state.set_value(self._state, x)
