"""The hardware station: `MakeHardwareStation(scenario)`, the same ports as the simulated one
over the robot's LCM link (stations.link has the messages) and the endoscope's camera.

    tip_velocity_command, roll_rate_command, mode_command
        -> LinkGate (zero motion unless the robot's status is fresh)
        -> TipReference (the same reference trajectory as the simulation: speed, acceleration
           and workspace limits)
        -> CommandSender (clamps again, holds or falls back to comanipulation on a stale
           link) -> LcmPublisherSystem VIRTUOSE_COMMAND -> the Virtuose driver
    the driver -> VIRTUOSE_STATUS -> StatusReceiver (checks and counts every message)
        -> endoscope_q, tip_pose, camera_pose, camera_twist, rcm_deviation, arm_state,
           external_wrench, link_status
    camera: ENDOSCOPE_IMAGES (LcmSubscriberSystem -> ImageReceiver) or in-process capture
        (framegrabber device or video; row-interleaved stereo split, rows upsampled,
        rectified) -> left_image, right_image, image_time

Ports: those of stations.sim.MakeSimStation minus SIM_ONLY_PORTS (the simulator's ground
truth and the simulated hand), plus HARDWARE_ONLY_PORTS (the link's state).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import logging
import typing

import numpy as np
from drake import lcmt_drake_signal, lcmt_image_array
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import (
    BasicVector,
    Diagram,
    DiagramBuilder,
    LeafSystem,
    TriggerType,
)
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.sensors import ImageRgba8U

from endo_drake.kinematics import camera_twist, endoscope_q, roll_angle
from endo_drake.scenario import Scenario, lcm_url_problem
from endo_drake.signals import ARM_STATE, CAMERA_TWIST, REFERENCE, WRENCH
from endo_drake.stations.fixture import Workspace, shaft_offset
from endo_drake.stations.link import (
    MessageError,
    RobotCommand,
    RobotStatus,
    decode_images,
    decode_status,
    encode_command,
    screen_messages,
    status_follows,
)
from endo_drake.stations.sim import rendered_camera_info, tip_reference
from endo_drake.supervision import StationMode

__all__ = ["HARDWARE_ONLY_PORTS", "SIM_ONLY_PORTS", "CommandSender", "ImageReceiver",
           "LinkGate", "LinkState", "LinkStatus", "MakeHardwareStation", "Samples",
           "StatusReceiver", "endoscope_outputs", "link_report", "make_lcm"]

log = logging.getLogger(__name__)

#: ports of MakeSimStation that the hardware station does not have: the simulator's truth and
#: the simulated hand on the scope (inputs and outputs together)
SIM_ONLY_PORTS = frozenset({"applied_wrench", "true_tips", "query_object", "left_label_image",
                            "right_label_image", "depth_image"})
#: ports only the hardware station has
HARDWARE_ONLY_PORTS = frozenset({"link_status"})

_P, _V, _A = (REFERENCE.slice(f) for f in ("p_I", "v_I", "a_I"))
_ROLL, _MODE = REFERENCE.index("roll"), REFERENCE.index("mode")


def make_lcm(scenario: Scenario) -> DrakeLcm:
    """The DrakeLcm of scenario.hardware.lcm_url (memq:// or udpm://GROUP:PORT?ttl=0, checked
    when the scenario is loaded, and here again for a scenario built in code).

    Raises:
        ValueError: a URL that `scenario.lcm_url_problem` refuses; nothing is opened.
    """
    problem = lcm_url_problem(scenario.hardware.lcm_url)
    if problem:
        raise ValueError(f"hardware.lcm_url {scenario.hardware.lcm_url!r}: {problem}")
    return DrakeLcm(scenario.hardware.lcm_url)


class LinkState(enum.Enum):
    NEVER = "never"  # no valid status yet
    SYNC = "sync"  # fresh again after a gap: the reference re-synchronises with the tip
    OK = "ok"
    STALE = "stale"  # older than status_timeout_s: hold still
    LOST = "lost"  # older than comanipulation_after_s: comanipulation


@dataclasses.dataclass(frozen=True)
class LinkStatus:
    """The robot link as the station sees it: state, why, the age of the newest valid status
    (s, inf before the first), the clutch, and the message counts (accepted, rejected by
    reason)."""

    state: LinkState
    reason: str
    age_s: float
    clutch: bool
    accepted: int
    rejected: dict

    @property
    def ok(self) -> bool:
        return self.state is LinkState.OK

    def __deepcopy__(self, memo) -> LinkStatus:
        return self


class Samples(typing.NamedTuple):
    """An append-only sequence of floats as an immutable value, for a list that grows every
    step in abstract state (the link's latencies): appending copies at most SAMPLES_CHUNK
    values (the full chunks before are shared by every later version), and a copy (Drake's,
    of the state on every update and of a cloned Context) is the value itself."""

    chunk: tuple = ()  # the newest values, in order (at most SAMPLES_CHUNK)
    rest: Samples | None = None  # the older ones (full chunks)
    n: int = 0  # how many in all

    def appended(self, value: float) -> Samples:
        """These samples and then `value`."""
        if len(self.chunk) < SAMPLES_CHUNK:
            return _new_tuple(Samples, (self.chunk + (value,), self.rest, self.n + 1))
        return _new_tuple(Samples, ((value,), self, self.n + 1))

    def values(self) -> list[float]:
        """All of them, oldest first."""
        chunks, cell = [], self
        while cell is not None:
            chunks.append(cell.chunk)
            cell = cell.rest
        return [value for chunk in reversed(chunks) for value in chunk]

    def __deepcopy__(self, memo) -> Samples:
        return self  # immutable

    # (compared by value, without recursing down the chain as a tuple would)
    def __eq__(self, other) -> bool:
        return self is other or (isinstance(other, Samples) and self.n == other.n
                                 and self.values() == other.values())

    def __ne__(self, other) -> bool:
        return not self == other

    def __hash__(self) -> int:
        return hash(tuple(self.values()))


#: the values in a Samples' newest chunk at most
SAMPLES_CHUNK = 64
_new_tuple = tuple.__new__
_NO_SAMPLES = Samples()


class _Queue:
    """The raw messages of one LCM channel, in arrival order, until drained (the handler runs
    inside DrakeLcm.HandleSubscriptions, which the diagram's LcmInterfaceSystem calls)."""

    def __init__(self, lcm: DrakeLcm, channel: str) -> None:
        self.items: collections.deque[bytes] = collections.deque()
        lcm.Subscribe(channel, self.items.append)

    def drain(self) -> list[bytes]:
        items = list(self.items)
        self.items.clear()
        return items


def endoscope_outputs(status: RobotStatus, X_TC: RigidTransform) -> dict:
    """The station's robot ports from one status: tip_pose X_IT, camera_pose X_IC,
    endoscope_q (theta1, theta2, l, roll), camera_twist ([v; w] of {c} in {c}) and
    rcm_deviation (distance from the shaft line behind the tip to the incision, m)."""
    X_IT = RigidTransform(RotationMatrix(status.R_IT), status.p_IT)
    X_IC = X_IT @ X_TC
    p, z = status.p_IT, status.R_IT[:, 2]
    twist = camera_twist(status.v_IT, status.w_IT, X_IC.rotation().matrix(),
                         X_IC.translation() - p)
    rcm = float(np.linalg.norm(p + shaft_offset(p, z, np.zeros(3)) * z))  # incision: origin
    return {"tip_pose": X_IT, "camera_pose": X_IC,
            "endoscope_q": endoscope_q(p, status.R_IT), "camera_twist": twist,
            "rcm_deviation": np.array([rcm])}


@dataclasses.dataclass(frozen=True)
class _Received:
    status: RobotStatus | None
    received_at: float  # station time of the newest valid status
    accepted: int
    rejected: tuple  # ((reason, count), ...)
    last_error: str
    last_raw: bytes = b""
    up_since: float = np.inf  # station time of the first status after the latest gap
    outputs: dict | None = None  # endoscope_outputs of `status`
    pending: tuple = ()  # out-of-order statuses of a clock that may have restarted
    resyncs: int = 0  # times the driver's clock was followed back (link.screen_messages)
    latencies: Samples = _NO_SAMPLES  # (station time - driver time) of each accepted status
    logged: tuple = ()  # ((reason, station time it was last logged), ...)
    link_state: LinkState = LinkState.NEVER  # the link's state at the last update (logged)

    def __deepcopy__(self, memo) -> _Received:
        return self


class StatusReceiver(LeafSystem):
    """VIRTUOSE_STATUS -> the robot's ports, every message checked (link.decode_status, and
    driver time strictly increasing) before it is used; rejected ones are counted by reason
    and never passed on. Before the first valid status the ports show `initial` (the
    scenario's start pose) and link_status says "never"; after a gap (and at start-up) it
    says "sync" for a few steps, while the reference takes the tip's pose, then "ok".
    Everything it counts, and the link's state it logs the changes of, is in its Context's
    state (updated every `period`): latencies(context), link(context).

    Outputs: tip_pose, camera_pose (abstract X_IT, X_IC), endoscope_q (4), camera_twist
    (signals.CAMERA_TWIST), rcm_deviation (1), arm_state (signals.ARM_STATE), external_wrench
    (signals.WRENCH, [torque; force] in {i}), link_status (abstract LinkStatus)."""

    def __init__(self, lcm: DrakeLcm, channel: str, period: float, X_TC: RigidTransform,
                 initial: RobotStatus, max_tip_distance: float, timeout_s: float,
                 comanipulation_after_s: float) -> None:
        super().__init__()
        self.queue = _Queue(lcm, channel)
        self.X_TC, self.initial, self.max_tip_distance = X_TC, initial, max_tip_distance
        self._initial_outputs = endoscope_outputs(initial, X_TC)
        self.timeout_s, self.comanipulation_after_s = timeout_s, comanipulation_after_s
        #: after a gap, the reference follows the tip for this long before tracking resumes
        self.resync_s = 2.5 * period
        self._state = self.DeclareAbstractState(AbstractValue.Make(
            _Received(None, -np.inf, 0, (), "")))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._receive)
        state = {self.abstract_state_ticket(self._state)}
        for name, value in (("tip_pose", RigidTransform()), ("camera_pose", RigidTransform())):
            self.DeclareAbstractOutputPort(
                name, lambda value=value: AbstractValue.Make(value),
                lambda context, output, name=name: output.set_value(self._outputs(context)[name]),
                prerequisites_of_calc=state)
        for name, size in (("endoscope_q", 4), ("camera_twist", CAMERA_TWIST.size),
                           ("rcm_deviation", 1)):
            self.DeclareVectorOutputPort(
                name, size, lambda context, output, name=name: output.SetFromVector(
                    self._outputs(context)[name]), prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("arm_state", ARM_STATE.size, self._arm_state,
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("external_wrench", WRENCH.size, self._wrench,
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort(
            "link_status", lambda: AbstractValue.Make(self._link(None, 0.0)),
            lambda context, output: output.set_value(self.link(context)),
            prerequisites_of_calc={self.time_ticket(), *state})

    def _status(self, context) -> RobotStatus:
        received = context.get_abstract_state(self._state).get_value()
        return received.status or self.initial

    def _outputs(self, context) -> dict:
        received = context.get_abstract_state(self._state).get_value()
        return received.outputs if received.outputs is not None else self._initial_outputs

    def _arm_state(self, context, output: BasicVector) -> None:
        s = self._status(context)
        output.SetFromVector(ARM_STATE.pack(q=s.q, v=s.v))

    def _wrench(self, context, output: BasicVector) -> None:
        received = context.get_abstract_state(self._state).get_value()
        # No wrench is reported until the link is up (the supervisor must not see a grab).
        output.SetFromVector(received.status.wrench_I if received.status
                             else np.zeros(WRENCH.size))

    def latencies(self, context) -> list[float]:
        """(station time of use - driver time of the sample) of each accepted status, s,
        in order."""
        return context.get_abstract_state(self._state).get_value().latencies.values()

    def _receive(self, context, state) -> None:
        old = context.get_abstract_state(self._state).get_value()
        status, received_at, up_since = old.status, old.received_at, old.up_since
        accepted, rejected, last_error = old.accepted, old.rejected, old.last_error
        logged_at = old.logged
        now = context.get_time()
        good, errors, pending = screen_messages(
            self.queue.drain(), lambda raw: decode_status(raw, self.max_tip_distance),
            status.time if status is not None else -np.inf, old.last_raw, "status",
            old.pending, last=status, follows=status_follows)
        if errors:
            counts = dict(rejected)
            logged = dict(logged_at)  # reason -> station time it was last logged
            for error in errors:
                counts[error.reason] = counts.get(error.reason, 0) + 1
                # at most one line a second per reason (a flood must not slow the station)
                if now - logged.get(error.reason, -np.inf) >= 1.0:
                    logged[error.reason] = now
                    log.warning("rejected robot status at %.3f s: %s (%d %s so far)", now,
                                error, counts[error.reason], error.reason)
                last_error = str(error)
            rejected = tuple(sorted(counts.items()))
            logged_at = tuple(sorted(logged.items()))
        resyncs = old.resyncs
        if good and status is not None and good[0][1].time <= status.time:
            resyncs += 1
            log.warning("robot status at %.3f s: the driver's clock went back from %.6f to "
                        "%.6f s (a restart?); following it", now, status.time,
                        good[0][1].time)
        last_raw, latencies = old.last_raw, old.latencies
        for raw, new in good:
            if status is None or now - received_at > self.timeout_s:
                up_since = now  # the link comes (back) up
            status, received_at, last_raw = new, now, raw
            accepted += 1
            latencies = latencies.appended(now - new.time)
        received = _Received(
            status, received_at, accepted, rejected, last_error, last_raw, up_since,
            endoscope_outputs(status, self.X_TC) if good else old.outputs, pending, resyncs,
            latencies, logged_at, old.link_state)
        link_state = self._link_state(received, now)
        if link_state is not old.link_state:  # log each change of the link's state
            quiet = link_state in (LinkState.OK, LinkState.SYNC)
            (log.info if quiet else log.warning)("robot link at %.3f s: %s", now,
                                                 self._link(received, now).reason)
            received = dataclasses.replace(received, link_state=link_state)
        state.get_mutable_abstract_state(self._state).set_value(received)

    def _link_state(self, received: _Received | None, now: float) -> LinkState:
        """_link(received, now).state, without the rest (the update's, every step)."""
        if received is None or received.status is None:
            return LinkState.NEVER
        age = now - received.received_at
        if age > self.comanipulation_after_s:
            return LinkState.LOST
        if age > self.timeout_s:
            return LinkState.STALE
        if now - received.up_since < self.resync_s:
            return LinkState.SYNC
        return LinkState.OK

    def _link(self, received: _Received | None, now: float) -> LinkStatus:
        state = self._link_state(received, now)
        if state is LinkState.NEVER:
            rejected = dict(received.rejected) if received else {}
            why = "no valid robot status yet" + (f" (last rejected: {received.last_error})"
                                                 if received and received.last_error else "")
            return LinkStatus(LinkState.NEVER, why, np.inf, False,
                              received.accepted if received else 0, rejected)
        age = now - received.received_at
        if state is LinkState.LOST:
            why = (f"no valid robot status for {age * 1e3:.0f} ms (> "
                   f"{self.comanipulation_after_s * 1e3:.0f} ms): comanipulation")
        elif state is LinkState.STALE:
            why = (f"robot status {age * 1e3:.0f} ms old (> {self.timeout_s * 1e3:.0f} ms): "
                   f"holding")
        elif state is LinkState.SYNC:
            why = ("robot status fresh again: the reference re-synchronises with the tip "
                   "(comanipulation)")
        else:
            why = "ok"
        return LinkStatus(state, why, age, received.status.clutch, received.accepted,
                          dict(received.rejected))

    def link(self, context) -> LinkStatus:
        """The link's state at the context's time (the receiver logs each change of it when
        its state is updated)."""
        return self._link(context.get_abstract_state(self._state).get_value(),
                          context.get_time())


class LinkGate(LeafSystem):
    """The controller's commands -> the reference trajectory, passed only while the link is
    up: with a stale status the tip velocity and roll rate are zero; with the link lost (or
    never up, or synchronising) or the Virtuose's clutch pressed the mode is comanipulation
    (the reference then follows the measured tip).

    Inputs: tip_velocity_command (3), roll_rate_command (1), mode_command (1), link_status.
    Outputs: the same three, gated."""

    def __init__(self) -> None:
        super().__init__()
        self._velocity_command = self.DeclareVectorInputPort("tip_velocity_command", 3)
        self._roll_rate_command = self.DeclareVectorInputPort("roll_rate_command", 1)
        self._mode_command = self.DeclareVectorInputPort("mode_command", 1)
        self._link_status = self.DeclareAbstractInputPort("link_status", AbstractValue.Make(
            LinkStatus(LinkState.NEVER, "", np.inf, False, 0, {})))
        self.DeclareVectorOutputPort("tip_velocity_command", 3, self._velocity)
        self.DeclareVectorOutputPort("roll_rate_command", 1, self._roll)
        self.DeclareVectorOutputPort("mode_command", 1, self._mode)

    def _link(self, context) -> LinkStatus:
        return self._link_status.Eval(context)

    def _velocity(self, context, output: BasicVector) -> None:
        ok = self._link(context).ok
        output.SetFromVector(self._velocity_command.Eval(context) if ok else np.zeros(3))

    def _roll(self, context, output: BasicVector) -> None:
        ok = self._link(context).ok
        output.SetFromVector(self._roll_rate_command.Eval(context) if ok else np.zeros(1))

    def _mode(self, context, output: BasicVector) -> None:
        link = self._link(context)
        if link.state in (LinkState.NEVER, LinkState.SYNC, LinkState.LOST) or link.clutch:
            output.SetAtIndex(0, float(StationMode.COMANIPULATION))
        else:
            output.SetFromVector(self._mode_command.Eval(context))


@dataclasses.dataclass(frozen=True)
class _Sent:
    command: RobotCommand
    clamped: dict  # {"speed" | "acceleration" | "workspace": count}
    held: RobotCommand | None  # the reference frozen when the link went stale

    def __deepcopy__(self, memo) -> _Sent:
        return self


class CommandSender(LeafSystem):
    """The reference (signals.REFERENCE, fixture.TipReference's) -> the VIRTUOSE_COMMAND
    message, made safe before it leaves the process: speed clamped to v_max, acceleration to
    a_max, the position to the workspace (each clamp counted), the stiffness to (0, max]. A
    stale link freezes the reference where it was (hold, zero velocity); a lost link, or none
    yet, sends comanipulation.

    Inputs: reference (signals.REFERENCE), link_status. Output: command (abstract
    lcmt_drake_signal), from state, updated every `period`."""

    def __init__(self, period: float, v_max: float, a_max: float, workspace: Workspace,
                 stiffness: float, initial: RobotCommand) -> None:
        super().__init__()
        self.v_max, self.a_max, self.workspace = v_max, a_max, workspace
        self.stiffness = float(stiffness)
        self._reference = self.DeclareVectorInputPort("reference", REFERENCE.size)
        self._link_status = self.DeclareAbstractInputPort("link_status", AbstractValue.Make(
            LinkStatus(LinkState.NEVER, "", np.inf, False, 0, {})))
        self._state = self.DeclareAbstractState(AbstractValue.Make(_Sent(initial, {}, None)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "command", lambda: AbstractValue.Make(lcmt_drake_signal()),
            lambda context, output: output.set_value(encode_command(self.sent(context))),
            prerequisites_of_calc={self.abstract_state_ticket(self._state)})

    def sent(self, context) -> RobotCommand:
        return context.get_abstract_state(self._state).get_value().command

    def clamped(self, context) -> dict:
        """How often each limit clamped a command: {"speed"|"acceleration"|"workspace": n}."""
        return dict(context.get_abstract_state(self._state).get_value().clamped)

    def _update(self, context, state) -> None:
        old = context.get_abstract_state(self._state).get_value()
        link: LinkStatus = self._link_status.Eval(context)
        ref = np.asarray(self._reference.Eval(context), float)
        t = context.get_time()
        clamped, held = dict(old.clamped), None
        if link.ok and np.all(np.isfinite(ref)):
            p, v, a = ref[_P], ref[_V], ref[_A]
            speed, accel = np.linalg.norm(v), np.linalg.norm(a)
            slack = 1.0 + 1e-6  # the reference sits on its limits up to rounding
            if speed > self.v_max * slack:
                v, clamped["speed"] = v * (self.v_max / speed), clamped.get("speed", 0) + 1
            if accel > self.a_max * slack:
                a, clamped["acceleration"] = (a * (self.a_max / accel),
                                              clamped.get("acceleration", 0) + 1)
            if not self.workspace.contains(p, tolerance=1e-7):
                p, v, a = self.workspace.clamp(p), np.zeros(3), np.zeros(3)
                clamped["workspace"] = clamped.get("workspace", 0) + 1
            mode = (int(round(ref[_MODE])) if round(ref[_MODE]) in (0, 1, 2)
                    else int(StationMode.TRACK))
            command = RobotCommand(t, p, v, a, float(ref[_ROLL]), self.stiffness, mode)
        elif link.state is LinkState.STALE:
            held = old.held or dataclasses.replace(old.command, v_ref=np.zeros(3),
                                                   a_ref=np.zeros(3), hold=True)
            command = dataclasses.replace(held, time=t)
        else:  # never up, synchronising, lost, or a reference that is not finite
            last = old.command
            command = RobotCommand(t, last.p_ref, np.zeros(3), np.zeros(3), last.roll_ref,
                                   self.stiffness, int(StationMode.COMANIPULATION))
        state.get_mutable_abstract_state(self._state).set_value(_Sent(command, clamped, held))


@dataclasses.dataclass(frozen=True)
class _Frame:
    time: float
    left: ImageRgba8U
    right: ImageRgba8U
    frames: int = 0  # frames received
    rejected: tuple = ()  # ((reason, count), ...) of the messages refused, first seen first
    refused_stamp: float = -np.inf  # header time (s) of the last message refused

    def __deepcopy__(self, memo) -> _Frame:
        return self  # never written to after it is made


class ImageReceiver(LeafSystem):
    """ENDOSCOPE_IMAGES (the LcmSubscriberSystem's latest lcmt_image_array) -> left_image,
    right_image (ImageRgba8U, width x height) and image_time (the capture time). A message
    that does not decode, or has another size, is counted and the last good frame stays
    (the counts are in its state: frames(context), rejected(context)). A refused message
    that stays the latest one on the channel is refused, counted and logged once, not at
    every update."""

    def __init__(self, width: int, height: int, period: float) -> None:
        super().__init__()
        self.width, self.height = width, height
        self._message = self.DeclareAbstractInputPort("lcmt_image_array",
                                                      AbstractValue.Make(lcmt_image_array()))
        blank = ImageRgba8U(width, height)
        self._state = self.DeclareAbstractState(AbstractValue.Make(_Frame(-np.inf, blank,
                                                                          blank)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        ticket = {self.abstract_state_ticket(self._state)}
        for side in ("left", "right"):
            self.DeclareAbstractOutputPort(
                f"{side}_image", lambda: AbstractValue.Make(ImageRgba8U(width, height)),
                lambda context, output, side=side: output.set_value(getattr(
                    context.get_abstract_state(self._state).get_value(), side)),
                prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort(
            "image_time", 1, lambda context, output: output.SetAtIndex(
                0, context.get_abstract_state(self._state).get_value().time),
            prerequisites_of_calc=ticket)

    def frames(self, context) -> int:
        """The frames received."""
        return context.get_abstract_state(self._state).get_value().frames

    def rejected(self, context) -> dict:
        """The messages refused, by reason."""
        return dict(context.get_abstract_state(self._state).get_value().rejected)

    def _update(self, context, state) -> None:
        msg = self._message.Eval(context)
        old = context.get_abstract_state(self._state).get_value()
        stamp = msg.header.utime * 1e-6
        if msg.num_images == 0 or stamp <= old.time or stamp == old.refused_stamp:
            return  # nothing new (or the message refused already)
        try:
            t, left, right = decode_images(msg, rgb=True)
            if left.shape[:2] != (self.height, self.width):
                raise MessageError("layout", f"images: {left.shape[1]}x{left.shape[0]}, the "
                                             f"station expects {self.width}x{self.height}")
        except MessageError as error:
            rejected = dict(old.rejected)
            rejected[error.reason] = rejected.get(error.reason, 0) + 1
            log.warning("rejected camera frame at %.3f s: %s", context.get_time(), error)
            state.get_mutable_abstract_state(self._state).set_value(dataclasses.replace(
                old, rejected=tuple(rejected.items()),  # (in the order first seen)
                refused_stamp=stamp))
            return
        images = []
        for rgb in (left, right):
            image = ImageRgba8U(self.width, self.height)
            image.mutable_data[..., :3] = rgb
            image.mutable_data[..., 3] = 255
            images.append(image)
        state.get_mutable_abstract_state(self._state).set_value(
            _Frame(t, *images, old.frames + 1, old.rejected, old.refused_stamp))


def _stats_ms(values) -> dict:
    x = np.asarray(values, float) * 1e3
    if x.size == 0:
        return {"median_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    return {"median_ms": float(np.median(x)), "p99_ms": float(np.percentile(x, 99)),
            "max_ms": float(x.max()), "n": int(x.size)}


def link_report(loop, root_context) -> dict:
    """The robot link of a hardware closed loop (diagram.ClosedLoop): message counts, the
    link's state, commands clamped, and the latency the link adds in the loop's time (status:
    station time of use - driver time of the sample; commands: driver time of use - station
    time of sending; with the simulated driver)."""
    station = loop.station
    receiver = station.GetSubsystemByName("status_receiver")
    sender = station.GetSubsystemByName("command_sender")
    receiver_context = receiver.GetMyContextFromRoot(root_context)
    link = receiver.link(receiver_context)
    report = {"state": link.state.value, "reason": link.reason,
              "status_accepted": link.accepted, "status_rejected": link.rejected,
              "commands_clamped": sender.clamped(sender.GetMyContextFromRoot(root_context)),
              "status_latency": _stats_ms(receiver.latencies(receiver_context))}
    if station.HasSubsystemNamed("image_receiver"):
        images = station.GetSubsystemByName("image_receiver")
        images_context = images.GetMyContextFromRoot(root_context)
        report.update(frames_received=images.frames(images_context),
                      frames_rejected=images.rejected(images_context))
    if loop.driver is not None:
        commands = loop.driver.GetSubsystemByName("command_receiver")
        commands_context = commands.GetMyContextFromRoot(root_context)
        counts = commands.counts(commands_context)
        report.update(commands_accepted=counts["accepted"],
                      commands_rejected=counts["rejected"],
                      command_latency=_stats_ms(commands.latencies(commands_context)))
    return report


def _initial_status(scenario: Scenario) -> RobotStatus:
    """The scenario's start pose as a status (shown until the robot reports)."""
    model = scenario.endoscope.model()
    X = model.tip_pose(np.asarray(scenario.station.initial_q, float))
    return RobotStatus(0.0, X[:3, 3].copy(), X[:3, :3].copy(), np.zeros(3), np.zeros(3),
                       np.zeros(6), np.zeros(6), np.zeros(6), 0)


def _camera_size(scenario: Scenario) -> tuple[int, int]:
    hw = scenario.hardware
    if hw.calibration_file:
        from endo_drake.vision.preprocess import StereoCalibration
        return StereoCalibration.load(hw.calibration_file).image_size
    info = rendered_camera_info(scenario)
    return info.width(), info.height()


def _add_capture(builder: DiagramBuilder, scenario: Scenario):
    """The framegrabber (or a video of its frames) in-process: split, rows upsampled,
    rectified with the calibration file. A video with a `.times.csv` sidecar (a recorded
    session) plays at its recorded capture times, otherwise at the camera's frame rate."""
    from endo_drake.systems.camera_source import FrameSource, open_frames
    hw = scenario.hardware
    rectify = None
    if hw.calibration_file:
        from endo_drake.vision.preprocess import StereoCalibration
        rectify = StereoCalibration.load(hw.calibration_file).rectify
    from endo_drake.stations.session import read_frame_times
    reader = open_frames(hw.camera, hw.camera_layout)
    times = None if hw.camera.startswith("device:") else read_frame_times(hw.camera)
    return builder.AddNamedSystem("camera_capture", FrameSource(
        reader, scenario.camera.frame_rate_hz, rectify=rectify, times=times,
        check_period=scenario.station.time_step_s))


def MakeHardwareStation(scenario: Scenario, lcm: DrakeLcm | None = None,
                        faults=None) -> Diagram:
    """The hardware station Diagram (module docstring) on `lcm` (default: a DrakeLcm of
    scenario.hardware.lcm_url). Inputs: tip_velocity_command (3), roll_rate_command (1),
    mode_command (1). Outputs: left_image, right_image, image_time, endoscope_q, camera_pose,
    tip_pose, camera_twist, rcm_deviation, arm_state, reference, external_wrench,
    link_status. `faults` (a faults.FaultSchedule, the fault campaign's): its command
    faults change the published commands."""
    hw, st = scenario.hardware, scenario.station
    lcm = lcm or make_lcm(scenario)
    model = scenario.endoscope.model()
    X_TC = RigidTransform(model.X_TC)
    builder = DiagramBuilder()
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    period = st.time_step_s
    initial = _initial_status(scenario)
    receiver = builder.AddNamedSystem("status_receiver", StatusReceiver(
        lcm, hw.status_channel, period, X_TC, initial, st.endoscope_length_m,
        hw.status_timeout_s, hw.comanipulation_after_s))
    gate = builder.AddNamedSystem("link_gate", LinkGate())
    reference = builder.AddNamedSystem("tip_reference", tip_reference(scenario))
    stiffness = min(scenario.fixture.stiffness_n_per_mm, hw.max_stiffness_n_per_mm) * 1000.0
    sender = builder.AddNamedSystem("command_sender", CommandSender(
        hw.command_period_s, scenario.servo.tip_speed_limit_m_per_s,
        st.tip_acceleration_limit_m_s2, Workspace.from_scenario(scenario), stiffness,
        RobotCommand(0.0, initial.p_IT, np.zeros(3), np.zeros(3),
                     roll_angle(initial.R_IT), stiffness, int(StationMode.COMANIPULATION))))
    publisher = builder.AddNamedSystem("command_publisher", LcmPublisherSystem.Make(
        channel=hw.command_channel, lcm_type=lcmt_drake_signal, lcm=lcm,
        publish_period=hw.command_period_s, publish_triggers={TriggerType.kPeriodic}))

    for name in ("tip_velocity_command", "roll_rate_command", "mode_command"):
        builder.ExportInput(gate.GetInputPort(name), name)
        builder.Connect(gate.GetOutputPort(name), reference.GetInputPort(name))
    builder.Connect(receiver.GetOutputPort("link_status"), gate.GetInputPort("link_status"))
    builder.Connect(receiver.GetOutputPort("link_status"), sender.GetInputPort("link_status"))
    builder.Connect(receiver.GetOutputPort("tip_pose"), reference.GetInputPort("tip_pose"))
    builder.Connect(reference.GetOutputPort("reference"), sender.GetInputPort("reference"))
    if faults is not None and faults.of_kind("command"):  # (the fault campaign's)
        from endo_drake.systems.fault_injection import LinkFaults
        lossy = builder.AddNamedSystem("command_faults", LinkFaults(faults, "command"))
        builder.Connect(sender.GetOutputPort("command"), lossy.GetInputPort("message"))
        builder.Connect(lossy.GetOutputPort("message"), publisher.get_input_port())
    else:
        builder.Connect(sender.GetOutputPort("command"), publisher.get_input_port())

    if hw.camera == "lcm":
        width, height = _camera_size(scenario)
        subscriber = builder.AddNamedSystem("image_subscriber", LcmSubscriberSystem.Make(
            channel=hw.image_channel, lcm_type=lcmt_image_array, lcm=lcm))
        camera = builder.AddNamedSystem("image_receiver", ImageReceiver(width, height, period))
        builder.Connect(subscriber.get_output_port(), camera.GetInputPort("lcmt_image_array"))
    else:
        camera = _add_capture(builder, scenario)
    for name in ("left_image", "right_image", "image_time"):
        builder.ExportOutput(camera.GetOutputPort(name), name)
    for name in ("endoscope_q", "camera_pose", "tip_pose", "camera_twist", "rcm_deviation",
                 "arm_state", "external_wrench", "link_status"):
        builder.ExportOutput(receiver.GetOutputPort(name), name)
    builder.ExportOutput(reference.GetOutputPort("reference"), "reference")
    diagram = builder.Build()
    diagram.set_name("hardware_station")
    return diagram
