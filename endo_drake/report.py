"""The closed-loop report: the paper's metrics computed from a run's log (the paper,
"Results and discussion").

Zones are those of the supervisor (supervision.image_zone / depth_zone) evaluated on the ground
truth of the tracked point (the target and dominance in force at each sample). A violation of a
group starts when the point enters zone C and is corrected when it next reaches zone A; its
correction time is the time between. Presence fractions count only the samples in which the
tracked point was in view. Pure Python + numpy; no Drake.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from endo_drake.estimation import project, triangulate
from endo_drake.supervision import (
    SupervisorConfig,
    Target,
    Zone,
    depth_zone,
    image_radius_fraction,
    image_zone,
    tracked_point,
)
from endo_drake.vision.metrics import DetectionCounts, count_tips, merge_close_tips

__all__ = ["LogChain", "MeasurementRecord", "RunLog", "Sample", "belief_report",
           "compute_report", "corrections", "false_corrections", "zone_presence"]


@dataclasses.dataclass
class Sample:
    """The loop at one time t (s): q (4), the tip in {i} (m), the RCM deviation (m), the true
    tool points {side: (p in {c}, visible)}, the supervisor's mode/target/dominance/z*, the
    commanded tip velocity (m/s), the tip estimates (signals.TIP_ESTIMATES), the robot
    link's state (a hardware loop's; "ok" otherwise) and the supervisor's tracked point s in
    {c} (m; None: it had none, e.g. stale), the point the loop acts on."""

    t: float
    q: np.ndarray
    tip_I: np.ndarray
    rcm_deviation: float
    truth: dict[str, tuple[np.ndarray, bool]]
    mode: str
    target: Target
    dominance: float
    z_star: float
    command: np.ndarray
    estimates: np.ndarray
    link: str = "ok"
    tracked_s: np.ndarray | None = None


@dataclasses.dataclass
class MeasurementRecord:
    """A measurement as the EKF received it: when it arrived and was captured (s), its frame,
    status, the detected jaw tips [(side, (x, y))], the image size (h, w) and each side's
    measurement [(side, (u, v, d))] (px; d NaN without stereo)."""

    t: float
    capture_time: float
    frame: int
    status: str
    tips: list[tuple[str, tuple[float, float]]]
    image_size: tuple[int, int]
    points: list[tuple[str, tuple[float, float, float]]] = dataclasses.field(
        default_factory=list)


@dataclasses.dataclass
class RunLog:
    """Everything a run recorded; truth_at_capture maps a capture time (rounded to 1 us) to
    the visible true jaw tips [(side, (x, y))] in the left image (a tool's two tips closer
    than merge_px are one, closed jaws), points_at_capture to the true tool points {side: p
    in {c} (m), the mean of its jaw tips} of the sides in view."""

    samples: list[Sample] = dataclasses.field(default_factory=list)
    measurements: list[MeasurementRecord] = dataclasses.field(default_factory=list)
    truth_at_capture: dict[float, list] = dataclasses.field(default_factory=dict)
    points_at_capture: dict[float, dict[str, np.ndarray]] = dataclasses.field(
        default_factory=dict)
    merge_px: float = 0.0


class LogChain:
    """An append-only log as an immutable chain: `appended(item)` gives a new chain that
    shares this one. A recorder keeps its chains in the Context's abstract state: Drake
    copies that state on every update and on a context's Clone, and an immutable chain is
    copied in O(1) (deepcopy returns it) while two clones still log apart."""

    __slots__ = ("_item", "_length", "_previous")

    def __init__(self, item: object = None, previous: LogChain | None = None,
                 length: int = 0) -> None:
        """An empty log (LogChain()); `appended` makes the others."""
        self._item, self._previous, self._length = item, previous, length

    def appended(self, item: object) -> LogChain:
        """This log with `item` at its end."""
        return LogChain(item, self if self._length else None, self._length + 1)

    def __len__(self) -> int:
        return self._length

    def items(self) -> list:
        """The items, oldest first."""
        out, node = [], self
        while node is not None and node._length:
            out.append(node._item)
            node = node._previous
        out.reverse()
        return out

    def __deepcopy__(self, memo) -> LogChain:
        return self  # immutable (its items are never changed once logged)

    def __copy__(self) -> LogChain:
        return self


def tracked_truth(sample: Sample) -> np.ndarray | None:
    """The true tracked point in {c} (None when it is out of view)."""
    seen = {side: p for side, (p, visible) in sample.truth.items() if visible}
    s, _ = tracked_point(sample.target, seen.get("left"), seen.get("right"), sample.dominance)
    return s


def zones(samples: list[Sample], config: SupervisorConfig
          ) -> tuple[list[Zone | None], list[Zone | None]]:
    """The image and depth zones of the tracked true point at each sample (None: not in view)."""
    image, depth = [], []
    for sample in samples:
        s = tracked_truth(sample)
        if s is None or s[2] <= 0.0:
            image.append(None)
            depth.append(None)
            continue
        image.append(image_zone(image_radius_fraction(s, config.image_radius),
                                config.image_target_fraction, config.image_transition_fraction))
        depth.append(depth_zone(s[2] - sample.z_star, config.depth_zone_a_half_width_m,
                                config.depth_violation_m))
    return image, depth


def zone_presence(z: list[Zone | None]) -> dict[str, float]:
    """Fractions of the in-view samples in A, B and C (0 when never in view)."""
    seen = [x for x in z if x is not None]
    n = len(seen)
    return {k.value: (sum(x is k for x in seen) / n if n else 0.0)
            for k in (Zone.A, Zone.B, Zone.C)}


def corrections(times: np.ndarray, z: list[Zone | None]) -> tuple[list[float], int]:
    """(correction times, s, of the violations corrected; number of violations started)."""
    done, started, start = [], 0, None
    previous = None
    for t, zone in zip(times, z, strict=True):
        if zone is Zone.C and previous is not Zone.C and start is None:
            start, started = t, started + 1
        elif zone is Zone.A and start is not None:
            done.append(float(t - start))
            start = None
        if zone is not None:
            previous = zone
    return done, started


def localization_counts(log: RunLog) -> DetectionCounts:
    """The paper's tip detection counts of the measurements against the truth at capture.
    Closed jaws are one tip on both sides: each side's measured tips closer than
    log.merge_px are merged as the truth's are (the protocol of `evaluate track`)."""
    counts = DetectionCounts()
    for m in log.measurements:
        truth = log.truth_at_capture.get(round(m.capture_time, 6))
        if truth is None or m.image_size == (0, 0):
            continue
        found = []
        for side in dict.fromkeys(s for s, _ in m.tips):
            tips = [xy for s, xy in m.tips if s == side]
            found += merge_close_tips(tips, log.merge_px) if log.merge_px > 0 else tips
        count_tips(counts, found, [xy for _, xy in truth], m.image_size)
    return counts


def false_corrections(times: np.ndarray, image: list[Zone | None], depth: list[Zone | None],
                      transitions: list[tuple[float, str]], window_s: float = 0.5
                      ) -> dict[str, int]:
    """Corrections the supervisor started ("... zone C entered" transitions at time t) that
    the truth does not confirm: the true tracked point was not in that group's zone C at any
    sample within window_s of t. {"image": n, "depth": n}."""
    out = {"image": 0, "depth": 0}
    for t, cause in transitions:
        if "zone C entered" not in cause:
            continue
        near = np.flatnonzero(np.abs(times - t) <= window_s)
        for group, zones_ in (("image", image), ("depth", depth)):
            if group in cause and not any(zones_[k] is Zone.C for k in near):
                out[group] += 1
    return out


def _sample_durations(t: np.ndarray) -> np.ndarray:
    """The time (s) each sample at times t stands for: to the next sample, the last one as
    long as the one before it (what time_in_view_s and unestimated_s sum)."""
    dt = np.diff(t)
    return np.concatenate([dt, dt[-1:]])


def belief_report(log: RunLog, config: SupervisorConfig,
                  transitions: list[tuple[float, str]] = (),
                  intrinsics: tuple[float, float, float, float] | None = None,
                  outlier_px: float = 10.0, moving_m_s: float = 0.001,
                  baseline_m: float | None = None, outlier_mm: float = 5.0) -> dict:
    """What the loop believed against the truth (issue 28):
    - false_corrections: corrections whose zone-C trigger the truth does not confirm;
    - estimate_error: the supervisor's tracked point (Sample.tracked_s, formed from the
      EKF's sides estimated within its max_gap_s: the point the loop acts on) against the
      true one while the tool is in view, px in the image (with `intrinsics` fx, fy, cx, cy)
      and mm in depth, median/p95; "unestimated_s": the time the tool was in view and the
      supervisor had no such point (stale, or before the first measurement), which the
      errors leave out;
    - scope_path_m / scope_motion_s: the scope tip's path length and the time it moved faster
      than moving_m_s;
    - measurement_outliers: the share of measured tips farther than outlier_px from every
      true tip of their side at capture; with `intrinsics` and `baseline_m`, also the share
      of the sides' stereo measurements [u, v, d] whose triangulated point lies farther than
      outlier_mm from the side's true tool point at capture ("share_3d"), and the median
      and p95 of their depth error (mm)."""
    samples = log.samples
    t = np.array([s.t for s in samples])
    image, depth = zones(samples, config)
    px, mm = [], []
    unestimated = np.zeros(len(samples), bool)
    for k, sample in enumerate(samples):
        truth, est = tracked_truth(sample), sample.tracked_s
        if truth is None or truth[2] <= 0.0:
            continue
        if est is None or not np.all(np.isfinite(est)) or est[2] <= 0.0:
            unestimated[k] = True  # no point (or none that projects) to act on
            continue
        mm.append(1e3 * abs(est[2] - truth[2]))
        if intrinsics is not None:
            fx, fy, cx, cy = intrinsics
            a = np.array([fx * truth[0] / truth[2] + cx, fy * truth[1] / truth[2] + cy])
            b = np.array([fx * est[0] / est[2] + cx, fy * est[1] / est[2] + cy])
            px.append(float(np.linalg.norm(a - b)))

    def stats(x):
        return (float(np.median(x)), float(np.percentile(x, 95))) if x else (None, None)

    p = np.array([s.tip_I for s in samples])
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dt = np.diff(t)
    moving = step > moving_m_s * np.maximum(dt, 1e-12)
    measured = outliers = 0
    for m in log.measurements:
        truth = log.truth_at_capture.get(round(m.capture_time, 6))
        if truth is None:
            continue
        for side, xy in m.tips:
            measured += 1
            same = [q for s_, q in truth if s_ == side]
            if not same or min(np.hypot(xy[0] - q[0], xy[1] - q[1]) for q in same) > \
                    outlier_px:
                outliers += 1
    errors_3d, depth_errors = [], []
    if intrinsics is not None and baseline_m is not None:
        fx, fy, cx, cy = intrinsics
        for m in log.measurements:
            truth3 = log.points_at_capture.get(round(m.capture_time, 6), {})
            for side, (u, v, d) in m.points:
                if side not in truth3 or not (np.isfinite(d) and d > 0.0):
                    continue
                p3 = triangulate((u, v, d), fx, fy, cx, cy, baseline_m)
                errors_3d.append(float(np.linalg.norm(p3 - truth3[side])))
                depth_errors.append(abs(p3[2] - float(truth3[side][2])))
    (px_med, px_p95), (mm_med, mm_p95) = stats(px), stats(mm)
    (d_med, d_p95) = stats([1e3 * e for e in depth_errors])
    return {
        "false_corrections": false_corrections(t, image, depth, list(transitions)),
        "estimate_error": {"image_px_median": px_med, "image_px_p95": px_p95,
                           "depth_mm_median": mm_med, "depth_mm_p95": mm_p95,
                           "samples": len(mm),
                           "unestimated_s": float(np.sum(_sample_durations(t)[unestimated]))},
        "scope_path_m": float(np.sum(step)),
        "scope_motion_s": float(np.sum(dt[moving])),
        "measurement_outliers": {
            "share": outliers / measured if measured else 0.0, "tips": measured,
            "within_px": outlier_px,
            "share_3d": (sum(e > 1e-3 * outlier_mm for e in errors_3d) / len(errors_3d)
                         if errors_3d else None),
            "stereo_measurements": len(errors_3d), "within_mm": outlier_mm,
            "depth_mm_median": d_med, "depth_mm_p95": d_p95},
    }


#: the columns of measurement_rows (simulate's measurements.csv)
MEASUREMENT_COLUMNS = ("t_s", "capture_time_s", "frame", "status", "side", "u_px", "v_px",
                       "d_px", "true_u_px", "true_v_px", "true_d_px", "true_depth_m")


def measurement_rows(log: RunLog, fx: float, fy: float, cx: float, cy: float,
                     baseline_m: float) -> list[tuple]:
    """One row (MEASUREMENT_COLUMNS) per side measured in each frame: the measurement
    [u, v, d] (px) beside the side's true tool point at capture projected the same way
    (NaN where that side was out of view)."""
    rows = []
    for m in log.measurements:
        truth = log.points_at_capture.get(round(m.capture_time, 6), {})
        for side, (u, v, d) in m.points:
            p = truth.get(side)
            if p is None or p[2] <= 0.0:
                true = (math.nan,) * 4
            else:
                true = (*(float(c) for c in project(p, fx, fy, cx, cy, baseline_m)),
                        float(p[2]))
            rows.append((m.t, m.capture_time, m.frame, m.status, side, u, v, d, *true))
    return rows


def compute_report(log: RunLog, config: SupervisorConfig, speed_limit: float,
                   rcm_bound: float, speed_tolerance: float = 0.05) -> dict:
    """The report's metrics (the keys of the report.json contract that a log determines).

    A safety violation is a sample run (consecutive samples) with the tip speed above
    speed_limit * (1 + speed_tolerance), the RCM deviation above rcm_bound, or a non-finite
    value in the logged signals.
    """
    samples = log.samples
    if len(samples) < 2:
        raise ValueError("the run logged fewer than two samples: nothing to report")
    t = np.array([s.t for s in samples])
    image, depth = zones(samples, config)
    image_times, image_n = corrections(t, image)
    depth_times, depth_n = corrections(t, depth)
    dt = np.diff(t)
    p = np.array([s.tip_I for s in samples])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    rcm = np.array([s.rcm_deviation for s in samples])
    finite = np.array([np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.tip_I))
                       and np.all(np.isfinite(s.command)) and np.all(np.isfinite(s.estimates))
                       and math.isfinite(s.rcm_deviation) for s in samples])
    bad = np.zeros(len(samples), bool)
    bad[1:] |= speed > speed_limit * (1.0 + speed_tolerance)
    bad |= rcm > rcm_bound
    bad |= ~finite
    episodes = int(np.sum(bad[1:] & ~bad[:-1]) + bad[0])
    visible = np.array([z is not None for z in image])
    step = _sample_durations(t)
    counts = localization_counts(log)
    statuses: dict[str, int] = {}
    for m in log.measurements:
        key = m.status.split(":")[0]
        statuses[key] = statuses.get(key, 0) + 1

    return {
        "zone_presence": {"image": zone_presence(image), "depth": zone_presence(depth)},
        "correction_times_s": {"image": image_times, "depth": depth_times},
        "violations": image_n + depth_n,
        "violations_by_group": {"image": image_n, "depth": depth_n},
        "uncorrected_violations": {"image": image_n - len(image_times),
                                   "depth": depth_n - len(depth_times)},
        "time_lost_s": float(np.sum(step[~visible])),
        "time_in_view_s": float(np.sum(step[visible])),
        "localization": {"precision": counts.precision, "recall": counts.recall,
                         "frames_with_a_correct_tip": counts.frames_correct,
                         "tp": counts.tp, "fp": counts.fp, "fn": counts.fn},
        "measurements": {"frames": len(log.measurements), "status": statuses},
        "max_tip_speed_m_s": float(np.nanmax(speed)) if speed.size else 0.0,
        "max_rcm_deviation_m": float(np.nanmax(rcm)),
        "safety_violations": episodes,
        "duration_s": float(t[-1] - t[0]),
    }
