"""What the vision stages (or an oracle) hand to the tip EKF, and how the loop times them.

Image points are (x, y) pixels of the left rectified image the controller receives; disparity
is x_left - x_right in the same pixels. Times are simulation (or wall-clock) seconds. Pure
Python + numpy; no Drake.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Sequence

import numpy as np

__all__ = ["DelayLine", "StageTiming", "TipMeasurements", "ToolTip", "tool_tip"]


@dataclasses.dataclass(frozen=True)
class ToolTip:
    """One instrument in one frame.

    Attributes:
        side: "left" or "right" (the localizer's instrument identity).
        xy: the instrument's tip point, px: the mean of its jaw tips.
        disparity: px at xy; NaN when stereo found no trustworthy match.
        tips: the jaw tips (x, y) it came from, px.
    """

    side: str
    xy: tuple[float, float]
    disparity: float
    tips: tuple[tuple[float, float], ...] = ()

    @property
    def measurement(self) -> np.ndarray | None:
        """[u, v, d] for the EKF, or None without a positive finite disparity (the
        observation, where it has one)."""
        z = self.observation
        return None if z is None or not np.isfinite(z[2]) else z

    @property
    def observation(self) -> np.ndarray | None:
        """[u, v, d] for the EKF's estimator (estimation.EstimatorState.step), d NaN without
        a positive finite disparity; None without a finite tip point."""
        if not (np.isfinite(self.xy[0]) and np.isfinite(self.xy[1])):
            return None
        d = float(self.disparity)
        return np.array([self.xy[0], self.xy[1], d if np.isfinite(d) and d > 0.0 else np.nan])


def tool_tip(side: str, tips: Sequence[Sequence[float]], disparities: Sequence[float]
             ) -> ToolTip:
    """A ToolTip from jaw tips and their disparities (the mean of the finite ones)."""
    pts = np.asarray(tips, float).reshape(-1, 2)
    if not len(pts):
        raise ValueError(f"tool_tip({side!r}): an instrument needs at least one tip")
    d = np.asarray(disparities, float).reshape(-1)
    good = d[np.isfinite(d)]
    return ToolTip(side, (float(pts[:, 0].mean()), float(pts[:, 1].mean())),
                   float(good.mean()) if good.size else float("nan"),
                   tuple((float(x), float(y)) for x, y in pts))


@dataclasses.dataclass(frozen=True)
class TipMeasurements:
    """The tips of one frame.

    Attributes:
        capture_time: when the frame was captured, s (-inf: no frame yet).
        frame: the frame's index (-1: none), to tell a new measurement from a repeated one.
        tools: the instruments found (at most one per side).
        status: "ok", "no frame", "no tips", or why the frame gave nothing ("bad frame: ...",
            "segmenter failed: ...", "localizer failed: ...").
        image_size: (height, width) of the frame, px.
    """

    capture_time: float = -math.inf
    frame: int = -1
    tools: tuple[ToolTip, ...] = ()
    status: str = "no frame"
    image_size: tuple[int, int] = (0, 0)

    def __deepcopy__(self, memo) -> TipMeasurements:
        return self  # immutable

    def side(self, side: str) -> ToolTip | None:
        """The instrument of that side, or None."""
        for t in self.tools:
            if t.side == side:
                return t
        return None


class DelayLine:
    """Values sampled at capture times, released `delay` seconds later; immutable.

    pushed(t, value) returns the line with the sample added (and the samples that can never be
    released again dropped); latest(now) returns the newest value captured at or before
    now - delay, or None. The values themselves are shared, never copied.
    """

    def __init__(self, delay: float, times: tuple[float, ...] = (),
                 values: tuple[object, ...] = ()) -> None:
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ValueError(f"delay must be >= 0 s, got {delay}")
        self.delay = float(delay)
        self.times, self.values = tuple(times), tuple(values)

    def __len__(self) -> int:
        return len(self.times)

    def __deepcopy__(self, memo) -> DelayLine:
        return self  # immutable (Drake deep-copies abstract state values on every update)

    def pushed(self, t: float, value: object) -> DelayLine:
        if self.times and t <= self.times[-1]:
            return self  # the same (or an older) capture again
        times, values = self.times + (float(t),), self.values + (value,)
        # From time t on, the oldest sample still releasable is the newest one <= t - delay.
        i = max(0, bisect.bisect_right(times, t - self.delay + 1e-9) - 1)
        return DelayLine(self.delay, times[i:], values[i:])

    def latest(self, now: float) -> object | None:
        i = bisect.bisect_right(self.times, now - self.delay + 1e-9) - 1
        return None if i < 0 else self.values[i]


@dataclasses.dataclass(frozen=True)
class StageTiming:
    """When each controller stage runs (s), at the measurement period.

    The cameras capture at k T; the frame enters the pipeline one `step` later; the EKF takes
    it `delay` after capture (the modelled framegrabber + pipeline latency) plus two steps; the
    supervisor and the servo each follow one step later (their compute time). `step` is the
    station's time step, so every stage sees the one before it.
    """

    rate_hz: float
    delay_s: float
    step_s: float = 0.001

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0.0 and self.delay_s >= 0.0 and self.step_s > 0.0):
            raise ValueError(f"StageTiming: need rate > 0, delay >= 0, step > 0, got {self}")
        if 5 * self.step_s >= self.period:
            raise ValueError(f"StageTiming: the measurement period {self.period:.4f} s is too "
                             f"short for the stage steps of {self.step_s} s")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def _offset(self, t: float) -> float:
        return t - self.period * math.floor(t / self.period + 1e-9)

    @property
    def capture_offset(self) -> float:
        return self.step_s

    @property
    def release_offset(self) -> float:
        """When in each period the frame captured at its start is released, `delay` after its
        image time (after its capture, one step in, when the delay is shorter)."""
        d = self.delay_s
        return self._offset(d if d > self.capture_offset + 1e-9
                            else self.capture_offset + 0.5 * self.step_s)

    @property
    def estimator_offset(self) -> float:
        return self._offset(self.delay_s + 2 * self.step_s)

    @property
    def supervisor_offset(self) -> float:
        return self._offset(self.delay_s + 3 * self.step_s)

    @property
    def servo_offset(self) -> float:
        return self._offset(self.delay_s + 4 * self.step_s)

    @property
    def frame_to_command_s(self) -> float:
        """From capture to the servo's command, s."""
        return self.delay_s + 4 * self.step_s
