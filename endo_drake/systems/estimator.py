"""Tip EKF stage: one estimation.TipEKF per instrument side, stepped at the measurement rate.

Each step predicts with the camera's twist and then corrects with the newest measurement if it
is new (its frame index changed). Output `tip_estimates` (8) = [s_left (3), age_left,
s_right (3), age_right]: s^c in {c} (m) and the time since the side's last accepted
measurement (s; NEVER before the first one, with s = 0). A filter whose estimate leaves the
space in front of the camera (z <= MIN_DEPTH_M) restarts from its next measurement.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.estimation import TipEKF
from endo_drake.measurement import StageTiming, TipMeasurements

__all__ = ["NEVER", "SIDES", "EstimatorState", "TipEstimator", "unpack_estimates"]

NEVER = 1.0e9
#: an estimate closer to the camera than this (m) is not a tip: the filter restarts
MIN_DEPTH_M = 0.005
SIDES = ("left", "right")


@dataclasses.dataclass
class EstimatorState:
    """The filters, the last frame used and what happened to the measurements."""

    filters: dict[str, TipEKF]
    last_frame: int = -1
    counts: dict[str, int] = dataclasses.field(default_factory=lambda: {
        "frames": 0, "measurements": 0, "accepted": 0, "rejected": 0, "no disparity": 0,
        "bad inputs": 0, "non-physical": 0})

    def __deepcopy__(self, memo) -> EstimatorState:
        return EstimatorState({side: copy.deepcopy(f, memo) for side, f in self.filters.items()},
                              self.last_frame, dict(self.counts))


def unpack_estimates(v: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """tip_estimates (8) -> {side: (s^c, age)}."""
    v = np.asarray(v, float)
    return {side: (v[4 * i:4 * i + 3].copy(), float(v[4 * i + 3]))
            for i, side in enumerate(SIDES)}


class TipEstimator(LeafSystem):
    """tip_measurements (TipMeasurements), camera_twist (6, [v; w] of {c} in {c}),
    camera_pose (X_IC) -> tip_estimates (8, from state).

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
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.estimator_offset,
                                                    self._step)
        self.DeclareStateOutputPort("tip_estimates", self._out)
        self._inputs = tuple(self.get_input_port(i) for i in range(self.num_input_ports()))

    def estimator_state(self, root_context) -> EstimatorState:
        """The filters and counts in the diagram's context."""
        return self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._filters).get_value()

    def _step(self, context, state) -> None:
        # `state` starts as a copy of the context's state: change its filters in place.
        est = state.get_mutable_abstract_state(self._filters).get_mutable_value()
        twist = np.asarray(self._inputs[1].Eval(context), float)
        R_ci = self._inputs[2].Eval(context).rotation().inverse().matrix()
        if not (np.all(np.isfinite(twist)) and np.all(np.isfinite(R_ci))):
            est.counts["bad inputs"] += 1
            twist, R_ci = np.zeros(6), None
        for ekf in est.filters.values():
            ekf.predict(twist, R_ci)
        m = self._inputs[0].Eval(context)
        if m.frame != est.last_frame and m.frame >= 0:
            est.last_frame = m.frame
            est.counts["frames"] += 1
            for tool in m.tools:
                if tool.side not in est.filters:
                    continue
                est.counts["measurements"] += 1
                z = tool.measurement
                if z is None:
                    est.counts["no disparity"] += 1
                    continue
                ok = est.filters[tool.side].update(z).accepted
                est.counts["accepted" if ok else "rejected"] += 1
        out = []
        for side in SIDES:
            ekf = est.filters[side]
            if ekf.initialized and not (np.all(np.isfinite(ekf.x))
                                        and ekf.x[2] > MIN_DEPTH_M):
                ekf.reset()  # behind (or at) the camera: not a tip; wait for a measurement
                est.counts["non-physical"] += 1
            if ekf.initialized:
                out += [*ekf.position, min(ekf.time_since_update, NEVER)]
            else:
                out += [0.0, 0.0, 0.0, NEVER]
        state.get_mutable_discrete_state(self._out).SetFromVector(out)
