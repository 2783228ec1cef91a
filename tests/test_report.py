"""The closed-loop report on constructed logs with known answers."""

import numpy as np
import pytest

from endo_drake.report import (
    MeasurementRecord,
    RunLog,
    Sample,
    compute_report,
    corrections,
    zone_presence,
)
from endo_drake.signals import TIP_ESTIMATES
from endo_drake.supervision import SupervisorConfig, Target, Zone

CONFIG = SupervisorConfig()
R = CONFIG.image_radius  # tan(60 deg)


def point(fraction: float, depth_error: float = 0.0) -> np.ndarray:
    """A point at an image radius fraction (along x) and depth z* + depth_error."""
    z = CONFIG.z_star_m + depth_error
    return np.array([fraction * R * z, 0.0, z])


def sample(t, p, visible=True, tip_x=0.0, rcm=0.0, command=(0.0, 0.0, 0.0)):
    truth = {"right": (p, visible), "left": (np.array([0.0, 0.0, 0.08]), True)}
    return Sample(t=t, q=np.array([0.0, 0.0, 0.08, 0.0]), tip_I=np.array([tip_x, 0.0, 0.08]),
                  rcm_deviation=rcm, truth=truth, mode="holding", target=Target.RIGHT,
                  dominance=0.5, z_star=CONFIG.z_star_m, command=np.asarray(command, float),
                  estimates=np.zeros(8))


def test_zone_presence_and_corrections_of_a_known_sequence():
    # 10 samples at 1 s: A A C C B A (lost) B A A -> image: one violation at t=2 corrected at
    # t=5 (3 s); the lost sample is not counted in the presence.
    fr = [0.1, 0.2, 0.8, 0.9, 0.5, 0.3, None, 0.45, 0.2, 0.1]
    log = RunLog(samples=[sample(float(i), point(f if f is not None else 0.0), f is not None)
                          for i, f in enumerate(fr)])
    report = compute_report(log, CONFIG, speed_limit=0.02, rcm_bound=0.001)
    zp = report["zone_presence"]["image"]
    assert zp == pytest.approx({"A": 5 / 9, "B": 2 / 9, "C": 2 / 9})
    assert report["correction_times_s"]["image"] == [3.0]
    assert report["violations"] == 1 and report["violations_by_group"] == {"image": 1,
                                                                           "depth": 0}
    assert report["time_lost_s"] == pytest.approx(1.0)
    assert report["zone_presence"]["depth"] == {"A": 1.0, "B": 0.0, "C": 0.0}


def test_depth_violation_and_an_uncorrected_one():
    errors = [0.0, 0.06, 0.06, 0.02, 0.0, -0.07, -0.07]   # A C C A A C C
    log = RunLog(samples=[sample(0.5 * i, point(0.1, e)) for i, e in enumerate(errors)])
    report = compute_report(log, CONFIG, 0.02, 0.001)
    assert report["correction_times_s"]["depth"] == [1.0]
    assert report["violations_by_group"]["depth"] == 2
    assert report["uncorrected_violations"]["depth"] == 1


def test_corrections_need_a_transition_into_c():
    times = np.arange(5.0)
    # Starting in C counts as entering it; staying in C is one violation.
    done, started = corrections(times, [Zone.C, Zone.C, Zone.B, Zone.A, Zone.A])
    assert done == [3.0] and started == 1
    assert zone_presence([None, None]) == {"A": 0.0, "B": 0.0, "C": 0.0}


def test_speed_rcm_and_nan_are_safety_violations():
    xs = [0.0, 0.001, 0.002, 0.010, 0.011, 0.012, 0.013]  # 8 mm in 0.1 s: 8 cm/s once
    samples = [sample(0.1 * i, point(0.1), tip_x=x) for i, x in enumerate(xs)]
    samples[5].rcm_deviation = 0.002
    samples[6].command = np.array([np.nan, 0.0, 0.0])
    report = compute_report(RunLog(samples=samples), CONFIG, 0.02, 0.001)
    assert report["max_tip_speed_m_s"] == pytest.approx(0.08)
    assert report["max_rcm_deviation_m"] == pytest.approx(0.002)
    assert report["safety_violations"] == 2  # the speed at 0.3 s; RCM + NaN at 0.5-0.6 s


def test_localization_against_the_truth_at_capture():
    log = RunLog(samples=[sample(0.0, point(0.1)), sample(1.0, point(0.1))])
    log.truth_at_capture[0.0] = [("right", (100.0, 100.0)), ("right", (110.0, 100.0))]
    # One tip right, one far off (a false positive and a miss).
    log.measurements.append(MeasurementRecord(0.34, 0.0, 0, "ok",
                                              [("right", (101.0, 99.0)),
                                               ("right", (300.0, 200.0))], (270, 480)))
    loc = compute_report(log, CONFIG, 0.02, 0.001)["localization"]
    assert (loc["tp"], loc["fp"], loc["fn"]) == (1, 1, 1)
    assert loc["precision"] == 0.5 and loc["recall"] == 0.5


def test_report_needs_samples():
    with pytest.raises(ValueError, match="fewer than two samples"):
        compute_report(RunLog(samples=[sample(0.0, point(0.1))]), CONFIG, 0.02, 0.001)


def test_belief_against_truth_counts_unconfirmed_corrections_and_estimate_errors():
    """Issue 28: a correction the truth does not call for (the estimate left zone C while
    the tracked tip stayed in A) counts as false; one the truth confirms does not; the
    estimate's error, the scope's path and the measured outliers are measured."""
    from endo_drake.report import belief_report
    fr = [0.1] * 5 + [0.8, 0.9, 0.3, 0.1, 0.1]  # truth: A for 5 s, then C at t = 5-6
    samples = []
    for i, f in enumerate(fr):
        s = sample(float(i), point(f), tip_x=0.002 * i if i < 4 else 0.006)
        est = point(f, depth_error=0.004)  # the EKF 4 mm deeper than the truth
        s.estimates = TIP_ESTIMATES.pack(s_left=np.zeros(3), age_left=1e9, s_right=est,
                                         age_right=0.1)
        s.tracked_s = est  # the supervisor's tracked point: the right tool's estimate
        samples.append(s)
    log = RunLog(samples=samples, measurements=[
        MeasurementRecord(1.0, 0.9, 1, "ok", [("right", (100.0, 100.0))], (480, 640)),
        MeasurementRecord(2.0, 1.9, 2, "ok", [("right", (150.0, 100.0))], (480, 640))],
        truth_at_capture={0.9: [("right", (104.0, 100.0))], 1.9: [("right", (104.0, 100.0))]})
    transitions = [(2.0, "image zone C entered"), (5.2, "image zone C entered"),
                   (3.0, "depth zone C entered"), (8.0, "zone A reached")]
    b = belief_report(log, CONFIG, transitions, intrinsics=(500.0, 500.0, 320.0, 240.0))
    assert b["false_corrections"] == {"image": 1, "depth": 1}
    assert b["estimate_error"]["depth_mm_median"] == pytest.approx(4.0)
    assert b["estimate_error"]["samples"] == 10
    # the same image direction 4 mm deeper: the projection moves by at most a pixel or so
    assert b["estimate_error"]["image_px_median"] < 5.0
    assert b["scope_path_m"] == pytest.approx(0.006)
    assert b["scope_motion_s"] == pytest.approx(3.0)  # moving 2 mm/s for 3 s, then still
    assert b["measurement_outliers"]["share"] == pytest.approx(0.5)  # 46 px off, 4 px off


def test_the_estimate_error_is_of_the_point_the_supervisor_acts_on():
    """estimate_error scores the supervisor's tracked point (Sample.tracked_s), not the EKF's
    predictions: a sample where the supervisor had none (stale: the EKF still predicts, 5 cm
    off) is left out of the errors and counted, with its interval, as unestimated time."""
    from endo_drake.report import belief_report
    samples = []
    for i in range(10):
        s = sample(float(i), point(0.1))
        far = point(0.1, depth_error=0.05)  # the EKF's stale prediction, 5 cm off
        s.estimates = TIP_ESTIMATES.pack(s_left=np.zeros(3), age_left=1e9, s_right=far,
                                         age_right=0.1 if i < 8 else 5.0)
        s.tracked_s = point(0.1, depth_error=0.002) if i < 8 else None  # 2 mm off, then none
        samples.append(s)
    b = belief_report(RunLog(samples=samples), CONFIG)["estimate_error"]
    assert b["samples"] == 8 and b["depth_mm_p95"] == pytest.approx(2.0)
    # samples 8 and 9, 1 s each (the last sample counted as time_in_view_s counts it)
    assert b["unestimated_s"] == pytest.approx(2.0)


def test_stereo_measurements_against_the_truth_in_3d():
    """measurement_outliers.share_3d: a measurement [u, v, d] triangulated more than 5 mm
    from the side's true tool point at capture is an outlier; measurement_rows puts each
    beside the truth projected the same way."""
    from endo_drake.report import MEASUREMENT_COLUMNS, belief_report, measurement_rows
    fx, fy, cx, cy, b = 500.0, 500.0, 320.0, 240.0, 0.004
    p = np.array([0.01, 0.0, 0.08])
    u, v, d = fx * p[0] / p[2] + cx, cy, b * fx / p[2]  # 25 px of disparity
    log = RunLog(samples=[sample(0.0, p), sample(1.0, p)], measurements=[
        MeasurementRecord(0.5, 0.1, 0, "ok", [("right", (u, v))], (480, 640),
                          [("right", (u, v, d))]),                  # exact
        MeasurementRecord(0.6, 0.2, 1, "ok", [("right", (u, v))], (480, 640),
                          [("right", (u, v, 20.0))]),                # 2 cm too deep
        MeasurementRecord(0.7, 0.3, 2, "ok", [("right", (u, v))], (480, 640),
                          [("right", (u, v, float("nan")))]),        # no stereo: not scored
        MeasurementRecord(0.8, 0.4, 3, "ok", [("left", (u, v))], (480, 640),
                          [("left", (u, v, d))])],                   # left out of view
        points_at_capture={0.1: {"right": p}, 0.2: {"right": p}, 0.3: {"right": p},
                           0.4: {}})
    o = belief_report(log, CONFIG, (), (fx, fy, cx, cy), baseline_m=b)["measurement_outliers"]
    assert o["stereo_measurements"] == 2 and o["share_3d"] == pytest.approx(0.5)
    assert o["depth_mm_median"] == pytest.approx(10.0)  # 0 and 20 mm
    assert belief_report(log, CONFIG, (), (fx, fy, cx, cy))["measurement_outliers"][
        "share_3d"] is None  # no baseline: no 3D
    rows = measurement_rows(log, fx, fy, cx, cy, b)
    assert len(rows) == 4 and len(rows[0]) == len(MEASUREMENT_COLUMNS)
    assert rows[0][8:11] == pytest.approx((u, v, d)) and rows[1][7] == 20.0
    assert np.isnan(rows[3][8])  # the left tool was not in view


def test_closed_jaws_are_one_tip_in_the_measurements_as_in_the_truth():
    """localization_counts merges each side's measured tips closer than the log's merge_px
    (the truth's closed-jaws rule): two found jaw tips of one instrument 10 px apart
    against their one merged true tip are one correct tip, not one right and one false; tips
    of the two sides are never merged."""
    from endo_drake.report import localization_counts
    measured = [("left", (100.0, 100.0)), ("left", (110.0, 100.0)), ("right", (112.0, 102.0))]
    truth = [("left", (105.0, 100.0)), ("right", (112.0, 102.0))]
    records = [MeasurementRecord(1.0, 0.9, 1, "ok", measured, (480, 640))]
    merged = localization_counts(RunLog(measurements=records, truth_at_capture={0.9: truth},
                                        merge_px=16.0))
    assert (merged.tp, merged.fp, merged.fn) == (2, 0, 0)
    apart = localization_counts(RunLog(measurements=records, truth_at_capture={0.9: truth}))
    assert (apart.tp, apart.fp, apart.fn) == (2, 1, 0)
