"""A simulated Virtuose driver: the simulation station wrapped so that it speaks only the
robot's LCM messages (stations.link), the "no ground truth" regime of Drake's hardware_sim.

    VIRTUOSE_COMMAND -> CommandReceiver (checked; watchdog) -> reference, tip_stiffness
        -> MakeSimStation(reference_input=True): the arm's plant, the soft fixture with the
           RCM, the graspers and the simulated surgeon, the stereo cameras
        -> StatusEncoder -> LcmPublisherSystem VIRTUOSE_STATUS (every status_period_s)
        -> ImageEncoder -> LcmPublisherSystem ENDOSCOPE_IMAGES (every rendered frame)

Its own ports: inputs applied_wrench (6, the simulated hand, world frame) and buttons (1,
bit 0 = the clutch); outputs tip_pose, true_tips, query_object: the simulator's truth, for
tests, logs and the replay only (the hardware station never sees them).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from drake import lcmt_drake_signal, lcmt_image_array
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform
from pydrake.systems.framework import (
    BasicVector,
    Diagram,
    DiagramBuilder,
    LeafSystem,
    TriggerType,
)
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem
from pydrake.systems.sensors import ImageRgba8U

from endo_drake.kinematics import tip_twist
from endo_drake.scenario import Scenario
from endo_drake.signals import ARM_STATE, CAMERA_TWIST, REFERENCE, WRENCH
from endo_drake.stations.hardware import Samples, _Queue
from endo_drake.stations.link import (
    RobotCommand,
    RobotStatus,
    decode_command,
    encode_images,
    encode_status,
    screen_messages,
)
from endo_drake.stations.sim import MakeSimStation, rendered_camera_info
from endo_drake.supervision import StationMode

__all__ = ["CommandReceiver", "ImageEncoder", "MakeSimDriver", "StatusEncoder"]

log = logging.getLogger(__name__)

_MOTION = REFERENCE.span("v_I", "a_I")  # the reference's velocity and acceleration
_MODE = REFERENCE.index("mode")
_Q, _V = ARM_STATE.slice("q"), ARM_STATE.slice("v")


@dataclasses.dataclass(frozen=True)
class _Commanded:
    command: RobotCommand | None
    received_at: float
    accepted: int
    rejected: tuple
    last_raw: bytes = b""
    pending: tuple = ()  # out-of-order commands of a clock that may have restarted
    latencies: Samples = Samples()  # (driver time - station time) of each accepted command
    logged: tuple = ()  # ((reason, driver time it was last logged), ...)

    def __deepcopy__(self, memo) -> _Commanded:
        return self


class CommandReceiver(LeafSystem):
    """VIRTUOSE_COMMAND -> the fixture's reference (signals.REFERENCE) and tip_stiffness (1,
    N/m), as a driver does: every message checked (link.decode_command, station time
    increasing), rejected ones counted; no valid command yet, or none for `timeout_s` (the
    watchdog): the comanipulation mode; "hold": keep the held reference with zero
    velocity. Its counts are in its Context's state: counts(context), latencies(context)."""

    def __init__(self, lcm: DrakeLcm, channel: str, period: float, timeout_s: float,
                 max_tip_distance: float, max_speed: float, max_stiffness: float,
                 idle: np.ndarray, stiffness: float) -> None:
        super().__init__()
        self.queue = _Queue(lcm, channel)
        self.timeout_s = timeout_s
        self.limits = (max_tip_distance, max_speed, max_stiffness)
        self.idle, self.default_stiffness = np.asarray(idle, float), float(stiffness)
        self._state = self.DeclareAbstractState(AbstractValue.Make(
            _Commanded(None, -np.inf, 0, ())))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._receive)
        ticket = {self.time_ticket(), self.abstract_state_ticket(self._state)}
        self.DeclareVectorOutputPort("reference", REFERENCE.size, self._reference,
                                     prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("tip_stiffness", 1, self._stiffness,
                                     prerequisites_of_calc=ticket)

    def counts(self, context) -> dict:
        got = context.get_abstract_state(self._state).get_value()
        return {"accepted": got.accepted, "rejected": dict(got.rejected)}

    def latencies(self, context) -> list[float]:
        """(driver time of use - station time of sending) of each accepted command, s, in
        order."""
        return context.get_abstract_state(self._state).get_value().latencies.values()

    def _receive(self, context, state) -> None:
        old = context.get_abstract_state(self._state).get_value()
        command, received_at, accepted = old.command, old.received_at, old.accepted
        rejected, last_raw, now = old.rejected, old.last_raw, context.get_time()
        logged_at, latencies = old.logged, old.latencies
        good, errors, pending = screen_messages(
            self.queue.drain(), lambda raw: decode_command(raw, *self.limits),
            command.time if command is not None else -np.inf, last_raw, "command",
            old.pending)
        if errors:
            counts = dict(rejected)
            logged = dict(logged_at)  # reason -> driver time it was last logged
            for error in errors:
                counts[error.reason] = counts.get(error.reason, 0) + 1
                if now - logged.get(error.reason, -np.inf) >= 1.0:  # once a second a reason
                    logged[error.reason] = now
                    log.warning("driver rejected a command at %.3f s: %s (%d %s so far)",
                                now, error, counts[error.reason], error.reason)
            rejected = tuple(sorted(counts.items()))
            logged_at = tuple(sorted(logged.items()))
        for raw, new in good:
            command, received_at, accepted, last_raw = new, now, accepted + 1, raw
            latencies = latencies.appended(now - new.time)
        state.get_mutable_abstract_state(self._state).set_value(_Commanded(
            command, received_at, accepted, rejected, last_raw, pending, latencies,
            logged_at))

    def _current(self, context) -> RobotCommand | None:
        got = context.get_abstract_state(self._state).get_value()
        if got.command is None or context.get_time() - got.received_at > self.timeout_s:
            return None
        return got.command

    def _reference(self, context, output: BasicVector) -> None:
        command = self._current(context)
        if command is None:
            ref = self.idle.copy()
            ref[_MODE] = float(StationMode.COMANIPULATION)
        else:
            ref = command.reference()
            if command.hold:
                ref[_MOTION] = 0.0
        output.SetFromVector(ref)

    def _stiffness(self, context, output: BasicVector) -> None:
        command = self._current(context)
        output.SetAtIndex(0, command.stiffness if command else self.default_stiffness)


class StatusEncoder(LeafSystem):
    """The arm's state -> the VIRTUOSE_STATUS message (abstract lcmt_drake_signal).

    Inputs: tip_pose (X_IT), camera_pose (X_IC), camera_twist (signals.CAMERA_TWIST),
    arm_state (signals.ARM_STATE), external_wrench (signals.WRENCH, {i}), buttons (1)."""

    def __init__(self) -> None:
        super().__init__()
        self._tip_pose = self.DeclareAbstractInputPort("tip_pose",
                                                       AbstractValue.Make(RigidTransform()))
        self._camera_pose = self.DeclareAbstractInputPort("camera_pose",
                                                          AbstractValue.Make(RigidTransform()))
        self._camera_twist = self.DeclareVectorInputPort("camera_twist", CAMERA_TWIST.size)
        self._arm_state = self.DeclareVectorInputPort("arm_state", ARM_STATE.size)
        self._wrench = self.DeclareVectorInputPort("external_wrench", WRENCH.size)
        self._buttons = self.DeclareVectorInputPort("buttons", 1)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(lcmt_drake_signal()),
                                       self._calc)

    def status(self, context) -> RobotStatus:
        X_IT = self._tip_pose.Eval(context)
        X_IC = self._camera_pose.Eval(context)
        twist = self._camera_twist.Eval(context)
        v_I, w_I = tip_twist(twist, X_IC.rotation().matrix(),
                             X_IC.translation() - X_IT.translation())
        x = self._arm_state.Eval(context)
        buttons = int(round(float(self._buttons.Eval(context)[0])))
        return RobotStatus(context.get_time(), X_IT.translation(),
                           X_IT.rotation().matrix(), v_I, w_I,
                           np.asarray(self._wrench.Eval(context)), x[_Q], x[_V], buttons)

    def _calc(self, context, output) -> None:
        output.set_value(encode_status(self.status(context)))


class ImageEncoder(LeafSystem):
    """left_image, right_image (ImageRgba8U), image_time -> the ENDOSCOPE_IMAGES message."""

    def __init__(self, width: int, height: int, jpeg_quality: int = 0) -> None:
        super().__init__()
        self.jpeg_quality = jpeg_quality
        self._images = {side: self.DeclareAbstractInputPort(
            f"{side}_image", AbstractValue.Make(ImageRgba8U(width, height)))
            for side in ("left", "right")}
        self._image_time = self.DeclareVectorInputPort("image_time", 1)
        self.DeclareAbstractOutputPort("images", lambda: AbstractValue.Make(lcmt_image_array()),
                                       self._calc)

    def _calc(self, context, output) -> None:
        left = np.asarray(self._images["left"].Eval(context).data)
        right = np.asarray(self._images["right"].Eval(context).data)
        t = float(self._image_time.Eval(context)[0])
        output.set_value(encode_images(left, right, t, self.jpeg_quality))


def MakeSimDriver(scenario: Scenario, lcm: DrakeLcm, faults=None) -> Diagram:
    """The simulated driver Diagram (module docstring) on `lcm`; `faults` (a
    faults.FaultSchedule): its status faults change the published status."""
    hw, st = scenario.hardware, scenario.station
    builder = DiagramBuilder()
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    station = builder.AddNamedSystem("sim_station", MakeSimStation(scenario,
                                                                   reference_input=True))
    model = scenario.endoscope.model()
    q0 = np.asarray(st.initial_q, float)
    idle = REFERENCE.pack(p_I=model.tip_position(q0), v_I=np.zeros(3), a_I=np.zeros(3),
                          roll=q0[3], mode=float(StationMode.COMANIPULATION))
    stiffness = scenario.fixture.stiffness_n_per_mm * 1000.0
    receiver = builder.AddNamedSystem("command_receiver", CommandReceiver(
        lcm, hw.command_channel, st.time_step_s, hw.driver_command_timeout_s,
        st.endoscope_length_m, scenario.servo.tip_speed_limit_m_per_s,
        hw.max_stiffness_n_per_mm * 1000.0, idle, stiffness))
    builder.Connect(receiver.GetOutputPort("reference"), station.GetInputPort("reference"))
    builder.Connect(receiver.GetOutputPort("tip_stiffness"),
                    station.GetInputPort("tip_stiffness"))

    encoder = builder.AddNamedSystem("status_encoder", StatusEncoder())
    for name in ("tip_pose", "camera_pose", "camera_twist", "arm_state", "external_wrench"):
        builder.Connect(station.GetOutputPort(name), encoder.GetInputPort(name))
    builder.ExportInput(encoder.GetInputPort("buttons"), "buttons")
    status = builder.AddNamedSystem("status_publisher", LcmPublisherSystem.Make(
        channel=hw.status_channel, lcm_type=lcmt_drake_signal, lcm=lcm,
        publish_period=hw.status_period_s, publish_triggers={TriggerType.kPeriodic}))
    if faults is not None and faults.of_kind("status"):
        from endo_drake.systems.fault_injection import LinkFaults
        lossy = builder.AddNamedSystem("status_faults", LinkFaults(faults, "status"))
        builder.Connect(encoder.GetOutputPort("status"), lossy.GetInputPort("message"))
        builder.Connect(lossy.GetOutputPort("message"), status.get_input_port())
    else:
        builder.Connect(encoder.GetOutputPort("status"), status.get_input_port())

    if st.render_cameras:
        info = rendered_camera_info(scenario)
        images = builder.AddNamedSystem("image_encoder", ImageEncoder(
            info.width(), info.height(), hw.image_jpeg_quality))
        for name in ("left_image", "right_image", "image_time"):
            builder.Connect(station.GetOutputPort(name), images.GetInputPort(name))
        camera = builder.AddNamedSystem("image_publisher", LcmPublisherSystem.Make(
            channel=hw.image_channel, lcm_type=lcmt_image_array, lcm=lcm,
            publish_period=1.0 / st.render_rate_hz,
            publish_offset=st.time_step_s, publish_triggers={TriggerType.kPeriodic}))
        builder.Connect(images.GetOutputPort("images"), camera.get_input_port())

    builder.ExportInput(station.GetInputPort("applied_wrench"), "applied_wrench")
    for name in ("tip_pose", "true_tips", "query_object"):
        builder.ExportOutput(station.GetOutputPort(name), name)
    diagram = builder.Build()
    diagram.set_name("sim_driver")
    return diagram
