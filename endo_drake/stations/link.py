"""The robot link's messages: layouts, checks and conversions (no Drake systems here).

Three LCM channels (names from scenario.hardware), Drake's lcmtypes:

``VIRTUOSE_STATUS`` (driver -> station), ``lcmt_drake_signal``; ``timestamp`` = driver time,
us; ``coord`` names the 32 values in this order (STATUS_FIELDS, the entries of
signals.ROBOT_STATUS):

    tip_x tip_y tip_z                 tip position p_IT in the incision frame {i}, m
    tip_qw tip_qx tip_qy tip_qz       tip orientation R_IT, unit quaternion
    tip_vx tip_vy tip_vz              tip velocity in {i}, m/s
    tip_wx tip_wy tip_wz              tip angular velocity in {i}, rad/s
    wrench_tx wrench_ty wrench_tz     the human's torque on the scope at the holder, {i}, N m
    wrench_fx wrench_fy wrench_fz     the human's force on the scope at the holder, {i}, N
    q1 .. q6                          arm joint angles, rad
    v1 .. v6                          arm joint velocities, rad/s
    buttons                           bit 0: the comanipulation clutch is pressed

``VIRTUOSE_COMMAND`` (station -> driver), ``lcmt_drake_signal``; ``timestamp`` = station
time, us; 13 values (COMMAND_FIELDS, the entries of signals.ROBOT_COMMAND):

    ref_x ref_y ref_z                 reference tip position in {i}, m
    ref_vx ref_vy ref_vz              reference tip velocity in {i}, m/s (<= the speed limit)
    ref_ax ref_ay ref_az              reference tip acceleration in {i}, m/s^2 (feed-forward)
    ref_roll                          reference roll about the shaft, rad
    stiffness                         virtual-fixture stiffness of the tip spring, N/m
    mode                              0 track the reference, 1 comanipulation, 2 go home
    hold                              1: the station holds (its status is stale): keep still

The shaft's direction is not commanded: the remote centre of motion fixes it (the shaft passes
through the incision point, the origin of {i}), so position + roll is the whole pose.

``ENDOSCOPE_IMAGES`` (camera -> station), ``lcmt_image_array`` of two ``lcmt_image`` (left,
right, rectified), ``header.utime`` = capture time, us; 8-bit RGB/RGBA/BGR, raw or zlib/JPEG/PNG.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
from drake import lcmt_drake_signal, lcmt_header, lcmt_image, lcmt_image_array

from endo_drake.signals import REFERENCE, ROBOT_COMMAND, ROBOT_STATUS, WRENCH

__all__ = ["COMMAND_FIELDS", "RESYNC_AFTER", "STATUS_FIELDS", "LcmLogReader", "LcmLogWriter",
           "MessageError", "RobotCommand", "RobotStatus", "decode_command",
           "decode_images", "decode_status", "encode_command", "encode_images", "encode_status",
           "quaternion_from_rotation", "rotation_from_quaternion", "screen_messages",
           "status_follows", "utime"]

STATUS_FIELDS: tuple[str, ...] = ROBOT_STATUS.names()
COMMAND_FIELDS: tuple[str, ...] = ROBOT_COMMAND.names()

# the messages' entries (signals.ROBOT_STATUS, ROBOT_COMMAND), taken once (500 Hz paths)
_S_P, _S_QUAT, _S_V, _S_W, _S_WRENCH, _S_Q, _S_QDOT = (ROBOT_STATUS.slice(f) for f in (
    "p_IT", "quat_IT", "v_IT", "w_IT", "wrench_I", "q", "v"))
_S_BUTTONS = ROBOT_STATUS.index("buttons")
_TORQUE, _FORCE = WRENCH.slice("torque"), WRENCH.slice("force")
_C_P, _C_V, _C_A = (ROBOT_COMMAND.slice(f) for f in ("p_ref", "v_ref", "a_ref"))
_C_ROLL, _C_STIFFNESS, _C_MODE, _C_HOLD = (ROBOT_COMMAND.index(f) for f in (
    "roll_ref", "stiffness", "mode", "hold"))


class MessageError(ValueError):
    """A message that is rejected; `reason` is one of "layout", "not_finite", "out_of_range",
    "out_of_order", "undecodable"."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def utime(t: float) -> int:
    """Seconds -> LCM microseconds."""
    return int(round(t * 1e6))


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """3x3 rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation."""
    R = np.asarray(R, float)
    t = np.trace(R)
    if t > 0.0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q if q[0] >= 0.0 else -q


@dataclasses.dataclass(frozen=True)
class RobotStatus:
    """One status of the arm (see the module docstring for frames and units)."""

    time: float
    p_IT: np.ndarray
    R_IT: np.ndarray
    v_IT: np.ndarray
    w_IT: np.ndarray
    wrench_I: np.ndarray  # [torque; force]
    q: np.ndarray
    v: np.ndarray
    buttons: int = 0

    @property
    def clutch(self) -> bool:
        return bool(self.buttons & 1)

    def __deepcopy__(self, memo) -> RobotStatus:
        return self  # never mutated


@dataclasses.dataclass(frozen=True)
class RobotCommand:
    """One command to the arm (module docstring)."""

    time: float
    p_ref: np.ndarray
    v_ref: np.ndarray
    a_ref: np.ndarray
    roll_ref: float
    stiffness: float
    mode: int
    hold: bool = False

    def reference(self) -> np.ndarray:
        """The reference of stations.fixture.TipReference (signals.REFERENCE: p, v, a, roll,
        mode)."""
        return REFERENCE.pack(p_I=self.p_ref, v_I=self.v_ref, a_I=self.a_ref,
                              roll=self.roll_ref, mode=float(self.mode))

    def __deepcopy__(self, memo) -> RobotCommand:
        return self


def _signal(fields: tuple[str, ...], values: np.ndarray, t: float) -> lcmt_drake_signal:
    msg = lcmt_drake_signal()
    msg.timestamp = utime(t)
    msg.dim = len(fields)
    msg.coord = list(fields)
    msg.val = [float(x) for x in values]
    return msg


def _decoded(msg, lcm_type, what: str):
    """`msg` itself, or its bytes decoded as `lcm_type`.

    Raises:
        MessageError("undecodable"): the bytes are not such a message."""
    if not isinstance(msg, (bytes, bytearray)):
        return msg
    try:
        return lcm_type.decode(bytes(msg))
    except Exception as error:  # any decoding failure is a bad message
        raise MessageError("undecodable", f"{what}: not an {lcm_type.__name__} "
                                          f"({error})") from error


def _values(msg, fields: tuple[str, ...], what: str) -> tuple[float, np.ndarray]:
    """(timestamp s, values) of an lcmt_drake_signal (or its bytes) with this layout."""
    msg = _decoded(msg, lcmt_drake_signal, what)
    if msg.dim != len(fields) or len(msg.val) != len(fields) or len(msg.coord) != len(fields):
        raise MessageError("layout", f"{what}: {msg.dim} values ({len(msg.val)} given), "
                                     f"expected {len(fields)}")
    if tuple(msg.coord) != fields:
        wrong = next(i for i, (a, b) in enumerate(zip(msg.coord, fields, strict=True)) if a != b)
        raise MessageError("layout", f"{what}: value {wrong} is {msg.coord[wrong]!r}, "
                                     f"expected {fields[wrong]!r}")
    x = np.asarray(msg.val, float)
    if not np.all(np.isfinite(x)):
        bad = [fields[i] for i in np.flatnonzero(~np.isfinite(x))]
        raise MessageError("not_finite", f"{what}: {', '.join(bad)} not finite")
    return msg.timestamp * 1e-6, x


def encode_status(status: RobotStatus) -> lcmt_drake_signal:
    values = ROBOT_STATUS.pack(p_IT=status.p_IT, quat_IT=quaternion_from_rotation(status.R_IT),
                               v_IT=status.v_IT, w_IT=status.w_IT, wrench_I=status.wrench_I,
                               q=status.q, v=status.v, buttons=float(status.buttons))
    return _signal(STATUS_FIELDS, values, status.time)


#: what a status may say and still be the arm holding a scope through an incision: rad/s of
#: the tip and of a joint, N and N m of the hand on the scope, m of the shaft line from the
#: incision (the fixture's compliance gives millimetres)
MAX_ANGULAR_SPEED = 10.0
MAX_JOINT_SPEED = 10.0
MAX_FORCE_N = 200.0
MAX_TORQUE_NM = 20.0
MAX_RCM_DEVIATION_M = 0.01
#: a tip may move between two statuses at most max_speed * dt plus this much (m)
JUMP_SLACK_M = 0.002


def decode_status(msg, max_tip_distance: float, max_speed: float = 1.0,
                  max_joint: float = 2.0 * np.pi) -> RobotStatus:
    """The status in `msg` (an lcmt_drake_signal or its bytes), checked.

    Raises:
        MessageError: wrong layout, a NaN/inf, a non-unit quaternion, a tip farther than
            `max_tip_distance` (m) from the incision, a tip speed above `max_speed` (m/s),
            a joint beyond +-max_joint, buttons that are not a small integer, or what an arm
            holding a scope through the incision cannot report: the tip behind the incision,
            a shaft line that misses it by more than MAX_RCM_DEVIATION_M, an angular or joint
            speed above MAX_ANGULAR_SPEED / MAX_JOINT_SPEED, a hand's force or torque above
            MAX_FORCE_N / MAX_TORQUE_NM.
    """
    t, x = _values(msg, STATUS_FIELDS, "status")
    p, quat = x[_S_P], x[_S_QUAT]
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-3:
        raise MessageError("out_of_range", f"status: tip quaternion norm {norm:.4f}, not 1")
    if np.linalg.norm(p) > max_tip_distance:
        raise MessageError("out_of_range", f"status: tip {np.round(p, 4).tolist()} m is "
                                           f"farther than {max_tip_distance} m from the "
                                           f"incision")
    v_IT, w_IT, wrench, q, v = x[_S_V], x[_S_W], x[_S_WRENCH], x[_S_Q], x[_S_QDOT]
    if np.linalg.norm(v_IT) > max_speed:
        raise MessageError("out_of_range", f"status: tip speed {np.linalg.norm(v_IT):.3f} "
                                           f"m/s above {max_speed} m/s")
    if np.any(np.abs(q) > max_joint):
        raise MessageError("out_of_range", f"status: joint angles {np.round(q, 3)} "
                                           f"beyond +-{max_joint:.3f} rad")
    R = rotation_from_quaternion(quat / norm)
    shaft = R[:, 2]  # the tip frame's z: along the shaft, into the body
    insertion = float(p @ shaft)
    if insertion <= 0.0:
        raise MessageError("out_of_range", f"status: the tip is behind the incision (at "
                                           f"{insertion * 1e3:.1f} mm along the shaft)")
    miss = float(np.linalg.norm(p - insertion * shaft))
    if miss > MAX_RCM_DEVIATION_M:
        raise MessageError("out_of_range", f"status: the shaft line misses the incision by "
                                           f"{miss * 1e3:.1f} mm (> "
                                           f"{MAX_RCM_DEVIATION_M * 1e3:.0f} mm)")
    for what, values, limit, unit in (
            ("tip angular speed", w_IT, MAX_ANGULAR_SPEED, "rad/s"),
            ("hand torque", wrench[_TORQUE], MAX_TORQUE_NM, "N m"),
            ("hand force", wrench[_FORCE], MAX_FORCE_N, "N")):
        if np.linalg.norm(values) > limit:
            raise MessageError("out_of_range", f"status: {what} {np.linalg.norm(values):.3g} "
                                               f"{unit} above {limit} {unit}")
    if np.any(np.abs(v) > MAX_JOINT_SPEED):
        raise MessageError("out_of_range", f"status: joint speeds {np.round(v, 2)} "
                                           f"beyond +-{MAX_JOINT_SPEED} rad/s")
    buttons = x[_S_BUTTONS]
    if buttons != round(buttons) or not 0 <= buttons < 256:
        raise MessageError("out_of_range", f"status: buttons {buttons} is not a bit mask")
    return RobotStatus(t, p, R, v_IT, w_IT, wrench, q, v, int(buttons))


def encode_command(command: RobotCommand) -> lcmt_drake_signal:
    values = ROBOT_COMMAND.pack(p_ref=command.p_ref, v_ref=command.v_ref, a_ref=command.a_ref,
                                roll_ref=command.roll_ref, stiffness=command.stiffness,
                                mode=float(command.mode), hold=float(command.hold))
    return _signal(COMMAND_FIELDS, values, command.time)


def decode_command(msg, max_tip_distance: float, max_speed: float,
                   max_stiffness: float) -> RobotCommand:
    """The command in `msg` (lcmt_drake_signal or bytes), checked.

    Raises:
        MessageError: wrong layout, NaN/inf, an unknown mode, a reference farther than
            `max_tip_distance` (m), faster than `max_speed` (m/s, 1 % slack), or a stiffness
            outside (0, max_stiffness] N/m.
    """
    t, x = _values(msg, COMMAND_FIELDS, "command")
    p, v, mode, hold, stiffness = x[_C_P], x[_C_V], x[_C_MODE], x[_C_HOLD], x[_C_STIFFNESS]
    if mode not in (0.0, 1.0, 2.0) or hold not in (0.0, 1.0):
        raise MessageError("out_of_range", f"command: mode {mode} / hold {hold} unknown")
    if np.linalg.norm(p) > max_tip_distance:
        raise MessageError("out_of_range", f"command: reference {np.round(p, 4).tolist()} "
                                           f"m beyond {max_tip_distance} m")
    if np.linalg.norm(v) > 1.01 * max_speed:
        raise MessageError("out_of_range", f"command: reference speed "
                                           f"{np.linalg.norm(v):.4f} m/s above "
                                           f"{max_speed} m/s")
    if not 0.0 < stiffness <= max_stiffness:
        raise MessageError("out_of_range", f"command: stiffness {stiffness} N/m outside "
                                           f"(0, {max_stiffness}]")
    return RobotCommand(t, p, v, x[_C_A], float(x[_C_ROLL]), float(stiffness), int(mode),
                        bool(hold))


#: consecutive messages, each earlier than the last accepted one but later than the one
#: before it, after which the sender's clock is taken as restarted (a driver restart, or a
#: message stamped far in the future before them) and they are accepted: 20 ms of 500 Hz
#: status
RESYNC_AFTER = 10


def status_follows(previous: RobotStatus, new: RobotStatus, max_speed: float = 1.0) -> None:
    """Check that a status can follow the previous one: the tip moved at most
    `max_speed` * dt + JUMP_SLACK_M (a 10 cm jump in 2 ms is not the arm).

    Raises:
        MessageError: "out_of_range", saying how far and how fast.
    """
    dt = max(0.0, new.time - previous.time)
    jump = float(np.linalg.norm(new.p_IT - previous.p_IT))
    if jump > max_speed * dt + JUMP_SLACK_M:
        raise MessageError("out_of_range", f"status: the tip jumped {jump * 1e3:.1f} mm in "
                                           f"{dt * 1e3:.1f} ms (more than {max_speed} m/s)")


def screen_messages(raws: list[bytes], decode: Callable[[bytes], object], last_time: float,
                    last_raw: bytes, what: str, pending: tuple = (),
                    resync_after: int = RESYNC_AFTER, last: object | None = None,
                    follows: Callable[[object, object], None] | None = None
                    ) -> tuple[list[tuple[bytes, object]], list[MessageError], tuple]:
    """The messages of one channel as they arrived, checked in order: each is decoded
    (`decode` raises MessageError), a byte-for-byte repeat of the last accepted one is
    dropped silently (a publisher's start-up publish), and one whose `.time` is not after the
    last accepted one's is "out_of_order".

    A clock that went back is followed, not refused for good: out-of-order messages whose
    times increase among themselves are kept as `pending` (carried from call to call), and
    when there are `resync_after` of them the sender's clock is taken as restarted: they are
    accepted, in order, and the channel goes on from the newest (each was still counted as
    out of order when it came).

    `follows(previous, new)` (raising MessageError) checks each in-order message against the
    last accepted one (`last`: that message, None: none yet), e.g. status_follows.

    Returns the accepted (raw, message) pairs, the errors in order, and the new `pending`;
    `last_time` (-inf: none yet) and `last_raw` are the last accepted message's."""
    accepted, errors, run = [], [], list(pending)
    for raw in raws:
        try:
            message = decode(raw)
            if raw == last_raw:
                continue
            if message.time <= last_time:
                error = MessageError("out_of_order", f"{what}: time {message.time:.6f} s "
                                                     f"not after {last_time:.6f} s")
                if run and message.time <= run[-1][1].time:
                    run = []  # not one clock going on: start again from this one
                run.append((raw, message))
                if len(run) >= resync_after:  # the sender's clock restarted: follow it
                    accepted.extend(run)
                    last_time, last_raw, last = run[-1][1].time, run[-1][0], run[-1][1]
                    run = []
                raise error
            if follows is not None and last is not None:
                follows(last, message)
        except MessageError as error:
            errors.append(error)
            continue
        run = []
        accepted.append((raw, message))
        last_time, last_raw, last = message.time, raw, message
    return accepted, errors, tuple(run)


# -- images ---------------------------------------------------------------------------------

_CHANNELS = {lcmt_image.PIXEL_FORMAT_RGB: 3, lcmt_image.PIXEL_FORMAT_BGR: 3,
             lcmt_image.PIXEL_FORMAT_RGBA: 4, lcmt_image.PIXEL_FORMAT_GRAY: 1}


def encode_images(left: np.ndarray, right: np.ndarray, t: float, jpeg_quality: int = 0
                  ) -> lcmt_image_array:
    """Two RGBA or RGB uint8 images (rows x cols x 3|4) captured at t (s) -> lcmt_image_array;
    jpeg_quality > 0 compresses them (RGB)."""
    array = lcmt_image_array()
    array.header = lcmt_header()
    array.header.utime = utime(t)
    array.header.frame_name = "endoscope"
    array.images = []
    for name, image in (("left", left), ("right", right)):
        image = np.ascontiguousarray(image, dtype=np.uint8)
        msg = lcmt_image()
        msg.header = lcmt_header()
        msg.header.utime = array.header.utime
        msg.header.frame_name = name
        msg.height, msg.width = image.shape[:2]
        msg.bigendian = False
        msg.channel_type = lcmt_image.CHANNEL_TYPE_UINT8
        if jpeg_quality > 0:
            _, data = cv2.imencode(".jpg", cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            msg.pixel_format = lcmt_image.PIXEL_FORMAT_RGB
            msg.compression_method = lcmt_image.COMPRESSION_METHOD_JPEG
            msg.row_stride = 3 * msg.width
            data = data.tobytes()
        else:
            channels = image.shape[2] if image.ndim == 3 else 1
            msg.pixel_format = {4: lcmt_image.PIXEL_FORMAT_RGBA, 3: lcmt_image.PIXEL_FORMAT_RGB,
                                1: lcmt_image.PIXEL_FORMAT_GRAY}[channels]
            msg.compression_method = lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED
            msg.row_stride = channels * msg.width
            data = image.tobytes()
        msg.size = len(data)
        msg.data = data
        array.images.append(msg)
    array.num_images = len(array.images)
    return array


def _decode_image(msg: lcmt_image, where: str, rgb: bool = False) -> np.ndarray:
    if msg.channel_type != lcmt_image.CHANNEL_TYPE_UINT8 or msg.pixel_format not in _CHANNELS:
        raise MessageError("layout", f"{where}: pixel format {msg.pixel_format} / channel type "
                                     f"{msg.channel_type} is not 8-bit RGB, RGBA, BGR or gray")
    method = msg.compression_method
    data = bytes(msg.data[:msg.size])
    if method in (lcmt_image.COMPRESSION_METHOD_JPEG, lcmt_image.COMPRESSION_METHOD_PNG):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != (msg.height, msg.width):
            raise MessageError("undecodable", f"{where}: compressed image does not decode to "
                                              f"{msg.width}x{msg.height}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if rgb else bgr
    if method == lcmt_image.COMPRESSION_METHOD_ZLIB:
        try:
            data = zlib.decompress(data)
        except zlib.error as error:
            raise MessageError("undecodable", f"{where}: zlib: {error}") from error
    elif method != lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED:
        raise MessageError("layout", f"{where}: compression method {method} not supported")
    channels = _CHANNELS[msg.pixel_format]
    if msg.row_stride < channels * msg.width or len(data) < msg.row_stride * msg.height:
        raise MessageError("layout", f"{where}: {len(data)} bytes, row stride {msg.row_stride}"
                                     f" for {msg.width}x{msg.height}x{channels}")
    rows = np.frombuffer(data, np.uint8)[:msg.row_stride * msg.height].reshape(
        msg.height, msg.row_stride)
    image = rows[:, :channels * msg.width].reshape(msg.height, msg.width, channels)
    if channels == 1:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB if rgb else cv2.COLOR_GRAY2BGR)
    stored_rgb = msg.pixel_format != lcmt_image.PIXEL_FORMAT_BGR
    if stored_rgb == rgb:
        return image[..., :3]  # a view into the message's bytes: copy before writing
    return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR)  # (the same swap either way)


def decode_images(msg, rgb: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """(capture time s, left, right) of an lcmt_image_array (or its bytes): BGR images (the
    controller's order), RGB with `rgb`.

    Raises:
        MessageError: not two images of one size, or an image that does not decode.
    """
    msg = _decoded(msg, lcmt_image_array, "images")
    if msg.num_images != 2 or len(msg.images) != 2:
        raise MessageError("layout", f"images: {msg.num_images} images, expected 2 (left, "
                                     f"right)")
    left, right = (_decode_image(m, f"images[{i}]", rgb) for i, m in enumerate(msg.images))
    if left.shape != right.shape:
        raise MessageError("layout", f"images: left {left.shape[1]}x{left.shape[0]} and "
                                     f"right {right.shape[1]}x{right.shape[0]} differ")
    return msg.header.utime * 1e-6, left, right


# -- LCM log files (the format of lcm-logger / lcm-logplayer) ---------------------------------

_SYNC = 0xEDA1DA01
_HEADER = struct.Struct(">IqqII")


class LcmLogWriter:
    """Writes LCM events (channel, bytes, time) to a log file that lcm-logplayer reads."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self.events = 0

    def write(self, channel: str, data: bytes, t: float) -> None:
        name = channel.encode()
        self._file.write(_HEADER.pack(_SYNC, self.events, utime(t), len(name), len(data)))
        self._file.write(name)
        self._file.write(data)
        self.events += 1

    def flush(self) -> None:
        """Hand what was written to the operating system (it survives the process)."""
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class LcmLogReader:
    """Iterates (time s, channel, bytes) over an LCM log file. A last event cut short (the
    writer was killed while writing it) ends the events; `truncated_at` is then its byte
    offset (None: the file ended cleanly).

    Raises:
        ValueError: the file is not an LCM log (names the offset of the first bad event).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such LCM log")
        self.truncated_at: int | None = None

    def __iter__(self) -> Iterator[tuple[float, str, bytes]]:
        with self.path.open("rb") as f:
            while True:
                offset = f.tell()
                head = f.read(_HEADER.size)
                if not head:
                    return
                if len(head) < _HEADER.size:
                    self.truncated_at = offset  # the file ends inside this event
                    return
                sync, _, t, n_channel, n_data = _HEADER.unpack(head)
                if sync != _SYNC:
                    raise ValueError(f"{self.path}: no LCM sync word at byte {offset}")
                channel, data = f.read(n_channel), f.read(n_data)
                if len(channel) < n_channel or len(data) < n_data:
                    self.truncated_at = offset
                    return
                yield t * 1e-6, channel.decode(), data
