"""The tip EKF: models, Jacobians, accuracy against raw triangulation, gaps, bad data."""

import numpy as np
import pytest
from scipy.linalg import expm

from endo_drake.analysis import ekf_accuracy
from endo_drake.estimation import EKFNoise, TipEKF, project, triangulate
from endo_drake.kinematics import skew

FX, FY, CX, CY, B = ekf_accuracy.TIPCAM
DT = 1.0 / 9.0


def make(**kwargs) -> TipEKF:
    return TipEKF(FX, FY, CX, CY, B, DT, **kwargs)


def test_projection_and_triangulation_are_inverse():
    s = np.array([0.012, -0.007, 0.08])
    z = project(s, FX, FY, CX, CY, B)
    assert np.isclose(z[2], B * FX / 0.08)  # 28 px at 8 cm: "a few tens of pixels"
    np.testing.assert_allclose(triangulate(z, FX, FY, CX, CY, B), s)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    ekf = make()
    h = 1e-7
    for _ in range(20):
        x = np.concatenate([[rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03),
                             rng.uniform(0.04, 0.15)], rng.uniform(-0.03, 0.03, 3)])
        twist = rng.uniform(-0.05, 0.05, 6) * [1, 1, 1, 10, 10, 10]
        R_ci = expm(skew(rng.uniform(-2, 2, 3)))
        F_fd = np.column_stack([(ekf.transition(x + h * e, twist, R_ci)
                                 - ekf.transition(x - h * e, twist, R_ci)) / (2 * h)
                                for e in np.eye(6)])
        np.testing.assert_allclose(ekf.transition_jacobian(twist, R_ci), F_fd, atol=1e-7)
        H_fd = np.column_stack([(ekf.observe(x + h * e) - ekf.observe(x - h * e)) / (2 * h)
                                for e in np.eye(6)])
        np.testing.assert_allclose(ekf.observation_jacobian(x), H_fd, rtol=1e-6, atol=1e-3)


def test_transition_is_the_papers_model():
    ekf = make(decay=0.9)
    x = np.array([0.01, 0.02, 0.08, 0.01, 0.0, -0.02])
    twist = np.array([0.001, -0.002, 0.003, 0.1, -0.2, 0.3])
    R_ci = expm(skew([0.1, 0.2, -0.3]))
    L3 = np.hstack([-np.eye(3), skew(x[:3])])
    expected = np.concatenate([x[:3] + DT * (R_ci @ x[3:] + L3 @ twist), 0.9 * x[3:]])
    np.testing.assert_allclose(ekf.transition(x, twist, R_ci), expected)
    assert np.isclose(make().decay, np.exp(-DT / 2.0))  # default: 2 s velocity time constant


def test_first_measurement_initializes_by_triangulation():
    ekf = make()
    assert ekf.stale and not ekf.initialized
    z = project([0.01, 0.0, 0.09], FX, FY, CX, CY, B)
    result = ekf.update(z)
    assert result.accepted and result.reason == "initialized"
    np.testing.assert_allclose(ekf.position, [0.01, 0.0, 0.09])
    np.testing.assert_allclose(ekf.velocity, 0.0)
    assert ekf.time_since_update == 0.0 and not ekf.stale
    P = ekf.covariance
    np.testing.assert_allclose(P, P.T)
    assert np.sqrt(P[2, 2]) > 5 * np.sqrt(P[0, 0])  # depth is the uncertain direction


def test_depth_error_at_least_halved_for_a_tip_moving_at_1_cm_per_s():
    motion = ekf_accuracy.motions()[0]  # across the view at 8 cm, about 0.9 cm/s
    assert 0.008 < motion.speed_m_s < 0.011
    errors = ekf_accuracy.pooled_errors(motion, seeds=4, duration_s=60.0)
    assert errors["raw_depth_rms_m"] > 1e-3  # 0.5 px of disparity noise: about 1.4 mm
    assert errors["ratio"] >= 2.0
    assert errors["ekf_image_rms_px"] <= errors["raw_image_rms_px"]
    assert errors["gated"] == 0


@pytest.mark.parametrize("motion", ekf_accuracy.motions(), ids=lambda m: m.name)
def test_filter_never_worse_than_triangulation_in_depth(motion):
    r = ekf_accuracy.run_motion(motion, seed=1, duration_s=30.0)
    assert r["ekf_depth_rms_m"] < r["raw_depth_rms_m"]
    assert r["ekf_image_rms_px"] < 1.5  # the image position is not dragged behind


def test_one_second_gap_stays_bounded():
    for speed, bound in ((0.01, 0.005), (0.02, 0.016)):
        g = ekf_accuracy.gap_error(speed, gap_s=1.0)
        # Dead reckoning beats holding the last estimate and stays within the bound ...
        assert g["dead_reckoning_error_m"] < bound
        assert g["dead_reckoning_error_m"] < 0.7 * g["hold_error_m"]
        # ... the estimate is not yet stale at 1 s and the next measurement is accepted.
        assert not g["stale_at_end_of_gap"]
        assert g["first_measurement_after_gap"] == "updated"


def test_stale_after_max_gap_and_reinitialized_by_the_next_measurement():
    ekf = make(max_gap=1.0)
    ekf.update(project([0.0, 0.0, 0.08], FX, FY, CX, CY, B))
    for _ in range(9):
        ekf.predict()
    assert not ekf.stale and np.isclose(ekf.time_since_update, 1.0)
    ekf.predict()
    assert ekf.stale
    result = ekf.update(project([0.03, 0.0, 0.08], FX, FY, CX, CY, B))  # far away: no gate
    assert result.reason == "reinitialized" and not ekf.stale
    np.testing.assert_allclose(ekf.position, [0.03, 0.0, 0.08])


def test_moving_camera_prediction_follows_the_apparent_motion():
    """A fixed tip, a camera moving with a known twist: predict() alone tracks the tip."""
    p_world = np.array([0.015, -0.01, 0.08])  # in the camera's frame at t = 0
    twist = np.array([0.01, 0.005, -0.01, 0.05, -0.1, 0.15])  # [v; w] of {c} in {c}
    hat = np.zeros((4, 4))
    hat[:3, :3], hat[:3, 3] = skew(twist[3:]), twist[:3]

    def truth(t):  # the fixed point seen from the camera at time t
        X_C0C = expm(hat * t)
        return (np.linalg.inv(X_C0C) @ np.append(p_world, 1.0))[:3]

    ekf = make()
    ekf.update(project(p_world, FX, FY, CX, CY, B))
    n = 9  # one second at 9 Hz
    for k in range(1, n + 1):
        R_ci = expm(hat * k * DT)[:3, :3].T  # {i} = the camera's frame at t = 0
        ekf.predict(twist, R_ci)
    apparent = np.linalg.norm(truth(n * DT) - p_world)
    assert apparent > 0.01  # the tip moved more than 1 cm in the image's frame
    assert np.linalg.norm(ekf.position - truth(n * DT)) < 0.1 * apparent
    # Without the twist the prediction would not move at all.
    still = make()
    still.update(project(p_world, FX, FY, CX, CY, B))
    for _ in range(n):
        still.predict()
    np.testing.assert_allclose(still.position, p_world)


def test_moving_camera_with_measurements_keeps_the_tip_still_in_the_incision_frame():
    rng = np.random.default_rng(5)
    p_world = np.array([0.0, 0.01, 0.09])
    twist = np.array([0.005, 0.0, 0.0, 0.0, 0.05, 0.0])
    hat = np.zeros((4, 4))
    hat[:3, :3], hat[:3, 3] = skew(twist[3:]), twist[:3]
    ekf = make()
    for k in range(90):
        X = expm(hat * k * DT)
        s = (np.linalg.inv(X) @ np.append(p_world, 1.0))[:3]
        if k:
            ekf.predict(twist, X[:3, :3].T)
        ekf.update(project(s, FX, FY, CX, CY, B) + rng.normal(0, 0.5, 3))
    assert np.linalg.norm(ekf.velocity) < 0.003  # the camera's motion explains the images
    assert np.linalg.norm(ekf.position - s) < 0.002


@pytest.mark.parametrize(("z", "reason"), [
    ([np.nan, 500.0, 28.0], "non-finite"),
    ([np.inf, 500.0, 28.0], "non-finite"),
    ([960.0, 540.0], "non-finite"),
    ([960.0, 540.0, 0.0], "non-positive disparity"),
    ([960.0, 540.0, -3.0], "non-positive disparity"),
])
def test_bad_measurements_are_rejected_and_counted(z, reason):
    ekf = make()
    ekf.update(project([0.0, 0.0, 0.08], FX, FY, CX, CY, B))
    before = ekf.position
    result = ekf.update(z)
    assert not result.accepted and result.reason == reason
    assert ekf.counts[reason] == 1
    np.testing.assert_allclose(ekf.position, before)


def settled_on(s: np.ndarray, steps: int) -> TipEKF:
    """A filter that has measured a still tip at s for `steps` steps."""
    ekf = make()
    for k in range(steps):
        if k:
            ekf.predict()
        ekf.update(project(s, FX, FY, CX, CY, B))
    return ekf


def test_gate_rejects_an_outlier_and_a_persistent_jump_reinitializes():
    s = np.array([0.0, 0.0, 0.08])
    ekf = settled_on(s, 20)
    far = project(s + np.array([0.03, 0.0, 0.0]), FX, FY, CX, CY, B)  # 3 cm away: another tip
    first = ekf.update(far)
    assert not first.accepted and first.reason == "gate" and first.mahalanobis_sq > ekf.gate
    np.testing.assert_allclose(ekf.position, s, atol=1e-6)
    assert ekf.update(far).reason == "gate"
    third = ekf.update(far)  # three in a row: the tip really is there
    assert third.accepted and third.reason == "reinitialized"
    np.testing.assert_allclose(ekf.position, s + np.array([0.03, 0.0, 0.0]), atol=1e-9)
    assert ekf.counts["gate"] == 3 and ekf.counts["reinitialized"] == 1
    assert ekf.accepted_since_start == 1  # a restarted track is young again


def test_a_track_counts_its_measurements_since_it_started():
    s = np.array([0.0, 0.0, 0.08])
    ekf = make()
    assert ekf.accepted_since_start == 0
    z = project(s, FX, FY, CX, CY, B)
    ekf.update(z)
    assert ekf.accepted_since_start == 1
    for _ in range(4):
        ekf.predict()
        ekf.update(z)
    assert ekf.accepted_since_start == 5
    ekf.predict()
    assert not ekf.update(project(s + [0.03, 0, 0], FX, FY, CX, CY, B)).accepted
    assert ekf.accepted_since_start == 5  # a rejected measurement does not count
    for _ in range(12):  # a gap past max_gap: the next measurement restarts the track
        ekf.predict()
    assert ekf.update(z).reason == "reinitialized" and ekf.accepted_since_start == 1


def test_abrupt_start_is_a_maneuver_not_an_outlier():
    s = np.array([0.0, 0.0, 0.08])
    ekf = settled_on(s, 30)
    ekf.predict()
    moved = s + np.array([0.02 * DT, 0.0, 0.0])  # starts at 2 cm/s
    result = ekf.update(project(moved, FX, FY, CX, CY, B))
    assert result.accepted and ekf.counts["maneuver"] == 1


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"decay": 1.5}, "decay"),
    ({"max_gap": 0.0}, "max_gap"),
    ({"gate": -1.0}, "gate"),
])
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make(**kwargs)
    with pytest.raises(ValueError, match="pixel_px"):
        EKFNoise(pixel_px=0.0)


def test_a_copy_filters_on_its_own():
    """Drake deep-copies the filters (abstract state) at every update: a copy's predictions
    and updates change nothing of the original, and give what the original would."""
    import copy

    ekf = make()
    ekf.update(project(np.array([0.01, 0.0, 0.08]), FX, FY, CX, CY, B))
    twin = copy.deepcopy(ekf)
    x, P, counts = ekf.x.copy(), ekf.P.copy(), dict(ekf.counts)
    z = project(np.array([0.0105, 0.0002, 0.079]), FX, FY, CX, CY, B)
    twin.predict(np.array([0.001, 0.0, 0.0, 0.0, 0.02, 0.0]))
    twin.update(z)
    twin.x[0] += 1.0  # in place, too
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    assert ekf.counts == counts and twin.counts["accepted"] == counts["accepted"] + 1
    ekf.predict(np.array([0.001, 0.0, 0.0, 0.0, 0.02, 0.0]))
    ekf.update(z)
    np.testing.assert_array_equal(ekf.P, twin.P)


def _moving_tip(t: float) -> np.ndarray:
    return np.array([0.01 + 0.02 * t, -0.005, 0.08])  # 2 cm/s across the view


def test_a_delayed_measurement_is_the_measurement_at_its_capture_predicted_forward():
    """update(z, lag_steps=k) after k predictions equals taking z at its capture and then
    the same k predictions (the camera's motion over them included)."""
    twists = [np.array([0.002, -0.001, 0.003, 0.02, -0.05, 0.1]) * (j + 1) for j in range(3)]
    rotations = [expm(skew([0.0, 0.01 * j, 0.02])) for j in range(3)]
    z0, z1 = (project(_moving_tip(t), FX, FY, CX, CY, B) for t in (0.0, DT))
    delayed, at_capture = make(max_lag_steps=5), make(max_lag_steps=5)
    delayed.update(z0)
    at_capture.update(z0)
    for j, (twist, R) in enumerate(zip(twists, rotations, strict=True)):
        delayed.predict(twist, R)
        at_capture.predict(twist, R)
        if j == 0:
            at_capture.update(z1)  # captured after the first step
    assert delayed.update(z1, lag_steps=2).accepted
    np.testing.assert_allclose(delayed.x, at_capture.x, atol=1e-12)
    np.testing.assert_allclose(delayed.P, at_capture.P, atol=1e-15)
    assert delayed.counts["delayed"] == 1 and delayed.time_since_update == 0.0


def test_delay_compensation_removes_the_lag_of_a_moving_tip():
    """Exact measurements three steps (333 ms) late of a tip circling at 1.9 cm/s: taken as
    of their arrival the estimate trails the tip by more than those steps' 6.3 mm (median,
    after 3 s); corrected at their capture and predicted forward, by half of that or less."""
    lag, w = 3, 2 * np.pi * 0.2

    def tip(t):
        return np.array([0.015 * np.cos(w * t), 0.015 * np.sin(w * t),
                         0.08 + 0.01 * np.sin(w * t)])

    errors = {}
    for keep in (0, 10):
        ekf = make(max_lag_steps=keep)
        e = []
        for k in range(lag, 150):
            ekf.predict()
            ekf.update(project(tip((k - lag) * DT), FX, FY, CX, CY, B), lag_steps=lag)
            e.append(np.linalg.norm(ekf.position - tip(k * DT)))
        errors[keep] = float(np.median(e[27:]))
    assert errors[0] > 0.0063
    assert errors[10] < 0.55 * errors[0]


def test_delay_compensation_follows_the_camera_motion_since_the_capture():
    """A still tip, a camera turning: a measurement 3 steps old, initializing the filter, is
    carried to now by the camera's recorded motion (taken as of now it would be off by the
    apparent motion)."""
    p_world = np.array([0.01, 0.0, 0.09])
    twist = np.array([0.01, 0.0, 0.0, 0.0, 0.2, 0.0])
    hat = np.zeros((4, 4))
    hat[:3, :3], hat[:3, 3] = skew(twist[3:]), twist[:3]

    def seen(k):  # the still point in the camera's frame after k steps
        return (np.linalg.inv(expm(hat * k * DT)) @ np.append(p_world, 1.0))[:3]

    compensated, plain = make(max_lag_steps=4), make()
    for k in range(1, 4):
        R_ci = expm(hat * k * DT)[:3, :3].T
        compensated.predict(twist, R_ci)
        plain.predict(twist, R_ci)
    z = project(seen(0), FX, FY, CX, CY, B)
    assert compensated.update(z, lag_steps=3).reason == "initialized"
    plain.update(z, lag_steps=3)  # keeps no steps: taken as of now
    apparent = np.linalg.norm(seen(3) - seen(0))
    assert apparent > 0.005
    assert np.linalg.norm(compensated.position - seen(3)) < 0.05 * apparent
    np.testing.assert_allclose(plain.position, seen(0))


def test_a_rejected_delayed_measurement_leaves_the_estimate_as_it_was():
    ekf = make(max_lag_steps=4)
    ekf.update(project([0.0, 0.0, 0.08], FX, FY, CX, CY, B))
    for _ in range(3):
        ekf.predict()
    x, P = ekf.x.copy(), ekf.P.copy()
    result = ekf.update(project([0.03, 0.02, 0.05], FX, FY, CX, CY, B), lag_steps=3)
    assert not result.accepted and result.reason == "gate"
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    assert np.isclose(ekf.time_since_update, 3 * DT)


def test_a_copy_keeps_its_own_past_steps():
    import copy

    ekf = make(max_lag_steps=4)
    ekf.update(project(_moving_tip(0.0), FX, FY, CX, CY, B))
    for _ in range(3):
        ekf.predict()
    twin = copy.deepcopy(ekf)
    twin.update(project(_moving_tip(DT), FX, FY, CX, CY, B), lag_steps=2)
    assert twin._history is not ekf._history
    z = project(_moving_tip(DT), FX, FY, CX, CY, B)
    ekf.update(z, lag_steps=2)
    np.testing.assert_array_equal(ekf.x, twin.x)


@pytest.mark.parametrize("steps", [-1, 1.5, 10_000])
def test_bad_lag_steps(steps):
    with pytest.raises(ValueError, match="max_lag_steps"):
        make(max_lag_steps=steps)


def test_the_estimator_takes_each_frame_at_its_capture_time():
    """EstimatorState.step with the frame's age: a filter that keeps its steps corrects the
    state of the capture; an age the filters cannot place (in the future, older than the
    steps kept, not finite) is taken as of now and counted."""
    from endo_drake.estimation import EstimatorState

    def run(age_s, keep=10):
        est = EstimatorState({"right": make(max_lag_steps=keep)})
        for k in range(40):
            captured = max(k * DT - 3 * DT, 0.0)
            est.step(np.zeros(6), None, k,
                     {"right": project(_moving_tip(captured), FX, FY, CX, CY, B)}, age_s)
        return est

    delayed = run(3 * DT)
    assert delayed.filters["right"].counts["delayed"] > 30
    assert delayed.counts["age out of range"] == 0
    plain = run(3 * DT, keep=0)
    assert plain.filters["right"].counts["delayed"] == 0
    assert plain.counts["age out of range"] == 0
    truth = _moving_tip(39 * DT)
    assert (np.linalg.norm(delayed.filters["right"].position - truth)
            < np.linalg.norm(plain.filters["right"].position - truth))
    for bad in (-1.0, 5.0, float("nan"), float("inf")):
        est = run(bad)
        assert est.counts["age out of range"] == 40
        assert est.filters["right"].counts["delayed"] == 0
        assert est.counts["accepted"] == 40


def test_an_image_only_correction_moves_the_image_point_and_leaves_depth_to_the_model():
    """update_image: a tip without disparity corrects u, v of a running estimate (the
    projection moves to the measured point; the depth's variance is not reduced as a full
    measurement reduces it), is gated at 2 degrees of freedom, and cannot start, restart or
    keep a filter fresh; EstimatorState uses it only for a filter with image_updates."""
    from endo_drake.estimation import EstimatorState
    s = np.array([0.0, 0.0, 0.08])
    ekf = make(image_updates=True)
    first = ekf.update_image([CX, CY])
    assert not first.accepted and first.reason == "no disparity"
    assert not ekf.initialized and ekf.counts["no disparity"] == 1
    ekf.update(project(s, FX, FY, CX, CY, B))
    P_depth = ekf.P[2, 2]
    moved = project(s + [0.004, 0.0, 0.0], FX, FY, CX, CY, B)
    for _ in range(6):
        ekf.predict(np.zeros(6))
        assert ekf.update_image(moved[:2]).accepted
    u, v, _ = ekf.observe(ekf.x)
    assert abs(u - moved[0]) < 1.5 and abs(v - moved[1]) < 0.5
    # depth: only what the model's correlations carry (within its standard deviations), and
    # its variance not reduced as by measurements with disparity
    assert abs(ekf.position[2] - s[2]) < 3.0 * np.sqrt(ekf.P[2, 2])
    assert ekf.P[2, 2] > 0.5 * P_depth
    assert ekf.counts["image only"] == 6
    far = ekf.update_image([moved[0] + 400.0, moved[1]])
    assert not far.accepted and far.reason == "gate" and ekf.rejected_in_a_row == 0
    # the track's age and confirmations are its depth's: image points keep neither
    assert ekf.accepted_since_start == 1 and ekf.time_since_update == pytest.approx(6 * DT)
    for _ in range(4):
        ekf.predict(np.zeros(6))
        ekf.update_image(moved[:2])
    assert ekf.stale and ekf.update_image(moved[:2]).reason == "no disparity"
    # the estimator: a tip without disparity is counted, and used where the filter allows
    for updates, used in ((True, 1), (False, 0)):
        est = EstimatorState({"right": make(image_updates=updates)})
        est.step(np.zeros(6), None, 0, {"right": project(s, FX, FY, CX, CY, B)})
        est.step(np.zeros(6), None, 1, {"right": np.array([moved[0], moved[1], np.nan])})
        assert est.counts["no disparity"] == 1 and est.counts["image only"] == used
