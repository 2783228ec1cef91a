"""A simulated surgeon doing the LASTT bimanual-coordination exercise (the paper, "Bi-manual
coordination task"): pick a pin with the non-dominant hand, pass it to the dominant hand, place
it in the pocket of its colour; minimum-jerk moves with pauses, jaws opening and closing, now
and then a fast move that leaves the endoscope's view. Seeded and reproducible.

Positions are of the grasper tips in the world frame (z up, the trainer's floor at z = 0), m;
the layout matches sdf/lastt_trainer.sdf. Pure numpy; stations.sim drives the graspers with it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "COLOURS",
    "TRAINER_INTERIOR",
    "Keyframe",
    "SurgeonPlan",
    "min_jerk",
    "pin_position",
    "plan_lastt",
    "pocket_position",
]

COLOURS = ("red", "green", "blue", "yellow", "purple", "orange")
#: Where tips may go: inside the trainer's walls, above the floor (x, y, z ranges), m.
TRAINER_INTERIOR = ((-0.18, 0.18), (-0.13, 0.13), (0.008, 0.22))


def pin_position(colour_index: int, which: int) -> np.ndarray:
    """Top of pin `which` (0, 1) of a colour, as in sdf/lastt_trainer.sdf."""
    x = -0.075 + 0.03 * colour_index + (-0.006 if which == 0 else 0.006)
    return np.array([x, 0.035, 0.034])


def pocket_position(colour_index: int) -> np.ndarray:
    """Centre of the pocket of a colour, just above the board."""
    return np.array([-0.075 + 0.03 * colour_index, -0.035, 0.013])


def min_jerk(tau: float) -> tuple[float, float]:
    """Minimum-jerk position and its derivative (d/dtau) at tau in [0, 1]."""
    t = float(np.clip(tau, 0.0, 1.0))
    return 10 * t**3 - 15 * t**4 + 6 * t**5, 30 * t**2 - 60 * t**3 + 30 * t**4


def _min_jerk_many(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """min_jerk of every element of tau (arrays)."""
    t = np.clip(tau, 0.0, 1.0)
    t2 = t * t
    return t2 * t * (10.0 + t * (-15.0 + 6.0 * t)), t2 * (30.0 + t * (-60.0 + 30.0 * t))


@dataclasses.dataclass(frozen=True)
class Keyframe:
    """A hand at time t (s): tip position (m, world) and jaw opening (rad)."""

    t: float
    p: tuple[float, float, float]
    opening: float


@dataclasses.dataclass
class SurgeonPlan:
    """Keyframes of both hands; evaluate() interpolates them with minimum jerk and repeats
    the plan after its end."""

    frames: dict[str, list[Keyframe]]

    def __post_init__(self) -> None:
        self._times = {h: np.array([f.t for f in fs]) for h, fs in self.frames.items()}
        self._points = {h: np.array([f.p for f in fs]) for h, fs in self.frames.items()}
        self.duration = max(float(ts[-1]) for ts in self._times.values())  # one pass, s

    def evaluate(self, hand: str, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(tip position, tip velocity, jaw opening) of a hand at time t."""
        frames, times, points = self.frames[hand], self._times[hand], self._points[hand]
        t = float(t) % self.duration if self.duration > 0 else 0.0
        k = int(np.searchsorted(times, t, side="right"))
        if k <= 0:
            return points[0].copy(), np.zeros(3), frames[0].opening
        if k >= len(frames):
            return points[-1].copy(), np.zeros(3), frames[-1].opening
        a, b = frames[k - 1], frames[k]
        span = b.t - a.t
        s, ds = min_jerk((t - a.t) / span)
        pa, pb = points[k - 1], points[k]
        return pa + s * (pb - pa), ds / span * (pb - pa), a.opening + s * (b.opening - a.opening)

    def evaluate_many(self, hand: str, times: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """evaluate() at many times at once: positions (n, 3), velocities (n, 3) and
        openings (n,), equal to evaluate()'s to rounding."""
        times_k, points = self._times[hand], self._points[hand]
        openings = np.array([f.opening for f in self.frames[hand]])
        t = np.asarray(times, float).reshape(-1)
        t = np.mod(t, self.duration) if self.duration > 0 else np.zeros_like(t)
        k = np.searchsorted(times_k, t, side="right")
        inside = (k > 0) & (k < len(times_k))
        a = np.clip(k - 1, 0, len(times_k) - 1)
        b = np.where(inside, k, a)
        span = np.where(inside, times_k[b] - times_k[a], 1.0)
        s, ds = _min_jerk_many((t - times_k[a]) / span)
        s, ds = np.where(inside, s, 0.0), np.where(inside, ds, 0.0)
        delta = points[b] - points[a]
        return (points[a] + s[:, None] * delta, (ds / span)[:, None] * delta,
                openings[a] + s * (openings[b] - openings[a]))


def _clip(p: np.ndarray) -> np.ndarray:
    lo = np.array([r[0] for r in TRAINER_INTERIOR])
    hi = np.array([r[1] for r in TRAINER_INTERIOR])
    return np.clip(p, lo, hi)


def plan_lastt(seed: int = 0, pins: int = 12, speed: float = 0.03, pause: float = 0.4,
               fast_probability: float = 0.15, fast_speed: float = 0.12,
               dominant: str = "right") -> SurgeonPlan:
    """The exercise as keyframes for both hands (see the module docstring).

    Args:
        seed: the random order of the pins, the pauses and the fast moves.
        pins: how many pins to pass (12: the whole board).
        speed: usual tip speed, m/s; fast_speed: of the fast moves.
        pause: mean pause at a waypoint, s.
        fast_probability: chance, per pin, of a fast move out of the view.
        dominant: the hand that places the pins ("right" or "left").
    """
    if dominant not in ("left", "right"):
        raise ValueError(f"dominant must be 'left' or 'right', got {dominant!r}")
    if not (speed > 0 and fast_speed > 0 and pause >= 0 and 0 <= fast_probability <= 1):
        raise ValueError("speed and fast_speed must be > 0, pause >= 0, fast_probability in "
                         "[0, 1]")
    rng = np.random.default_rng(seed)
    helper = "left" if dominant == "right" else "right"
    side = {"left": -1.0, "right": 1.0}
    rest = {h: np.array([0.055 * side[h], 0.0, 0.10]) for h in ("left", "right")}
    frames = {h: [Keyframe(0.0, tuple(rest[h]), 0.0)] for h in ("left", "right")}
    now = 0.0

    def move(hand: str, target, opening: float, fast: bool = False) -> None:
        nonlocal now
        last = frames[hand][-1]
        target = _clip(np.asarray(target, float))
        dist = float(np.linalg.norm(target - np.array(last.p)))
        duration = max(0.3, dist / (fast_speed if fast else speed) * 1.875)  # min-jerk peak
        now = max(now, last.t) + duration
        frames[hand].append(Keyframe(now, tuple(target), opening))
        other = "left" if hand == "right" else "right"
        # the other hand holds still meanwhile
        o = frames[other][-1]
        frames[other].append(Keyframe(now, o.p, o.opening))

    def wait(scale: float = 1.0) -> None:
        nonlocal now
        now += pause * scale * rng.uniform(0.5, 1.5)
        for hand in ("left", "right"):
            f = frames[hand][-1]
            frames[hand].append(Keyframe(now, f.p, f.opening))

    order = [(c, w) for c in range(len(COLOURS)) for w in (0, 1)]
    rng.shuffle(order)
    for colour, which in order[:pins]:
        pin = pin_position(colour, which)
        handover = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.015), 0.09])
        move(helper, pin + [0, 0, 0.03], 0.7)
        move(helper, pin + [0, 0, 0.002], 0.7)
        move(helper, pin + [0, 0, 0.002], 0.0)  # grasp
        wait(0.5)
        move(helper, handover + [0.006 * side[helper], 0, 0], 0.0)
        move(dominant, handover + [0.012 * side[dominant], 0, 0.004], 0.7)
        move(dominant, handover + [0.006 * side[dominant], 0, 0.004], 0.0)  # take it
        move(helper, handover + [0.006 * side[helper], 0, 0], 0.7)  # let go
        wait()
        move(helper, rest[helper], 0.0)
        pocket = pocket_position(colour)
        move(dominant, pocket + [0, 0, 0.03], 0.0)
        move(dominant, pocket + [0, 0, 0.006], 0.0)
        move(dominant, pocket + [0, 0, 0.006], 0.7)  # drop it
        wait(0.5)
        if rng.random() < fast_probability:
            hand = dominant if rng.random() < 0.5 else helper
            far = np.array([0.16 * side[hand], rng.uniform(-0.1, 0.1), rng.uniform(0.03, 0.12)])
            move(hand, far, 0.0, fast=True)
            wait()
            move(hand, rest[hand], 0.0, fast=True)
        move(dominant, rest[dominant], 0.0)
        wait()
    return SurgeonPlan(frames)
