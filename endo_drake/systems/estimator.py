"""Tip EKF stage: one estimation.TipEKF per instrument side, stepped at the measurement rate.

Each step predicts with the camera's twist and then corrects with the newest measurement if it
is new (its frame index changed). Output `tip_estimates` (8) = [s_left (3), age_left,
s_right (3), age_right]: s^c in {c} (m) and the time since the side's last accepted
measurement (s; NEVER before the first one, with s = 0). Output `tip_uncertainty` (20) =
per side [the covariance of s^c, 3x3 row-major (m^2), the measurements accepted since its
filter last started] (`unpack_uncertainty`; zeros before the first). A filter whose estimate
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

__all__ = ["MIN_DEPTH_M", "NEVER", "SIDES", "UNCERTAINTY_SIZE", "EstimatorState", "TipEstimator",
           "unpack_estimates", "unpack_uncertainty"]

NEVER = 1.0e9


def unpack_estimates(v: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """tip_estimates (8) -> {side: (s^c, age)}."""
    v = np.asarray(v, float)
    return {side: (v[4 * i:4 * i + 3].copy(), float(v[4 * i + 3]))
            for i, side in enumerate(SIDES)}


#: per side: the 3x3 covariance of s^c (row-major) and the accepted measurements since start
_PER_SIDE = 10
UNCERTAINTY_SIZE = _PER_SIDE * len(SIDES)


def unpack_uncertainty(v: np.ndarray) -> dict[str, tuple[np.ndarray, int]]:
    """tip_uncertainty (20) -> {side: (covariance of s^c (3x3, m^2), accepted measurements
    since the side's filter last started)}."""
    v = np.asarray(v, float)
    out = {}
    for i, side in enumerate(SIDES):
        block = v[_PER_SIDE * i:_PER_SIDE * (i + 1)]
        count = block[9]
        out[side] = (block[:9].reshape(3, 3).copy(),
                     int(count) if np.isfinite(count) and count >= 0 else 0)
    return out


class TipEstimator(LeafSystem):
    """tip_measurements (TipMeasurements), camera_twist (6, [v; w] of {c} in {c}),
    camera_pose (X_IC) -> tip_estimates (8), tip_uncertainty (20), from state.

    `make_filter()` builds one TipEKF (dt = the measurement period)."""

    def __init__(self, timing: StageTiming, make_filter) -> None:
        super().__init__()
        self.timing = timing
        self.DeclareAbstractInputPort("tip_measurements", AbstractValue.Make(TipMeasurements()))
        self.DeclareVectorInputPort("camera_twist", 6)
        self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(RigidTransform()))
        self._filters = self.DeclareAbstractState(AbstractValue.Make(EstimatorState(
            {side: make_filter() for side in SIDES})))
        self._out = self.DeclareDiscreteState(np.array([0, 0, 0, NEVER] * 2, float))
        self._uncertainty = self.DeclareDiscreteState(np.zeros(UNCERTAINTY_SIZE))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.estimator_offset,
                                                    self._step)
        self.DeclareStateOutputPort("tip_estimates", self._out)
        self.DeclareStateOutputPort("tip_uncertainty", self._uncertainty)
        self._inputs = tuple(self.get_input_port(i) for i in range(self.num_input_ports()))

    def estimator_state(self, root_context) -> EstimatorState:
        """The filters and counts in the diagram's context."""
        return self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._filters).get_value()

    def _step(self, context, state) -> None:
        # `state` starts as a copy of the context's state: change its filters in place.
        est = state.get_mutable_abstract_state(self._filters).get_mutable_value()
        twist = self._inputs[1].Eval(context)
        R_ci = self._inputs[2].Eval(context).rotation().inverse().matrix()
        m = self._inputs[0].Eval(context)
        est.step(twist, R_ci, m.frame, {tool.side: tool.measurement for tool in m.tools})
        out, estimates = [], est.estimates()
        for side in SIDES:
            e = estimates[side]
            out += [0.0, 0.0, 0.0, NEVER] if e is None else [*e[0], min(e[1], NEVER)]
        state.get_mutable_discrete_state(self._out).SetFromVector(out)
        packed = []
        uncertainties = est.uncertainties()
        for side in SIDES:
            u = uncertainties[side]
            packed += [0.0] * _PER_SIDE if u is None else [*u[0].ravel(), float(u[1])]
        state.get_mutable_discrete_state(self._uncertainty).SetFromVector(packed)
