"""What the vision stages gave, counted in the Context: each new frame's measurement status
by stage (the report's `degraded`: the segmenter's and the localizer's counts).

The segmenter and the localizer are pure functions of their inputs; their failures reach the
EKF as statuses (TipMeasurements.status), and this system counts each frame's once, at the
estimator's time.
"""

from __future__ import annotations

import dataclasses

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from endo_drake.measurement import StageTiming, TipMeasurements
from endo_drake.systems.localizer import OVER_BUDGET_STATUS
from endo_drake.vision.frame_to_measurement import NOISE_STATUS

__all__ = ["VisionCounts", "count_status"]

#: the counts of each stage, by name (their keys in the report's `degraded`)
SEGMENTER_KEYS = ("segmented", "bad frame", "frozen frame", "segmenter failed")
LOCALIZER_KEYS = ("frames", "no tips", "mask is noise", "localizer failed", "over budget")


@dataclasses.dataclass(frozen=True)
class _Counts:
    last_frame: int = -1
    segmenter: tuple[int, ...] = (0,) * len(SEGMENTER_KEYS)
    localizer: tuple[int, ...] = (0,) * len(LOCALIZER_KEYS)


def count_status(status: str) -> tuple[str | None, str | None]:
    """(the segmenter's key, the localizer's key) that a frame's status counts in (None:
    none): a frame the segmenter could not segment, or that overran its budget, is not
    "segmented"; every frame counts in the localizer's "frames" as well."""
    if status.startswith("bad frame"):
        return "bad frame", None
    if status.startswith("frozen frame"):
        return "frozen frame", None
    if status.startswith("segmenter failed"):
        return "segmenter failed", None
    if status.startswith(OVER_BUDGET_STATUS):
        return None, "over budget"
    if status in ("no tips", NOISE_STATUS):
        return "segmented", status
    if status.startswith("localizer failed"):
        return "segmented", "localizer failed"
    return "segmented", None


class VisionCounts(LeafSystem):
    """Input: tip_measurements. At the estimator's time of each period it counts a new
    frame's status (count_status); `counts(context)` gives them by stage."""

    def __init__(self, timing: StageTiming) -> None:
        super().__init__()
        self._measurements = self.DeclareAbstractInputPort(
            "tip_measurements", AbstractValue.Make(TipMeasurements()))
        self._counts = self.DeclareAbstractState(AbstractValue.Make(_Counts()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.estimator_offset,
                                                    self._count)

    def counts(self, root_context) -> dict[str, dict[str, int]]:
        """{"segmenter": {...}, "localizer": {...}} so far in a (root) context."""
        c: _Counts = self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._counts).get_value()
        return {"segmenter": dict(zip(SEGMENTER_KEYS, c.segmenter, strict=True)),
                "localizer": dict(zip(LOCALIZER_KEYS, c.localizer, strict=True))}

    def _count(self, context, state) -> None:
        c: _Counts = context.get_abstract_state(self._counts).get_value()
        m: TipMeasurements = self._measurements.Eval(context)
        if m.frame < 0 or m.frame == c.last_frame:
            return
        seg, loc = count_status(m.status)
        segmenter, localizer = list(c.segmenter), list(c.localizer)
        if seg is not None:
            segmenter[SEGMENTER_KEYS.index(seg)] += 1
        localizer[0] += 1
        if loc is not None:
            localizer[LOCALIZER_KEYS.index(loc)] += 1
        state.get_mutable_abstract_state(self._counts).set_value(
            _Counts(m.frame, tuple(segmenter), tuple(localizer)))
