"""The fault library (faults.py) and its injection into the closed loop (issue 29)."""

import numpy as np
import pytest

from endo_drake.faults import (
    FAULTS,
    HAND_MAX_FORCE_N,
    IMAGE_FAULTS,
    Fault,
    FaultSchedule,
    apply_image_fault,
    frame_dropped,
    frame_lag,
    hand_force,
    hand_target,
    names_for,
    random_schedule,
)


def frame(h=60, w=80):
    rng = np.random.default_rng(0)
    return rng.integers(20, 200, (h, w, 4), dtype=np.uint8)


def test_a_schedule_has_its_faults_one_after_the_other_with_room_to_recover():
    rng = np.random.default_rng(4)
    s = random_schedule(rng, list(FAULTS), 60.0)
    assert len(s.faults) >= 5
    assert all(f.name != "fast_move_out_of_view" for f in s.faults)  # the surgeon's own
    for a, b in zip(s.faults[:-1], s.faults[1:], strict=True):
        assert b.start_s >= a.end_s + 3.0
    for f in s.faults:
        lo, hi = FAULTS[f.name].duration_s
        assert lo <= f.duration_s <= hi and f.start_s >= 2.0
        assert f.end_s + FAULTS[f.name].recovery_s <= 60.0
    assert random_schedule(np.random.default_rng(4), list(FAULTS), 60.0) == s  # seeded
    assert len(random_schedule(rng, ["black_frames"], 60.0, count=2).faults) == 2
    with pytest.raises(ValueError, match="unknown fault 'x'"):
        random_schedule(rng, ["x"], 60.0)
    with pytest.raises(ValueError, match="unknown fault"):
        Fault("nope", 1.0, 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        Fault("black_frames", -1.0, 1.0)


def test_the_schedule_says_which_fault_is_active_when():
    s = FaultSchedule((Fault("black_frames", 1.0, 0.5), Fault("scope_grabbed", 1.2, 2.0)))
    assert s.active(1.1, "image").name == "black_frames"
    assert s.active(1.5, "image") is None and s.active(1.5, "hand").name == "scope_grabbed"
    assert s.active(0.9, "hand") is None
    assert [f.name for f in s.of_kind("hand")] == ["scope_grabbed"]


def test_image_faults_change_the_pixels_as_named():
    img = frame()
    assert not apply_image_fault(Fault("black_frames", 0, 1), img)[..., :3].any()
    assert (apply_image_fault(Fault("saturated_frames", 0, 1), img)[..., :3] == 255).all()
    smoke = apply_image_fault(Fault("smoke", 0, 1, seed=2), img)
    assert smoke[..., :3].std() < 0.5 * img[..., :3].std()  # contrast washed out
    blood = apply_image_fault(Fault("blood_occlusion", 0, 1, seed=2), img)
    red = (blood[..., 0] == 110) & (blood[..., 1] == 8)
    assert 0.02 < red.mean() < 0.5
    smear = apply_image_fault(Fault("lens_smear", 0, 1, seed=2), img)
    changed = (smear != img).any(axis=2)
    assert 0.02 < changed.mean() < 0.5
    for f in IMAGE_FAULTS:  # alpha kept, input untouched
        out = apply_image_fault(Fault(f, 0, 1), img)
        assert out.shape == img.shape and (out[..., 3] == img[..., 3]).all()
    assert (frame() == img).all()


def test_drops_bursts_lose_every_frame_rates_about_half():
    burst, rate = Fault("camera_drop_burst", 0, 1), Fault("measurement_loss_rate", 0, 10, 3)
    assert frame_dropped(burst, 0.5) and not frame_dropped(None, 0.5)
    times = np.arange(0, 10, 1 / 9)
    lost = [frame_dropped(rate, t) for t in times]
    assert 0.3 < np.mean(lost) < 0.7
    assert lost == [frame_dropped(rate, t) for t in times]  # reproducible
    assert not frame_dropped(Fault("smoke", 0, 1), 0.5)


def test_a_hand_moves_the_view_only_while_it_holds_the_scope():
    grab = Fault("scope_grabbed", 1.0, 2.0, seed=5)
    p = np.array([0.01, 0.0, 0.08])
    shaft = p / np.linalg.norm(p)
    target = hand_target(grab, p)
    assert np.linalg.norm(target) == pytest.approx(np.linalg.norm(p))  # same insertion
    angle = np.degrees(np.arccos(target @ p / np.linalg.norm(p) ** 2))
    assert 4.0 <= angle <= 10.0
    f = hand_force(grab, 1.5, p, shaft, target)
    assert 0.0 < np.linalg.norm(f) <= HAND_MAX_FORCE_N + 1e-9
    assert f @ (target - p) > 0.99 * np.linalg.norm(f) * np.linalg.norm(target - p)
    near = target - 0.001 * (target - p) / np.linalg.norm(target - p)  # 1 mm short: 2 N
    assert np.linalg.norm(hand_force(grab, 1.5, near, shaft, target)) == pytest.approx(2.0)
    assert np.allclose(hand_force(grab, 3.5, p, shaft, target), 0)  # after it let go
    assert np.allclose(hand_force(None, 1.5, p, shaft, target), 0)
    bump = hand_force(Fault("force_bump", 0.0, 0.1, seed=1), 0.05, p, shaft)
    assert 2.0 <= np.linalg.norm(bump) <= 6.0 and abs(bump @ shaft) < 1e-9


def test_which_faults_a_loop_can_take():
    assert "black_frames" not in names_for("arm", "oracle-2d")
    assert "scope_grabbed" not in names_for("ideal", "oracle-2d")
    assert set(names_for("arm", None, hardware=True)) == set(FAULTS)
    with pytest.raises(ValueError, match="unknown fault"):
        names_for("arm", None, ["smok"])


def test_link_faults_change_the_messages_as_named():
    from endo_drake.faults import FUTURE_US, link_message
    v = np.arange(4.0)
    s = FaultSchedule((Fault("status_loss_burst", 1.0, 0.5), Fault("malformed_status", 2.0, 0.1),
                       Fault("out_of_order_status", 3.0, 0.01), Fault("driver_restart", 4.0, 0.2),
                       Fault("command_loss_burst", 5.0, 0.5)))
    assert link_message(s, "status", 0.5, 500_000, v)[0] == 500_000  # no fault: unchanged
    assert link_message(s, "status", 1.2, 1_200_000, v)[0] == 1_000_000  # stale: not newer
    stamp, bad = link_message(s, "status", 2.05, 2_050_000, v)
    assert stamp == 2_050_000 and np.isnan(bad[0]) and (bad[1:] == v[1:]).all()
    assert link_message(s, "status", 3.005, 3_005_000, v)[0] == 3_005_000 + FUTURE_US
    assert link_message(s, "status", 4.1, 4_100_000, v)[0] == 4_000_000  # silent
    assert link_message(s, "status", 4.3, 4_300_000, v)[0] == 100_001  # its clock restarted
    assert link_message(s, "command", 4.3, 4_300_000, v)[0] == 4_300_000  # not the station's
    assert link_message(s, "command", 5.2, 5_200_000, v)[0] == 5_000_000
    assert link_message(s, "status", 5.2, 5_200_000, v)[0] == 1_000_001  # still restarted
    assert (v == np.arange(4.0)).all()


def test_link_faults_need_the_hardware_loop():
    assert "driver_restart" not in names_for("arm", "oracle-2d")
    assert "driver_restart" in names_for("arm", "oracle-2d", hardware=True)


def test_jitter_makes_frames_one_or_two_periods_late_reproducibly():
    jitter = Fault("image_delay_jitter", 0, 10, 5)
    times = np.arange(0, 10, 1 / 9)
    lags = [frame_lag(jitter, t) for t in times]
    assert set(lags) == {1, 2} and lags == [frame_lag(jitter, t) for t in times]
    assert frame_lag(None, 1.0) == 0 and frame_lag(Fault("smoke", 0, 1), 0.5) == 0


def test_jittered_measurements_reach_the_ekf_one_or_two_periods_late():
    """image_delay_jitter between the localizer and the EKF: while it lasts, the EKF gets
    the measurement of the frame 1 or 2 periods before the one due (its own capture time and
    frame), never an older frame after a newer one; before and after it, the one due."""
    from pydrake.common.value import AbstractValue
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, LeafSystem

    from endo_drake.measurement import TipMeasurements
    from endo_drake.systems.fault_injection import MeasurementFaults

    period, offset = 1 / 9, 0.05

    class Frames(LeafSystem):  # frame k (captured at k T) is the one due from k T + offset
        def __init__(self):
            super().__init__()
            self.DeclareAbstractOutputPort(
                "m", lambda: AbstractValue.Make(TipMeasurements()),
                lambda c, o: o.set_value(TipMeasurements(
                    (k := int((c.get_time() - offset + 1e-9) // period)) * period, k)))

    class Received(LeafSystem):
        def __init__(self):
            super().__init__()
            self.got = []  # (the frame due, the frame received) at each EKF time
            self._m = self.DeclareAbstractInputPort("m", AbstractValue.Make(TipMeasurements()))
            self.DeclarePeriodicPublishEvent(period, offset, lambda c: self.got.append((
                int((c.get_time() - offset + 1e-9) // period), self._m.Eval(c).frame)))

    builder = DiagramBuilder()
    frames = builder.AddSystem(Frames())
    jitter = builder.AddSystem(MeasurementFaults(FaultSchedule((Fault(
        "image_delay_jitter", 1.0, 2.0, 7),)), period, offset))
    received = builder.AddSystem(Received())
    builder.Connect(frames.get_output_port(), jitter.get_input_port())
    builder.Connect(jitter.get_output_port(), received.get_input_port())
    Simulator(builder.Build()).AdvanceTo(4.0)
    lags = {due: due - got for due, got in received.got if due >= 0 and got >= 0}
    during = [lag for due, lag in lags.items() if 1.0 < due * period < 3.0]
    assert set(during) == {1, 2}  # the others overtaken: lost (no frame)
    assert len(during) >= 10
    assert all(lag == 0 for due, lag in lags.items() if not 1.0 <= due * period < 3.0)
    frames_received = [got for _, got in received.got if got >= 0]
    assert frames_received == sorted(frames_received)  # never back in time
