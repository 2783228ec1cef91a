"""Faults injected into a closed-loop run (`endo-drake campaign`, issue 29): what goes wrong,
when, and what it does to an image, a measurement or the hand on the scope.

A `FaultSchedule` is a list of `Fault` episodes (a named fault from `FAULTS`, its start and
duration in s of simulated time, a seed for its random parts). `random_schedule` draws one
for a run. The image faults change the endoscope's frames before the controller sees them
(`systems.fault_injection.ImageFaults`), the measurement faults drop tip measurements before
the EKF (`MeasurementFaults`), the hand faults push on the scope (`HandOnScope`), the link
faults change the robot's status and the station's commands on LCM (`LinkFaults`, in a
hardware loop with the simulated driver); a fast move out of view is the simulated
surgeon's own (surgeon.fast_move_probability), found in the run afterwards. Images are
RGB(A) uint8 (H, W, 3 or 4) as the cameras give them. Pure numpy/OpenCV; no Drake.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

__all__ = ["FAULTS", "HAND_FAULTS", "HAND_MAX_FORCE_N", "IMAGE_FAULTS", "LINK_FAULTS",
           "MEASUREMENT_FAULTS", "Fault", "FaultSchedule", "FaultSpec", "apply_image_fault",
           "frame_dropped", "hand_force", "hand_target", "link_message", "names_for",
           "random_schedule"]


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """A kind of fault: where it acts ("image", "measurement", "hand" or "surgeon"), the
    range of its duration (s), and the time (s) after its end within which the loop must
    be back to holding or tracking with a fresh estimate (the documented recovery time)."""

    kind: str
    duration_s: tuple[float, float]
    recovery_s: float
    vision_only: bool = False
    arm_only: bool = False
    hardware_only: bool = False


#: the fault library. Recovery times: the EKF restarts on the first measurement after the
#: fault, which reaches it 0.34 s after its capture, and the supervisor acts on a track after
#: 3 measurements (0.33 s at 9 Hz): 1.5 s leaves a few frames for the localizer to find the
#: tool again. A hand on the scope: AIT resumes 1 s after the force falls below 1 N.
FAULTS: dict[str, FaultSpec] = {
    "camera_drop_burst": FaultSpec("image", (0.3, 2.0), 1.5, vision_only=True),
    "camera_drop_rate": FaultSpec("image", (2.0, 5.0), 1.5, vision_only=True),
    "frozen_frames": FaultSpec("image", (0.5, 2.0), 1.5, vision_only=True),
    "black_frames": FaultSpec("image", (0.3, 1.5), 1.5, vision_only=True),
    "saturated_frames": FaultSpec("image", (0.3, 1.5), 1.5, vision_only=True),
    "smoke": FaultSpec("image", (1.0, 4.0), 1.5, vision_only=True),
    "blood_occlusion": FaultSpec("image", (1.0, 3.0), 1.5, vision_only=True),
    "lens_smear": FaultSpec("image", (1.0, 4.0), 1.5, vision_only=True),
    "measurement_loss_burst": FaultSpec("measurement", (0.3, 3.0), 1.5),
    "measurement_loss_rate": FaultSpec("measurement", (2.0, 5.0), 1.5),
    # each frame's measurement reaches the EKF 1 to JITTER_MAX_FRAMES frame periods later
    # than the delay after its capture (a framegrabber or pipeline running late): the
    # frames overtaken are lost
    "image_delay_jitter": FaultSpec("measurement", (1.0, 4.0), 1.5),
    "scope_grabbed": FaultSpec("hand", (1.0, 3.0), 2.5, arm_only=True),
    "force_bump": FaultSpec("hand", (0.05, 0.15), 2.5, arm_only=True),
    "fast_move_out_of_view": FaultSpec("surgeon", (0.0, 0.0), 1.5),
    # the robot link (a hardware loop with the simulated driver): the station holds on a
    # status older than 50 ms and falls back to comanipulation after 0.5 s
    "status_loss_burst": FaultSpec("status", (0.05, 2.0), 1.5, hardware_only=True),
    "malformed_status": FaultSpec("status", (0.02, 0.3), 1.5, hardware_only=True),
    "out_of_order_status": FaultSpec("status", (0.004, 0.02), 1.5, hardware_only=True),
    "driver_restart": FaultSpec("status", (0.1, 0.5), 1.5, hardware_only=True),
    "command_loss_burst": FaultSpec("command", (0.05, 1.5), 1.5, hardware_only=True),
}
IMAGE_FAULTS = tuple(k for k, v in FAULTS.items() if v.kind == "image")
LINK_FAULTS = tuple(k for k, v in FAULTS.items() if v.kind in ("status", "command"))
MEASUREMENT_FAULTS = tuple(k for k, v in FAULTS.items() if v.kind == "measurement")
HAND_FAULTS = tuple(k for k, v in FAULTS.items() if v.kind == "hand")


@dataclasses.dataclass(frozen=True)
class Fault:
    """One fault episode: `name` (a key of FAULTS) from start_s for duration_s (s), with its
    own seed for its random parts (the drop pattern, where the blood is, the push's
    direction)."""

    name: str
    start_s: float
    duration_s: float
    seed: int = 0

    def __post_init__(self) -> None:
        if self.name not in FAULTS:
            raise ValueError(f"unknown fault {self.name!r}; the faults: {', '.join(FAULTS)}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0
                and math.isfinite(self.duration_s) and self.duration_s >= 0.0):
            raise ValueError(f"fault {self.name}: start_s and duration_s must be finite and "
                             f">= 0, got {self.start_s}, {self.duration_s}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class FaultSchedule:
    """The fault episodes of one run."""

    faults: tuple[Fault, ...] = ()

    def active(self, t: float, kind: str) -> Fault | None:
        """The episode of that kind active at t (the first one), or None."""
        for f in self.faults:
            if FAULTS[f.name].kind == kind and f.active(t):
                return f
        return None

    def of_kind(self, kind: str) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if FAULTS[f.name].kind == kind)


def random_schedule(rng: np.random.Generator, names: Sequence[str], duration_s: float,
                    count: int | None = None, warmup_s: float = 2.0, gap_s: float = 3.0
                    ) -> FaultSchedule:
    """Episodes of the named faults at random times after warmup_s, one after the other with
    at least gap_s between the end of one and the start of the next (each one's recovery is
    seen on its own), as many as fit (`count`: at most that many); the names are drawn
    uniformly. A surgeon fault is no episode (the run's surgeon makes fast moves)."""
    for n in names:
        if n not in FAULTS:
            raise ValueError(f"unknown fault {n!r}; the faults: {', '.join(FAULTS)}")
    names = [n for n in names if FAULTS[n].kind != "surgeon"]
    out, t = [], warmup_s + float(rng.uniform(0.0, gap_s))
    while names and (count is None or len(out) < count):
        name = names[int(rng.integers(len(names)))]
        lo, hi = FAULTS[name].duration_s
        d = float(rng.uniform(lo, hi))
        if t + d + FAULTS[name].recovery_s > duration_s:
            break
        out.append(Fault(name, round(t, 3), round(d, 3), int(rng.integers(2**31))))
        t += d + gap_s + float(rng.uniform(0.0, gap_s))
    return FaultSchedule(tuple(out))


def _unit(seed: int, *keys: float) -> float:
    """A reproducible number in [0, 1) from a seed and a few values (e.g. a frame time)."""
    data = np.array([seed, *keys], float).tobytes()
    return zlib.crc32(data) / 2**32


#: share of the frames dropped by camera_drop_rate and of the measurements by
#: measurement_loss_rate
DROP_RATE = 0.5


#: image_delay_jitter delays each frame's measurement by 1 to this many frame periods
JITTER_MAX_FRAMES = 2


def frame_lag(fault: Fault | None, frame_time: float) -> int:
    """How many frame periods late the measurement due at frame_time (its frame's capture)
    reaches the EKF: 1 to JITTER_MAX_FRAMES under image_delay_jitter (reproducibly drawn per
    frame), else 0."""
    if fault is None or fault.name != "image_delay_jitter":
        return 0
    return 1 + int(_unit(fault.seed, round(frame_time, 6)) * JITTER_MAX_FRAMES)


def frame_dropped(fault: Fault | None, frame_time: float) -> bool:
    """Whether the frame (or measurement) captured at frame_time is lost to `fault`."""
    if fault is None:
        return False
    if fault.name in ("camera_drop_burst", "measurement_loss_burst"):
        return True
    if fault.name in ("camera_drop_rate", "measurement_loss_rate"):
        return _unit(fault.seed, round(frame_time, 6)) < DROP_RATE
    return False


def apply_image_fault(fault: Fault, image: np.ndarray) -> np.ndarray:
    """The image (RGB or RGBA uint8, H x W x 3|4) as `fault` makes it: black, saturated,
    smoke (a grey haze over 50-80 % of the contrast), blood (a dark red blot over a tenth to
    a quarter of the image near its centre), a lens smear (a blurred, brighter patch); the
    others (drops, frozen frames) leave the pixels to the caller. Alpha stays."""
    img = np.array(image, dtype=np.uint8, copy=True)
    rgb = img[..., :3]
    h, w = rgb.shape[:2]
    rng = np.random.default_rng(fault.seed)
    if fault.name == "black_frames":
        rgb[...] = 0
    elif fault.name == "saturated_frames":
        rgb[...] = 255
    elif fault.name == "smoke":
        a = rng.uniform(0.5, 0.8)
        rgb[...] = np.clip((1 - a) * rgb + a * 200.0, 0, 255).astype(np.uint8)
    elif fault.name in ("blood_occlusion", "lens_smear"):
        r = rng.uniform(0.1, 0.25) * w
        cx = w / 2 + rng.uniform(-0.2, 0.2) * w
        cy = h / 2 + rng.uniform(-0.2, 0.2) * h
        disc = np.zeros((h, w), np.uint8)
        cv2.circle(disc, (int(cx), int(cy)), int(r), 1, -1)
        inside = disc.astype(bool)
        if fault.name == "blood_occlusion":
            rgb[inside] = (110, 8, 12)
        else:
            k = int(2 * round(0.1 * r) + 1)
            smeared = cv2.GaussianBlur(np.ascontiguousarray(rgb), (k, k), 0)
            smeared = np.clip(smeared.astype(np.float32) * 1.15 + 20, 0, 255).astype(np.uint8)
            rgb[inside] = smeared[inside]
    return img


#: the hand that grabs the scope: a spring of this stiffness (N/m) pulls the tip towards the
#: view the human wants, capped at HAND_MAX_FORCE_N
HAND_STIFFNESS_N_M = 2000.0
HAND_MAX_FORCE_N = 6.0


def hand_target(fault: Fault, p_tip: np.ndarray) -> np.ndarray:
    """Where the hand of `fault` (scope_grabbed) takes the scope's tip, from where it was
    when the hand took it (p_tip in the incision frame {i}, m): the scope pivoted about the
    incision by 4-10 degrees about a random axis across it, at the same insertion."""
    rng = np.random.default_rng(fault.seed)
    p = np.asarray(p_tip, float)
    shaft = p / max(float(np.linalg.norm(p)), 1e-9)
    axis = np.cross(shaft, [np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0])
    axis /= max(float(np.linalg.norm(axis)), 1e-9)
    angle = np.deg2rad(rng.uniform(4.0, 10.0))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K  # Rodrigues
    return R @ p


def hand_force(fault: Fault | None, t: float, p_tip: np.ndarray, shaft: np.ndarray,
               target: np.ndarray | None = None) -> np.ndarray:
    """The force (N, in {i}) of a hand on the scope's tip at t: scope_grabbed a spring
    towards `target` (hand_target) in all three directions, capped at HAND_MAX_FORCE_N (the
    hand holds the insertion while it moves the view: the simulated scope has no trocar
    friction, and a push across the shaft alone lets it slide out), force_bump 3-6 N across
    the shaft (unit `shaft`, {i}) in a random direction for its fraction of a second; zeros
    otherwise."""
    if fault is None or not fault.active(t):
        return np.zeros(3)
    if fault.name == "scope_grabbed":
        if target is None:
            return np.zeros(3)
        f = HAND_STIFFNESS_N_M * (np.asarray(target, float) - np.asarray(p_tip, float))
        n = float(np.linalg.norm(f))
        return f * (HAND_MAX_FORCE_N / n) if n > HAND_MAX_FORCE_N else f
    z = np.asarray(shaft, float) / max(float(np.linalg.norm(shaft)), 1e-9)
    rng = np.random.default_rng(fault.seed)
    a = rng.uniform(0.0, 2.0 * np.pi)
    f = rng.uniform(3.0, 6.0) * np.array([np.cos(a), np.sin(a), 0.0])
    return f - (f @ z) * z


def names_for(plant: str, oracle: str | None, names: Iterable[str] | None = None,
              hardware: bool = False) -> list[str]:
    """The faults a run on that plant and loop can take (vision-only faults need the
    cameras, hand faults the arm, link faults the hardware loop), of `names` (None: all)."""
    out = []
    for n in (FAULTS if names is None else names):
        if n not in FAULTS:
            raise ValueError(f"unknown fault {n!r}; the faults: {', '.join(FAULTS)}")
        spec = FAULTS[n]
        if (spec.vision_only and oracle is not None) or (spec.arm_only and plant != "arm") \
                or (spec.hardware_only and not hardware):
            continue
        out.append(n)
    return out


#: a status stamped this far in the future (out_of_order_status), us
FUTURE_US = 5_000_000


def link_message(schedule: FaultSchedule, kind: str, t: float, timestamp_us: int,
                 values: np.ndarray) -> tuple[int, np.ndarray]:
    """A link message (its time stamp, us, and values) as the schedule's faults of `kind`
    ("status": the driver's, "command": the station's) make it at t (s): during a loss or a
    restart's silence it keeps the stamp of the fault's start (not newer: the receiver
    drops it), malformed the first value NaN, out of order stamped FUTURE_US ahead; after a
    driver restart the driver's clock starts again from 0."""
    values = np.array(values, float, copy=True)
    restarts = [f for f in schedule.faults if f.name == "driver_restart" and f.start_s <= t
                and kind == "status"]
    if restarts:
        last = restarts[-1]
        if t >= last.end_s:
            timestamp_us = int(round((t - last.end_s) * 1e6)) + 1
    fault = schedule.active(t, kind)
    if fault is None:
        return timestamp_us, values
    if fault.name in ("status_loss_burst", "command_loss_burst", "driver_restart"):
        before = [f for f in restarts if f.end_s <= fault.start_s]
        start = fault.start_s - (before[-1].end_s if before else 0.0)
        return int(round(start * 1e6)), values
    if fault.name == "malformed_status":
        values[0] = np.nan
    elif fault.name == "out_of_order_status":
        timestamp_us += FUTURE_US
    return timestamp_us, values
