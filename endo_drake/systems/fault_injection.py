"""Fault injection between the station and the controller (`endo-drake campaign`): thin
LeafSystems over `endo_drake.faults`.

    ImageFaults         left_image, right_image (ImageRgba8U), image_time (1) -> the same,
                        with the schedule's image faults: a dropped frame has a non-finite
                        image_time (the controller's FrameLatency sees no new frame), a frozen
                        one the pixels of the last frame before the freeze, the others their
                        pixels changed (faults.apply_image_fault)
    MeasurementFaults   tip_measurements -> tip_measurements, the schedule's lost measurements
                        replaced by "no frame" (the EKF predicts only), jittered ones
                        delivered one or two frame periods late
    HandOnScope         tip_pose -> applied_wrench (6, [torque; force] in the world frame
                        at the holder): the schedule's hand on the scope's tip
    LinkFaults          message -> message (lcmt_drake_signal): the robot's status (in the
                        simulated driver) or the station's command as the schedule's link
                        faults make it (faults.link_message)
"""

from __future__ import annotations

import math

import numpy as np
from drake import lcmt_drake_signal
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from endo_drake.faults import (
    JITTER_MAX_FRAMES,
    FaultSchedule,
    apply_image_fault,
    frame_dropped,
    frame_lag,
    hand_force,
    hand_target,
    link_message,
)
from endo_drake.measurement import TipMeasurements
from endo_drake.signals import WRENCH, VectorLayout

__all__ = ["DROPPED_STATUS", "HandOnScope", "ImageFaults", "LinkFaults", "MeasurementFaults"]

#: the status of a measurement the fault injection dropped
DROPPED_STATUS = "no frame: dropped by fault injection"


def _image(array: np.ndarray) -> ImageRgba8U:
    h, w = array.shape[:2]
    out = ImageRgba8U(w, h)
    out.mutable_data[:] = array
    return out


class _Held:
    """The pixels (RGBA arrays) of the last frame before a freeze; never written to, so
    Drake's state copies share them."""

    def __init__(self, left: np.ndarray | None = None, right: np.ndarray | None = None
                 ) -> None:
        self.views = (left, right)

    def __deepcopy__(self, memo) -> _Held:
        return self


class ImageFaults(LeafSystem):
    """See the module docstring. The last frame before a freeze is kept in the Context
    (updated every `period` s at `offset`, the cameras' rate, outside frozen episodes)."""

    def __init__(self, schedule: FaultSchedule, width: int, height: int, period: float,
                 offset: float = 0.0) -> None:
        super().__init__()
        self.schedule = schedule
        blank = ImageRgba8U(width, height)
        self._left = self.DeclareAbstractInputPort("left_image", AbstractValue.Make(blank))
        self._right = self.DeclareAbstractInputPort("right_image", AbstractValue.Make(blank))
        self._time = self.DeclareVectorInputPort("image_time", 1)
        self._held = self.DeclareAbstractState(AbstractValue.Make(_Held()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._hold)
        ticket = {self.all_input_ports_ticket(), self.time_ticket(),
                  self.abstract_state_ticket(self._held)}
        self.DeclareAbstractOutputPort("left_image", lambda: AbstractValue.Make(blank),
                                       lambda c, o: self._image(c, o, 0),
                                       prerequisites_of_calc=ticket)
        self.DeclareAbstractOutputPort("right_image", lambda: AbstractValue.Make(blank),
                                       lambda c, o: self._image(c, o, 1),
                                       prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("image_time", 1, self._image_time,
                                     prerequisites_of_calc=ticket)

    def _hold(self, context, state) -> None:
        fault = self.schedule.active(context.get_time(), "image")
        if fault is not None and fault.name == "frozen_frames":
            return
        state.get_mutable_abstract_state(self._held).set_value(_Held(
            np.array(self._left.Eval(context).data), np.array(self._right.Eval(context).data)))

    def _image(self, context, output, view: int) -> None:
        port = self._left if view == 0 else self._right
        fault = self.schedule.active(context.get_time(), "image")
        if fault is None or fault.name in ("camera_drop_burst", "camera_drop_rate"):
            output.set_value(port.Eval(context))
        elif fault.name == "frozen_frames":
            held = context.get_abstract_state(self._held).get_value().views[view]
            output.set_value(port.Eval(context) if held is None else _image(held))
        else:
            output.set_value(_image(apply_image_fault(fault, port.Eval(context).data)))

    def _image_time(self, context, output) -> None:
        t = float(self._time.Eval(context)[0])
        fault = self.schedule.active(context.get_time(), "image")
        output.SetAtIndex(0, math.nan if frame_dropped(fault, t) else t)


class MeasurementFaults(LeafSystem):
    """tip_measurements -> tip_measurements (see the module docstring): lost measurements
    replaced by "no frame", and under image_delay_jitter the measurement of a frame 1 to
    JITTER_MAX_FRAMES periods earlier (faults.frame_lag). The last measurements are kept in
    the Context, every `period` s at `offset` (the EKF's times)."""

    def __init__(self, schedule: FaultSchedule, period: float, offset: float) -> None:
        super().__init__()
        self.schedule = schedule
        self._in = self.DeclareAbstractInputPort("tip_measurements",
                                                 AbstractValue.Make(TipMeasurements()))
        # the last JITTER_MAX_FRAMES measurements of distinct frames, oldest first
        self._recent = self.DeclareAbstractState(AbstractValue.Make(()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._keep)
        self.DeclareAbstractOutputPort(
            "tip_measurements", lambda: AbstractValue.Make(TipMeasurements()), self._calc,
            prerequisites_of_calc={self.all_input_ports_ticket(),
                                   self.abstract_state_ticket(self._recent)})

    def _keep(self, context, state) -> None:
        recent: tuple = context.get_abstract_state(self._recent).get_value()
        m = self._in.Eval(context)
        if m.frame >= 0 and (not recent or recent[-1].frame != m.frame):
            state.get_mutable_abstract_state(self._recent).set_value(
                (*recent, m)[-JITTER_MAX_FRAMES:])

    def _calc(self, context, output) -> None:
        m = self._in.Eval(context)
        fault = self.schedule.active(m.capture_time, "measurement") \
            if math.isfinite(m.capture_time) else None
        lag = frame_lag(fault, m.capture_time)
        if lag:
            recent = context.get_abstract_state(self._recent).get_value()
            # (the measurement kept now is this one when it is not new yet)
            earlier = [r for r in recent if r.frame < m.frame]
            late = earlier[-lag] if lag <= len(earlier) else None
            if late is not None and earlier[-1].frame == m.frame - 1:
                # never a frame older than the one the period before gave: it is lost
                prev = earlier[-1]
                before = prev.frame - frame_lag(self.schedule.active(
                    prev.capture_time, "measurement"), prev.capture_time)
                late = late if late.frame > before else None
            output.set_value(late if late is not None else TipMeasurements(
                status=DROPPED_STATUS))
            return
        output.set_value(TipMeasurements(status=DROPPED_STATUS)
                         if m.frame >= 0 and frame_dropped(fault, m.capture_time) else m)


#: HandOnScope's hand: where it takes the scope's tip to, in {i} (m), and 1 while it holds it
_HAND = VectorLayout("hand_on_scope", [("target_I", 3), ("holding", 1)])
_TARGET, _HOLDING = _HAND.slice("target_I"), _HAND.index("holding")


class HandOnScope(LeafSystem):
    """tip_pose (X_IT) -> applied_wrench (signals.WRENCH, [torque; force] in the world frame at the
    scope's holder, from state): the schedule's hand on the scope's tip (faults.hand_force),
    moved to the holder `length` m up the shaft. Updated every `period` s; the state holds
    the wrench, the hand's target and whether the hand holds the scope."""

    def __init__(self, schedule: FaultSchedule, X_WI: RigidTransform, length: float,
                 period: float) -> None:
        super().__init__()
        self.schedule, self.length = schedule, float(length)
        self.R_WI = X_WI.rotation().matrix()
        self._tip = self.DeclareAbstractInputPort("tip_pose",
                                                  AbstractValue.Make(RigidTransform()))
        self._wrench = self.DeclareDiscreteState(np.zeros(WRENCH.size))
        self._hand = self.DeclareDiscreteState(np.zeros(_HAND.size))  # the hand, held
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareStateOutputPort("applied_wrench", self._wrench)

    def _update(self, context, discrete_state) -> None:
        hand = np.array(context.get_discrete_state(self._hand).get_value(), float)
        t = context.get_time()
        fault = self.schedule.active(t, "hand")
        X_IT = self._tip.Eval(context)
        p, z = X_IT.translation(), X_IT.rotation().matrix()[:, 2]
        if fault is None:
            wrench, hand[:] = np.zeros(WRENCH.size), 0.0
        else:
            if hand[_HOLDING] == 0.0:  # the hand takes the scope: where it will take it
                hand[_TARGET] = hand_target(fault, p) if fault.name == "scope_grabbed" else p
                hand[_HOLDING] = 1.0
            f_W = self.R_WI @ hand_force(fault, t, p, z, hand[_TARGET])
            r_W = self.R_WI @ (self.length * z)  # holder -> tip, world
            wrench = WRENCH.pack(torque=np.cross(r_W, f_W), force=f_W)
        discrete_state.set_value(self._wrench, wrench)
        discrete_state.set_value(self._hand, hand)


class LinkFaults(LeafSystem):
    """message -> message (abstract lcmt_drake_signal): the link faults of `kind` ("status"
    or "command") of the schedule applied at the current time."""

    def __init__(self, schedule: FaultSchedule, kind: str) -> None:
        super().__init__()
        self.schedule, self.kind = schedule, kind
        self._in = self.DeclareAbstractInputPort("message",
                                                 AbstractValue.Make(lcmt_drake_signal()))
        self.DeclareAbstractOutputPort("message",
                                       lambda: AbstractValue.Make(lcmt_drake_signal()),
                                       self._calc)

    def _calc(self, context, output) -> None:
        msg = self._in.Eval(context)
        stamp, values = link_message(self.schedule, self.kind, context.get_time(),
                                     int(msg.timestamp), np.asarray(msg.val, float))
        out = lcmt_drake_signal()
        out.dim, out.coord = msg.dim, list(msg.coord)
        out.val, out.timestamp = values.tolist(), int(stamp)
        output.set_value(out)
