"""Logs a closed-loop run for the report: the state of the loop at a fixed rate, and every new
measurement with the ground truth of its capture time (sim only).

The log is Context state (immutable chains, report.LogChain, in abstract state): a cloned
context logs on by itself, and `run_log(context)` gives the RunLog of a context.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from endo_drake.measurement import TipMeasurements
from endo_drake.report import LogChain, MeasurementRecord, RunLog, Sample
from endo_drake.signals import TIP_ESTIMATES
from endo_drake.stations.camera import group_pixel, visible_jaw_groups
from endo_drake.supervision import SupervisorConfig
from endo_drake.systems.supervisor import initial_output

__all__ = ["LoopRecorder", "true_tool_points", "visible_tips"]


def visible_tips(true_tips, merge_px: float) -> list[tuple[str, tuple[float, float]]]:
    """The visible jaw tips [(side, (x, y))] as the localizer should find them: the two jaw
    tips of a tool closer than merge_px (closed jaws) count as one tip at their midpoint."""
    out = []
    for side in ("left", "right"):
        for group in visible_jaw_groups(true_tips, side, merge_px):
            x, y = group_pixel(group)
            out.append((side, (float(x), float(y))))
    return out


def true_tool_points(true_tips) -> dict[str, tuple[np.ndarray, bool]]:
    """{side: (tool tip point in {c} = mean of its jaw tips, m; visible = a jaw in view)}."""
    out = {}
    for side in ("left", "right"):
        jaws = [t for t in true_tips if t.side == side]
        if jaws:
            n = len(jaws)
            out[side] = (np.array([sum(t.p_C[i] for t in jaws) / n for i in range(3)]),
                         any(t.visible for t in jaws))
    return out


@dataclasses.dataclass(frozen=True)
class _Record:
    """The recorder's abstract state: the logs so far and the last measurement's frame."""

    samples: LogChain
    measurements: LogChain
    truth: LogChain  # (t, visible tips, tool points) at each capture
    last_frame: int = -1

    def __deepcopy__(self, memo) -> _Record:
        return self  # immutable: its chains are


class LoopRecorder(LeafSystem):
    """Inputs: true_tips, endoscope_q (4), tip_pose (X_IT), rcm_deviation (1),
    supervisor_output, tip_velocity_command (3), tip_estimates (signals.TIP_ESTIMATES),
    tip_measurements and, optionally, link_status. Samples at `rate_hz`; measurements and the
    truth at capture times (every `capture_period` s, at `capture_offset`) as they come.
    `run_log(context)` is the RunLog (the log is in the context's state)."""

    def __init__(self, rate_hz: float, capture_period: float, capture_offset: float,
                 config: SupervisorConfig, merge_px: float = 12.0) -> None:
        super().__init__()
        self.merge_px = merge_px
        self._capture_offset = capture_offset
        self._true_tips = self.DeclareAbstractInputPort("true_tips", AbstractValue.Make([]))
        self._q = self.DeclareVectorInputPort("endoscope_q", 4)
        self._tip_pose = self.DeclareAbstractInputPort("tip_pose",
                                                       AbstractValue.Make(RigidTransform()))
        self._rcm_deviation = self.DeclareVectorInputPort("rcm_deviation", 1)
        self._supervisor = self.DeclareAbstractInputPort(
            "supervisor_output", AbstractValue.Make(initial_output(config)))
        self._command = self.DeclareVectorInputPort("tip_velocity_command", 3)
        self._estimates = self.DeclareVectorInputPort("tip_estimates", TIP_ESTIMATES.size)
        self._measurements = self.DeclareAbstractInputPort(
            "tip_measurements", AbstractValue.Make(TipMeasurements()))
        #: optional: the hardware station's link_status (its state is logged)
        self._link = self.DeclareAbstractInputPort("link_status", AbstractValue.Make(None))
        self._record = self.DeclareAbstractState(AbstractValue.Make(
            _Record(LogChain(), LogChain(), LogChain())))
        # Update events (the log is state) at time t see the loop as the other systems'
        # updates at t left it before t: what a publish event at t saw. The simulator
        # handles a step's last updates only when it goes on (simulate advances the pending
        # events at its end: Simulator.AdvancePendingEvents).
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._sample)
        self.DeclarePeriodicUnrestrictedUpdateEvent(capture_period, capture_offset,
                                                    self._truth)

    def run_log(self, root_context) -> RunLog:
        """The RunLog recorded in a (root) context."""
        record: _Record = self.GetMyContextFromRoot(root_context).get_abstract_state(
            self._record).get_value()
        log = RunLog(samples=record.samples.items(), measurements=record.measurements.items(),
                     merge_px=self.merge_px)
        for t, tips, points in record.truth.items():
            log.truth_at_capture[t] = tips
            log.points_at_capture[t] = points
        return log

    def _truth(self, context, state) -> None:
        record: _Record = context.get_abstract_state(self._record).get_value()
        t = round(context.get_time() - self._capture_offset, 6)
        true_tips = self._true_tips.Eval(context)
        points = {side: p for side, (p, visible) in true_tool_points(true_tips).items()
                  if visible}
        state.get_mutable_abstract_state(self._record).set_value(dataclasses.replace(
            record, truth=record.truth.appended((t, visible_tips(true_tips, self.merge_px),
                                                 points))))

    def _sample(self, context, state) -> None:
        record: _Record = context.get_abstract_state(self._record).get_value()
        t = context.get_time()
        out = self._supervisor.Eval(context)
        points = true_tool_points(self._true_tips.Eval(context))
        samples = record.samples.appended(Sample(
            t=t,
            q=np.array(self._q.Eval(context), float),
            tip_I=self._tip_pose.Eval(context).translation().copy(),
            rcm_deviation=float(self._rcm_deviation.Eval(context)[0]),
            truth=points,
            mode=out.mode.value, target=out.target, dominance=out.dominance,
            z_star=out.z_star_m,
            command=np.array(self._command.Eval(context), float),
            estimates=np.array(self._estimates.Eval(context), float),
            link=(self._link.Eval(context).state.value
                  if self._link.HasValue(context) else "ok"),
            tracked_s=None if out.s is None else np.array(out.s, float)))
        measurements, last = record.measurements, record.last_frame
        m = self._measurements.Eval(context)
        if m.frame >= 0 and m.frame != last:
            last = m.frame
            measurements = measurements.appended(MeasurementRecord(
                t, m.capture_time, m.frame, m.status,
                [(tool.side, xy) for tool in m.tools for xy in tool.tips], m.image_size,
                [(tool.side, (*tool.xy, tool.disparity)) for tool in m.tools]))
        state.get_mutable_abstract_state(self._record).set_value(
            _Record(samples, measurements, record.truth, last))
