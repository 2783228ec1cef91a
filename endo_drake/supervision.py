"""Zone hysteresis, AIT instructions, operating modes and the horizon controller (the paper,
"Centering instrument tips in FoV", "Comanipulation fallback", "Configuration of the autonomous
endoscope for the study").

Points are in the camera frame {c} (m); times are seconds on the caller's clock (pass a fake one
in tests). Pure Python + numpy; no Drake.

Modes (`Mode`) and what moves them:

    HOLDING  <-> TRACKING        hysteresis: the point enters zone C -> track; reaches A -> hold
    HOLDING/TRACKING -> STALE    no measurement of the tracked point for > max_gap (1 s): hold
    STALE -> HOLDING/TRACKING    a fresh measurement again
    any AIT mode -> STOPPED      "stop tracking"; a track instruction resumes
    AIT/STALE -> COMANIPULATION  tracked point lost > lost_timeout (10 s), or the human grabs the
                                 scope (external force above grab_force)
    COMANIPULATION -> HOLDING    after a grab, once the force stayed below release_force for
                                 release_time; after a loss only through a reset (homing)
    any -> HOMING                "go home" or the manual reset; HOMING -> HOLDING when home
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import logging
import re
from collections.abc import Sequence

import numpy as np

from endo_drake.kinematics import cross3

log = logging.getLogger(__name__)

ArrayLike = Sequence[float] | np.ndarray

__all__ = [
    "ChangeDominance",
    "GoHome",
    "HorizonController",
    "Hysteresis",
    "Instruction",
    "InstructionError",
    "Mode",
    "ModeTransition",
    "SetDominance",
    "SetHorizon",
    "SetZoom",
    "StationMode",
    "StopTracking",
    "Supervisor",
    "SupervisorConfig",
    "SupervisorConfigError",
    "SupervisorOutput",
    "Target",
    "TipObservation",
    "TrackBetween",
    "TrackTool",
    "Zone",
    "ZoomStep",
    "accepted_phrases",
    "depth_zone",
    "horizon_angle",
    "horizon_roll_rate",
    "image_radius_fraction",
    "image_radius_fraction_std",
    "image_zone",
    "parse_instruction",
    "tracked_point",
    "tracked_weights",
    "zone_seen",
]


# ---------------------------------------------------------------------------------------------
# Zones and hysteresis

class Zone(enum.Enum):
    """A: target, B: transition (tolerated), C: violation (triggers re-positioning)."""

    A = "A"
    B = "B"
    C = "C"


def image_radius_fraction(s: ArrayLike, image_radius: float) -> float:
    """Distance of s's projection from the image centre over the image radius (both in
    normalized image units; image_radius = tan(FoV / 2)). A point not in front is at inf."""
    x, y, z = np.asarray(s, dtype=float)
    if not z > 0.0:
        return float("inf")
    return float(np.hypot(x / z, y / z) / image_radius)


def image_zone(radius_fraction: float, target_fraction: float = 0.4,
               transition_fraction: float = 0.2) -> Zone:
    """A within target_fraction of the radius, B within the next transition_fraction, else C."""
    if radius_fraction <= target_fraction:
        return Zone.A
    if radius_fraction <= target_fraction + transition_fraction:
        return Zone.B
    return Zone.C


def depth_zone(depth_error: float, target: float = 0.03, violation: float = 0.05) -> Zone:
    """A for |z - z*| <= target (m), C beyond violation (m), B in between."""
    e = abs(depth_error)
    if e <= target:
        return Zone.A
    return Zone.B if e <= violation else Zone.C


def image_radius_fraction_std(s: ArrayLike, covariance: np.ndarray, image_radius: float
                              ) -> float:
    """The standard deviation of image_radius_fraction(s) for a covariance of s (3x3, m^2),
    to first order (at the image centre: along the most uncertain image direction)."""
    x, y, z = np.asarray(s, dtype=float)
    covariance = np.asarray(covariance, float)
    if not (z > 0.0 and np.all(np.isfinite(covariance))):
        return float("inf")
    J = np.array([[1.0 / z, 0.0, -x / z**2], [0.0, 1.0 / z, -y / z**2]])  # d(x/z, y/z)/ds
    C = J @ covariance @ J.T
    q = np.array([x / z, y / z])
    r = float(np.hypot(*q))
    var = float(q @ C @ q) / r**2 if r > 1e-9 else float(np.linalg.eigvalsh(C)[-1])
    return float(np.sqrt(max(var, 0.0)) / image_radius)


def zone_seen(zone: Zone | None, excess_sigma: float, sigma: float, confirmed: bool = True
              ) -> Zone | None:
    """The zone the hysteresis acts on: C only when the point lies beyond C's border by at
    least `sigma` of its standard deviations (`excess_sigma`: its distance past the border in
    standard deviations) and its track is confirmed; an uncertain C counts as B (it neither
    starts nor ends a correction)."""
    if zone is Zone.C and not (confirmed and excess_sigma >= sigma):
        return Zone.B
    return zone


class Hysteresis:
    """Position hysteresis of one axis group: active from entering C until reaching A.

    Entering C means a sample in C whose previous sample was in A or B (a jump A -> C between
    samples counts as crossing B -> C). A first sample in C (no previous one) does not start
    tracking, unless request() was called: after an explicit instruction, a point outside A
    starts tracking at the next sample. step(None) (no measurement) keeps the state.
    """

    def __init__(self) -> None:
        self.active = False
        self.previous: Zone | None = None
        self.requested = False

    def reset(self) -> None:
        """Inactive, no memory of the previous zone."""
        self.active, self.previous, self.requested = False, None, False

    def request(self) -> None:
        """Start at the next sample if the point is not in A (an instruction asked for it)."""
        self.requested = True

    def step(self, zone: Zone | None) -> bool:
        """Feed one sample; returns whether the group is active."""
        if zone is None:
            return self.active
        if self.requested:
            self.active = zone is not Zone.A
            self.requested = False
        elif zone is Zone.A:
            self.active = False
        elif zone is Zone.C and self.previous in (Zone.A, Zone.B):
            self.active = True
        self.previous = zone
        return self.active


# ---------------------------------------------------------------------------------------------
# Instructions

class Target(enum.Enum):
    """Which point AIT tracks."""

    LEFT = "left"
    RIGHT = "right"
    BETWEEN = "between"


class InstructionError(ValueError):
    """An instruction that cannot be applied or a phrase that is not understood."""


@dataclasses.dataclass(frozen=True)
class TrackTool:
    """Track the tip of the left or right instrument."""

    target: Target

    def __post_init__(self) -> None:
        if self.target not in (Target.LEFT, Target.RIGHT):
            raise InstructionError(
                f"TrackTool takes Target.LEFT or Target.RIGHT, got {self.target}")


@dataclasses.dataclass(frozen=True)
class TrackBetween:
    """Track s = (1 - w_d) s_l + w_d s_r; dominance None keeps the current w_d."""

    dominance: float | None = None


@dataclasses.dataclass(frozen=True)
class SetDominance:
    """Set w_d in [0, 1], the weight of the right instrument."""

    dominance: float


@dataclasses.dataclass(frozen=True)
class ChangeDominance:
    """Shift w_d by delta (positive: towards the right instrument), clipped to [0, 1]."""

    delta: float


@dataclasses.dataclass(frozen=True)
class SetZoom:
    """Set the desired camera-to-tip depth z*, m."""

    depth_m: float


@dataclasses.dataclass(frozen=True)
class ZoomStep:
    """Change z* by steps of the configured zoom step: -1 zooms in (closer), +1 out."""

    steps: int


@dataclasses.dataclass(frozen=True)
class StopTracking:
    """Disable AIT: the view is held until a track instruction."""


@dataclasses.dataclass(frozen=True)
class GoHome:
    """Move the endoscope to its safe home pose."""


@dataclasses.dataclass(frozen=True)
class SetHorizon:
    """Enable or disable the horizon (roll) controller."""

    enabled: bool


Instruction = (TrackTool | TrackBetween | SetDominance | ChangeDominance | SetZoom | ZoomStep
               | StopTracking | GoHome | SetHorizon)

_NUM = r"(\d+(?:\.\d+)?)"
_TOOL = r"(?:the |my )?(?:{side})(?: (?:tool|instrument|hand|one|grasper))?"
_PHRASES: list[tuple[str, str, object]] = [
    # (example, regex, builder(match) -> Instruction)
    ("track the right tool", r"(?:track|follow|focus on) " + _TOOL.format(side="right"),
     lambda m: TrackTool(Target.RIGHT)),
    ("focus on my left instrument", r"(?:track|follow|focus on) " + _TOOL.format(side="left"),
     lambda m: TrackTool(Target.LEFT)),
    ("focus between the instruments",
     r"(?:track|follow|focus)(?: on)? (?:between|both)(?: the)?(?: (?:tools|instruments))?",
     lambda m: TrackBetween()),
    ("dominance 70 % right", r"(?:set )?dominance(?: factor)?(?: to)? " + _NUM
     + r" ?% ?(?:to )?(?:the )?(right|left)",
     lambda m: SetDominance(_dominance(float(m.group(1)), m.group(2)))),
    ("change dominance 10 % to the left",
     r"(?:change|shift) (?:the )?dominance(?: factor)?(?: by)? " + _NUM
     + r" ?% ?(?:to )?(?:the )?(right|left)",
     lambda m: ChangeDominance((1 if m.group(2) == "right" else -1) * float(m.group(1)) / 100)),
    ("zoom in", r"zoom in", lambda m: ZoomStep(-1)),
    ("zoom out", r"zoom out", lambda m: ZoomStep(+1)),
    ("zoom to 6 cm", r"zoom(?: to)? " + _NUM + r" ?(cm|mm)",
     lambda m: SetZoom(float(m.group(1)) * (0.01 if m.group(2) == "cm" else 0.001))),
    ("stop tracking", r"stop(?: tracking)?|hold(?: still)?", lambda m: StopTracking()),
    ("go home", r"(?:go )?home", lambda m: GoHome()),
    ("horizon on", r"(?:horizon on|level(?: the)? horizon|keep(?: the)? horizon level)",
     lambda m: SetHorizon(True)),
    ("horizon off", r"(?:horizon off|free(?: the)? horizon)", lambda m: SetHorizon(False)),
]


def _dominance(percent: float, side: str) -> float:
    if not 0.0 <= percent <= 100.0:
        raise InstructionError(f"dominance must be between 0 and 100 %, got {percent:g} %")
    w = percent / 100.0 if side == "right" else 1.0 - percent / 100.0
    return round(w, 9)


def accepted_phrases() -> list[str]:
    """One example of each phrase the parser accepts."""
    return [example for example, _, _ in _PHRASES]


def parse_instruction(text: str) -> Instruction:
    """A spoken or typed phrase -> an Instruction (case and punctuation do not matter).

    Raises:
        InstructionError: the phrase is not understood; the message lists the accepted ones.
    """
    norm = re.sub(r"[^a-z0-9.% ]+", " ", str(text).lower())
    norm = re.sub(r"\s+", " ", norm).strip().rstrip(".")
    norm = re.sub(r"^(?:please )|(?: please)$", "", norm).strip()
    for _, pattern, build in _PHRASES:
        m = re.fullmatch(pattern, norm)
        if m:
            return build(m)
    raise InstructionError(f"instruction not understood: {text!r}; accepted phrases, e.g.: "
                           + "; ".join(f'"{p}"' for p in accepted_phrases()))


def tracked_weights(target: Target, known: set[str] | dict, dominance: float
                    ) -> dict[str, float]:
    """The sides ("left", "right") that make the tracked point, with their weights, given the
    sides whose tips are `known` (see tracked_point)."""
    if target is not Target.BETWEEN:
        return {target.value: 1.0} if target.value in known else {}
    if "left" in known and "right" in known:
        return {"left": 1.0 - dominance, "right": dominance}
    return {side: 1.0 for side in ("left", "right") if side in known}


def tracked_point(target: Target, s_left: np.ndarray | None, s_right: np.ndarray | None,
                  dominance: float) -> tuple[np.ndarray | None, str]:
    """The point AIT tracks and where it came from.

    BETWEEN gives (1 - w_d) s_l + w_d s_r when both tips are known and falls back to the
    visible one when the other is missing (the paper's users found the virtual point confusing
    when a tool leaves the view); LEFT/RIGHT give that tip or None (never the other tool).
    """
    points = {side: p for side, p in (("left", s_left), ("right", s_right)) if p is not None}
    weights = tracked_weights(target, points, dominance)
    if target is not Target.BETWEEN:
        name = target.value
        return (points[name], name) if weights else (None, f"{name} missing")
    if len(weights) == 2:
        return weights["left"] * s_left + weights["right"] * s_right, "between"
    if weights:
        (side,) = weights
        other = "left" if side == "right" else "right"
        return points[side], f"{side} ({other} missing)"
    return None, "both missing"


def _excess(distance: float, std: float) -> float:
    """A distance past a zone's border in standard deviations (inf for a certain point)."""
    if not np.isfinite(std):
        return -np.inf
    return distance / std if std > 0.0 else (np.inf if distance >= 0.0 else -np.inf)


# ---------------------------------------------------------------------------------------------
# Horizon

def horizon_angle(R_IC: np.ndarray, up_I: ArrayLike) -> float:
    """Roll of the image against the world's up (rad, 0 = level): atan2(x_c . up, -y_c . up).

    Level means the camera's x axis is horizontal and its y axis (image down) points down.
    nan when the camera looks along up (no horizon).
    """
    up = np.asarray(up_I, dtype=float)
    a, b = R_IC[:, 0] @ up, -(R_IC[:, 1] @ up)
    if np.hypot(a, b) < 1e-6 * np.linalg.norm(up):
        return float("nan")
    return float(np.arctan2(a, b))


def horizon_roll_rate(X_IT: np.ndarray, X_IC: np.ndarray, up_I: ArrayLike, gain: float,
                      max_rate: float) -> float:
    """Roll rate about the shaft (rad/s, z of {t}) that levels the horizon with time constant
    1/gain, limited to max_rate; 0 where the horizon is undefined."""
    up = np.asarray(up_I, dtype=float)
    R = X_IC[:3, :3]
    phi = horizon_angle(R, up)
    if not np.isfinite(phi):
        return 0.0
    axis = X_IT[:3, 2]
    a, b = R[:, 0] @ up, -(R[:, 1] @ up)
    da, db = cross3(axis, R[:, 0]) @ up, -(cross3(axis, R[:, 1]) @ up)
    dphi = (b * da - a * db) / (a * a + b * b)  # d(phi)/d(roll about the shaft)
    dphi = np.sign(dphi) * max(abs(dphi), 0.2) if dphi != 0.0 else 1.0
    return float(np.clip(-gain * phi / dphi, -max_rate, max_rate))


@dataclasses.dataclass(frozen=True)
class HorizonController:
    """Keeps the image horizon level by rolling the scope about its shaft (the paper's choice).

    Attributes:
        up_I: the world's up direction in {i} (for the paper's roll-free chain: -y of {i}).
        gain: 1/s; max_rate: rad/s.
    """

    up_I: tuple[float, float, float] = (0.0, -1.0, 0.0)
    gain: float = 2.0
    max_rate: float = 0.5

    def roll_rate(self, X_IT: np.ndarray, X_IC: np.ndarray, enabled: bool = True) -> float:
        """Roll rate about the shaft, rad/s; 0 when disabled or the horizon is undefined."""
        if not enabled:
            return 0.0
        return horizon_roll_rate(X_IT, X_IC, self.up_I, self.gain, self.max_rate)


# ---------------------------------------------------------------------------------------------
# The supervisor

class StationMode(enum.IntEnum):
    """The station's mode_command, what the holder does (one definition for the supervisor,
    the simulated station, the hardware link and the driver)."""

    TRACK = 0  # follow the reference (tracking and holding)
    COMANIPULATION = 1  # the arm yields to the hand: gravity compensation, damping, the RCM
    HOME = 2  # move to the home pose


class Mode(enum.Enum):
    """Operating modes; station_mode is the station's mode_command (StationMode)."""

    HOLDING = "holding"
    TRACKING = "tracking"
    STALE = "stale"
    STOPPED = "stopped"
    COMANIPULATION = "comanipulation"
    HOMING = "homing"

    @property
    def station_mode(self) -> StationMode:
        """What the station does in this mode: TRACK (also holding), COMANIPULATION, HOME."""
        return {Mode.COMANIPULATION: StationMode.COMANIPULATION,
                Mode.HOMING: StationMode.HOME}.get(self, StationMode.TRACK)


class SupervisorConfigError(ValueError):
    """A SupervisorConfig whose values do not fit together; `field` names the first field
    concerned (the scenario maps it to its own dotted name)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"SupervisorConfig.{field}: {problem}")
        self.field, self.problem = field, problem


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    """Zones, timeouts and instruction limits (scenario: hysteresis, supervision, servo).
    Its defaults are the paper's numbers and the scenario's (scenario.py takes them from
    here), and its checks are the scenario's checks of these fields (Scenario._check calls
    them through Scenario.supervisor_config).

    zone_c_sigma: a correction starts only on a zone C the estimate is sure of, beyond C's
    border by this many standard deviations of the estimate (its covariance, where the
    estimator gives one); zone_c_confirmations: and only on tracks that have accepted this
    many measurements since they (re)started. Below either, C counts as B.
    """

    image_radius: float = float(np.tan(np.deg2rad(60.0)))  # tan(FoV / 2), normalized units
    image_target_fraction: float = 0.4
    image_transition_fraction: float = 0.2
    depth_zone_a_half_width_m: float = 0.03
    depth_violation_m: float = 0.05
    z_star_m: float = 0.08
    zoom_step_m: float = 0.01
    zoom_min_m: float = 0.03
    zoom_max_m: float = 0.15
    max_gap_s: float = 1.0
    lost_timeout_s: float = 10.0
    grab_force_n: float = 3.0
    release_force_n: float = 1.0
    release_time_s: float = 1.0
    target: Target = Target.RIGHT
    dominance: float = 0.5
    horizon_enabled: bool = True
    zone_c_sigma: float = 2.0
    zone_c_confirmations: int = 3

    def __post_init__(self) -> None:
        for field, problem in self.problems():
            raise SupervisorConfigError(field, problem)

    def problems(self) -> list[tuple[str, str]]:
        """(field, what is wrong) for each value that does not fit (empty: none)."""
        found = []

        def need(ok: bool, field: str, problem: str) -> None:
            if not ok:
                found.append((field, problem))
        need(bool(np.isfinite(self.zone_c_sigma) and self.zone_c_sigma >= 0.0),
             "zone_c_sigma", f"must be >= 0, got {self.zone_c_sigma}")
        need(self.zone_c_confirmations >= 0, "zone_c_confirmations",
             f"must be >= 0, got {self.zone_c_confirmations}")
        need(self.image_target_fraction + self.image_transition_fraction <= 1.0,
             "image_transition_fraction", "image_target_fraction + image_transition_fraction "
             "must not exceed 1")
        need(self.depth_violation_m >= self.depth_zone_a_half_width_m, "depth_violation_m",
             f"{self.depth_violation_m} must be >= depth_zone_a_half_width_m "
             f"({self.depth_zone_a_half_width_m})")
        need(0.0 < self.zoom_min_m < self.zoom_max_m, "zoom_min_m",
             f"must be above 0 and below zoom_max_m ({self.zoom_max_m}), got {self.zoom_min_m}")
        need(self.zoom_min_m <= self.z_star_m <= self.zoom_max_m, "z_star_m",
             f"{self.z_star_m} is outside zoom_min_m..zoom_max_m ({self.zoom_min_m}.."
             f"{self.zoom_max_m})")
        need(0.0 <= self.dominance <= 1.0, "dominance",
             f"must be in [0, 1], got {self.dominance}")
        need(0.0 < self.max_gap_s < self.lost_timeout_s, "max_gap_s",
             f"must be above 0 and shorter than lost_timeout_s ({self.lost_timeout_s}), got "
             f"{self.max_gap_s}")
        need(0.0 < self.release_force_n <= self.grab_force_n, "release_force_n",
             f"{self.release_force_n} must be above 0 and not exceed grab_force_n "
             f"({self.grab_force_n})")
        return found


@dataclasses.dataclass(frozen=True)
class TipObservation:
    """A tip estimate: position s^c (m), the time since it was last measured (s), and, where
    the estimator gives them, the covariance of s^c (3x3, m^2) and how many measurements its
    track has accepted since it last started (None: unknown, taken as certain)."""

    position: np.ndarray
    age_s: float = 0.0
    covariance: np.ndarray | None = None
    accepted: int | None = None


@dataclasses.dataclass(frozen=True)
class ModeTransition:
    """A logged mode change."""

    time: float
    previous: Mode
    mode: Mode
    cause: str


@dataclasses.dataclass(frozen=True)
class SupervisorOutput:
    """What the servo and the station need from one supervisor step.

    Attributes:
        mode: the operating mode; station_mode its number for the station.
        move: the servo should move the endoscope (mode TRACKING).
        s: the tracked point in {c}, m (None when there is none).
        s_star: the servo's goal in {c}, m: (0, 0, z*) when both groups are active, (0, 0, z)
            for the image group alone, the same image point at depth z* for depth alone, s when
            holding (zero error).
        image_zone, depth_zone: zones of s (None without s).
        image_active, depth_active: the hysteresis state of each group.
        source: where s came from ("right", "between", "left (right missing)", ...).
        horizon_enabled: whether the horizon controller should act.
    """

    mode: Mode
    station_mode: StationMode
    move: bool
    s: np.ndarray | None
    s_star: np.ndarray | None
    image_zone: Zone | None
    depth_zone: Zone | None
    image_active: bool
    depth_active: bool
    target: Target
    dominance: float
    z_star_m: float
    source: str
    horizon_enabled: bool

    def __deepcopy__(self, memo) -> SupervisorOutput:
        # Drake copies abstract state at every update: copy the two arrays, share the rest.
        new = object.__new__(SupervisorOutput)
        new.__dict__.update(self.__dict__)
        for name in ("s", "s_star"):
            value = getattr(self, name)
            object.__setattr__(new, name, None if value is None else value.copy())
        memo[id(self)] = new
        return new


class Supervisor:
    """Decides when and where the endoscope moves; see the module docstring for the modes.

    Call instruct() when the surgeon speaks and step() at every measurement. Every mode change
    is appended to `transitions` (and logged) with its time and cause.
    """

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        c = self.config
        self.target, self.dominance, self.z_star = c.target, c.dominance, c.z_star_m
        self.horizon_enabled = c.horizon_enabled
        self.image = Hysteresis()
        self.depth = Hysteresis()
        self.mode = Mode.HOLDING
        self.transitions: list[ModeTransition] = []
        self._last_measured_t = -np.inf  # the lost clock starts at the first step
        self._released_since: float | None = None
        self._grabbed = False
        #: tip estimates with a non-finite or malformed position, ignored
        self.bad_inputs = 0
        #: steps whose estimate was in a group's zone C but not surely (zone_seen): no
        #: correction started
        self.zone_c_held_back = {"image": 0, "depth": 0}

    def __deepcopy__(self, memo) -> Supervisor:
        # Drake copies abstract state at every update: share the frozen config and
        # transitions, copy what changes.
        new = object.__new__(Supervisor)
        new.__dict__.update(self.__dict__)
        new.image, new.depth = copy.copy(self.image), copy.copy(self.depth)
        new.transitions = list(self.transitions)
        new.zone_c_held_back = dict(self.zone_c_held_back)
        memo[id(self)] = new
        return new

    # -- mode bookkeeping --------------------------------------------------------------------

    def _set_mode(self, t: float, mode: Mode, cause: str) -> None:
        if mode is self.mode:
            return
        tr = ModeTransition(float(t), self.mode, mode, cause)
        self.transitions.append(tr)
        log.info("t=%.3f s: %s -> %s (%s)", t, tr.previous.value, mode.value, cause)
        self.mode = mode

    # -- instructions ---------------------------------------------------------------------------

    def instruct(self, instruction: Instruction | str, t: float) -> Instruction:
        """Apply an instruction (or a phrase, parsed) at time t; returns what was applied.

        Raises:
            InstructionError: unknown phrase, or a value outside its limits (zoom range,
                dominance in [0, 1]); the supervisor's state is then unchanged.
        """
        ins = parse_instruction(instruction) if isinstance(instruction, str) else instruction
        c = self.config
        if isinstance(ins, TrackTool | TrackBetween):
            if isinstance(ins, TrackBetween) and ins.dominance is not None:
                self._check_dominance(ins.dominance)
                self.dominance = float(ins.dominance)
            self.target = ins.target if isinstance(ins, TrackTool) else Target.BETWEEN
            self.image.request()
            self.depth.request()
            if self.mode is Mode.STOPPED:
                self._set_mode(t, Mode.HOLDING, f"instruction: track {self.target.value}")
        elif isinstance(ins, SetDominance):
            self._check_dominance(ins.dominance)
            self.dominance = float(ins.dominance)
        elif isinstance(ins, ChangeDominance):
            self.dominance = float(np.clip(self.dominance + ins.delta, 0.0, 1.0))
        elif isinstance(ins, SetZoom | ZoomStep):
            z = ins.depth_m if isinstance(ins, SetZoom) else self.z_star + ins.steps * c.zoom_step_m
            if not c.zoom_min_m - 1e-9 <= z <= c.zoom_max_m + 1e-9:
                raise InstructionError(f"zoom to {100 * z:.1f} cm is outside "
                                       f"[{100 * c.zoom_min_m:g}, {100 * c.zoom_max_m:g}] cm")
            self.z_star = float(np.clip(z, c.zoom_min_m, c.zoom_max_m))
            self.depth.request()
        elif isinstance(ins, StopTracking):
            if self.mode in (Mode.HOLDING, Mode.TRACKING, Mode.STALE):
                self.image.reset()
                self.depth.reset()
                self._set_mode(t, Mode.STOPPED, "instruction: stop tracking")
        elif isinstance(ins, GoHome):
            self._set_mode(t, Mode.HOMING, "instruction: go home")
        elif isinstance(ins, SetHorizon):
            self.horizon_enabled = bool(ins.enabled)
        else:
            raise InstructionError(f"not an instruction: {ins!r}")
        return ins

    @staticmethod
    def _check_dominance(w: float) -> None:
        if not 0.0 <= w <= 1.0:
            raise InstructionError(f"dominance must be in [0, 1], got {w}")

    # -- the step -------------------------------------------------------------------------------

    def step(self, t: float, left: TipObservation | None = None,
             right: TipObservation | None = None, external_force_n: float = 0.0,
             reset: bool = False, home_reached: bool = False) -> SupervisorOutput:
        """One decision at time t (s).

        Args:
            left, right: the instruments' tip estimates (None: not known).
            external_force_n: magnitude of the human's force on the scope, N.
            reset: the manual reset (e.g. a button): go home.
            home_reached: the station reports the home pose reached (ends HOMING).
        """
        c = self.config
        force = float(external_force_n) if np.isfinite(external_force_n) else 0.0

        # Human grab, from any mode.
        if force > c.grab_force_n:
            self._grabbed = True
            self._released_since = None
            self._set_mode(t, Mode.COMANIPULATION, f"external force {force:.1f} N > "
                                                   f"{c.grab_force_n:g} N")
        elif self.mode is Mode.COMANIPULATION and self._grabbed and force < c.release_force_n:
            if self._released_since is None:
                self._released_since = t
            if t - self._released_since >= c.release_time_s:
                self._grabbed = False
                self._released_since = None
                self.image.reset()  # the view the human chose stays until a new B -> C
                self.depth.reset()
                self._set_mode(t, Mode.HOLDING, f"released for {c.release_time_s:g} s")
        elif self.mode is Mode.COMANIPULATION:
            self._released_since = None

        if reset and self.mode is not Mode.HOMING and not self._grabbed:
            self._set_mode(t, Mode.HOMING, "manual reset")
        if self.mode is Mode.HOMING and home_reached:
            self.image.reset()
            self.depth.reset()
            self._last_measured_t = t  # the lost clock restarts at home
            self._set_mode(t, Mode.HOLDING, "home reached")

        # The tracked point, from valid tips measured within max_gap; the lost clock runs from
        # the latest measurement of a valid tip the target uses.
        valid: dict[str, TipObservation] = {}
        for side, o in (("left", left), ("right", right)):
            if o is None:
                continue
            p = np.asarray(o.position, dtype=float).reshape(-1)
            if p.size != 3 or not np.all(np.isfinite(p)) or not np.isfinite(o.age_s):
                self.bad_inputs += 1  # a broken estimate counts as no estimate
                continue
            P = None if o.covariance is None else np.asarray(o.covariance, dtype=float)
            if P is not None and (P.shape != (3, 3) or not np.all(np.isfinite(P))):
                self.bad_inputs += 1
                P = np.full((3, 3), np.inf)  # a broken covariance: as uncertain as can be
            valid[side] = TipObservation(p, float(o.age_s), P, o.accepted)
            if self.target is Target.BETWEEN or self.target.value == side:
                self._last_measured_t = max(self._last_measured_t, t - o.age_s)
        fresh = {k: o.position for k, o in valid.items() if o.age_s <= c.max_gap_s}
        s, source = tracked_point(self.target, fresh.get("left"), fresh.get("right"),
                                  self.dominance)
        weights = tracked_weights(self.target, fresh, self.dominance)
        if self._last_measured_t == -np.inf:
            self._last_measured_t = t  # nothing measured yet: the lost clock starts now
        lost_for = t - self._last_measured_t

        image_z = depth_z = image_seen = depth_seen = None
        if s is not None:
            r = image_radius_fraction(s, c.image_radius)
            image_z = image_zone(r, c.image_target_fraction, c.image_transition_fraction)
            depth_z = depth_zone(s[2] - self.z_star, c.depth_zone_a_half_width_m,
                                 c.depth_violation_m)
            # A correction starts on a zone C the estimate is sure of: beyond the border by
            # zone_c_sigma of its standard deviations, on a track past its first few
            # measurements (a re-acquired tip is not taken at face value).
            P, confirmed = self._tracked_uncertainty(valid, weights)
            image_seen = zone_seen(image_z, _excess(
                r - c.image_target_fraction - c.image_transition_fraction,
                image_radius_fraction_std(s, P, c.image_radius)), c.zone_c_sigma, confirmed)
            depth_seen = zone_seen(depth_z, _excess(
                abs(s[2] - self.z_star) - c.depth_violation_m, float(np.sqrt(P[2, 2]))),
                c.zone_c_sigma, confirmed)
            for group, nominal, seen in (("image", image_z, image_seen),
                                         ("depth", depth_z, depth_seen)):
                self.zone_c_held_back[group] += int(nominal is Zone.C and seen is not Zone.C)

        if self.mode in (Mode.HOLDING, Mode.TRACKING, Mode.STALE):
            if s is None and lost_for > c.lost_timeout_s:
                self._set_mode(t, Mode.COMANIPULATION,
                               f"instruments lost for {lost_for:.1f} s > {c.lost_timeout_s:g} s")
            elif s is None:
                self._set_mode(t, Mode.STALE, f"no estimate of the {self.target.value} target "
                                              f"measured within {c.max_gap_s:g} s ({source})")
            else:
                image_on = self.image.step(image_seen)
                depth_on = self.depth.step(depth_seen)
                which = " and ".join(n for n, on in (("image", image_on), ("depth", depth_on))
                                     if on)
                if self.mode is Mode.STALE:
                    cause = "measured again"
                else:
                    cause = f"{which} zone C entered" if which else "zone A reached"
                self._set_mode(t, Mode.TRACKING if which else Mode.HOLDING, cause)

        move = self.mode is Mode.TRACKING
        return SupervisorOutput(
            mode=self.mode, station_mode=self.mode.station_mode, move=move, s=s,
            s_star=self._goal(s, move), image_zone=image_z, depth_zone=depth_z,
            image_active=self.image.active, depth_active=self.depth.active, target=self.target,
            dominance=self.dominance, z_star_m=self.z_star, source=source,
            horizon_enabled=self.horizon_enabled)

    def _tracked_uncertainty(self, valid: dict[str, TipObservation],
                             weights: dict[str, float]) -> tuple[np.ndarray, bool]:
        """The covariance of the tracked point (3x3, m^2; the sides' as independent, zero
        where the estimator gives none) and whether every track it uses is confirmed
        (zone_c_confirmations measurements accepted since it started)."""
        P, confirmed = np.zeros((3, 3)), True
        for side, w in weights.items():
            o = valid[side]
            if o.covariance is not None:
                P = P + w * w * o.covariance
            if o.accepted is not None:
                confirmed &= o.accepted >= self.config.zone_c_confirmations
        return P, confirmed

    def _goal(self, s: np.ndarray | None, move: bool) -> np.ndarray | None:
        if s is None:
            return None
        if not move:
            return s.copy()
        image_on, depth_on = self.image.active, self.depth.active
        if image_on and depth_on:
            return np.array([0.0, 0.0, self.z_star])
        if image_on:
            return np.array([0.0, 0.0, s[2]])
        return np.array([s[0] / s[2] * self.z_star, s[1] / s[2] * self.z_star, self.z_star])
