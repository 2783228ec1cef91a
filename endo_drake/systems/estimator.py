"""Tip EKF stage: one estimation.TipEKF per instrument side, stepped at the measurement rate.

Each step predicts with the camera's twist and then corrects with the newest measurement if it
is new (its frame index changed), as of its capture time where the filters keep their past
steps (the scenario's `estimation.compensate_delay`). Output `tip_estimates`
(signals.TIP_ESTIMATES, 8) =
[s_left (3), age_left, s_right (3), age_right]: s^c in {c} (m) and the time since the side's
last accepted measurement (s; NEVER before the first one, with s = 0). Output
`tip_uncertainty` (signals.TIP_UNCERTAINTY, 20) = per side [the covariance of s^c, 3x3
row-major (m^2), the measurements accepted since its filter last started]
(`unpack_uncertainty`; zeros before the first). A filter whose estimate
leaves the space in front of the camera (z <= MIN_DEPTH_M) restarts from its next
measurement.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.estimation import MIN_DEPTH_M, SIDES, EstimatorState
from endo_drake.measurement import StageTiming, TipMeasurements
from endo_drake.signals import TIP_ESTIMATES, TIP_UNCERTAINTY, tip_estimate

__all__ = ["MIN_DEPTH_M", "NEVER", "SIDES", "UNCERTAINTY_SIZE", "EstimatorState", "TipEstimator",
           "unpack_estimates", "unpack_uncertainty"]

NEVER = 1.0e9


def unpack_estimates(v: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """tip_estimates (signals.TIP_ESTIMATES) -> {side: (s^c, age)}."""
    v = TIP_ESTIMATES.check(v)
    return {side: tip_estimate(v, side) for side in SIDES}


#: the size of tip_uncertainty (signals.TIP_UNCERTAINTY)
UNCERTAINTY_SIZE = TIP_UNCERTAINTY.size
_COV = {side: TIP_UNCERTAINTY.slice(f"cov_{side}") for side in SIDES}
_ACCEPTED = {side: TIP_UNCERTAINTY.index(f"accepted_{side}") for side in SIDES}


def unpack_uncertainty(v: np.ndarray) -> dict[str, tuple[np.ndarray, int]]:
    """tip_uncertainty (signals.TIP_UNCERTAINTY) -> {side: (covariance of s^c (3x3, m^2),
    accepted measurements since the side's filter last started)}."""
    v = TIP_UNCERTAINTY.check(v)
    out = {}
    for side in SIDES:
        count = v[_ACCEPTED[side]]
        out[side] = (v[_COV[side]].reshape(3, 3).copy(),
                     int(count) if np.isfinite(count) and count >= 0 else 0)
    return out


class TipEstimator(LeafSystem):
    """tip_measurements (TipMeasurements), camera_twist (6, [v; w] of {c} in {c}),
    camera_pose (X_IC) -> tip_estimates (TIP_ESTIMATES), tip_uncertainty (TIP_UNCERTAINTY),
    from state.

    `make_filter()` builds one TipEKF (dt = the measurement period)."""

    def __init__(self, timing: StageTiming, make_filter) -> None:
        super().__init__()
        self.timing = timing
        self._measurements = self.DeclareAbstractInputPort(
            "tip_measurements", AbstractValue.Make(TipMeasurements()))
        self._camera_twist = self.DeclareVectorInputPort("camera_twist", 6)
        self._camera_pose = self.DeclareAbstractInputPort("camera_pose",
                                                          AbstractValue.Make(RigidTransform()))
        self._filters = self.DeclareAbstractState(AbstractValue.Make(EstimatorState(
            {side: make_filter() for side in SIDES})))
        self._out = self.DeclareDiscreteState(_pack_estimates({side: None for side in SIDES}))
        self._uncertainty = self.DeclareDiscreteState(np.zeros(TIP_UNCERTAINTY.size))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.estimator_offset,
                                                    self._step)
        self.DeclareStateOutputPort("tip_estimates", self._out)
        self.DeclareStateOutputPort("tip_uncertainty", self._uncertainty)

    def estimator_state(self, root_context) -> EstimatorState:
        """The filters and counts in the diagram's context."""
        return self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._filters).get_value()

    def _step(self, context, state) -> None:
        # `state` starts as a copy of the context's state: change its filters in place.
        est = state.get_mutable_abstract_state(self._filters).get_mutable_value()
        twist = self._camera_twist.Eval(context)
        R_ci = self._camera_pose.Eval(context).rotation().inverse().matrix()
        m = self._measurements.Eval(context)
        est.step(twist, R_ci, m.frame, {tool.side: tool.observation for tool in m.tools},
                 age_s=context.get_time() - m.capture_time)
        state.get_mutable_discrete_state(self._out).SetFromVector(
            _pack_estimates(est.estimates()))
        state.get_mutable_discrete_state(self._uncertainty).SetFromVector(
            _pack_uncertainty(est.uncertainties()))


def _pack_estimates(estimates: dict) -> np.ndarray:
    """tip_estimates of {side: (s^c, age) or None (never measured)}."""
    fields = {}
    for side in SIDES:
        e = estimates[side]
        fields[f"s_{side}"] = np.zeros(3) if e is None else e[0]
        fields[f"age_{side}"] = NEVER if e is None else min(e[1], NEVER)
    return TIP_ESTIMATES.pack(**fields)


def _pack_uncertainty(uncertainties: dict) -> np.ndarray:
    """tip_uncertainty of {side: (covariance 3x3, accepted) or None (not started)}."""
    fields = {}
    for side in SIDES:
        u = uncertainties[side]
        fields[f"cov_{side}"] = np.zeros(9) if u is None else u[0]
        fields[f"accepted_{side}"] = 0.0 if u is None else float(u[1])
    return TIP_UNCERTAINTY.pack(**fields)
