"""Zone hysteresis, instructions, modes and the horizon controller, on a fake clock."""

import numpy as np
import pytest

from endo_drake.kinematics import EndoscopeModel
from endo_drake.supervision import (
    ChangeDominance,
    GoHome,
    HorizonController,
    Hysteresis,
    InstructionError,
    Mode,
    SetDominance,
    SetHorizon,
    SetZoom,
    StopTracking,
    Supervisor,
    SupervisorConfig,
    Target,
    TipObservation,
    TrackBetween,
    TrackTool,
    Zone,
    ZoomStep,
    accepted_phrases,
    depth_zone,
    horizon_angle,
    horizon_roll_rate,
    image_radius_fraction,
    image_radius_fraction_std,
    image_zone,
    parse_instruction,
    tracked_point,
    zone_seen,
)

RADIUS = np.tan(np.deg2rad(60.0))  # the default image radius, normalized units


def tip(fraction: float, z: float = 0.08, age: float = 0.0, angle: float = 0.0) -> TipObservation:
    """A tip seen at `fraction` of the image radius, at depth z."""
    r = fraction * RADIUS * z
    return TipObservation(np.array([r * np.cos(angle), r * np.sin(angle), z]), age)


# -- zones ---------------------------------------------------------------------------------------

def test_image_zones_follow_the_papers_radii():
    assert image_zone(0.0) is Zone.A and image_zone(0.4) is Zone.A
    assert image_zone(0.41) is Zone.B and image_zone(0.6) is Zone.B
    assert image_zone(0.61) is Zone.C and image_zone(1.5) is Zone.C
    assert image_zone(0.5, target_fraction=0.2, transition_fraction=0.2) is Zone.C


def test_image_radius_fraction_of_a_point():
    assert np.isclose(image_radius_fraction(tip(0.3).position, RADIUS), 0.3)
    assert np.isclose(image_radius_fraction(tip(0.7, angle=2.0).position, RADIUS), 0.7)
    assert image_radius_fraction([0.01, 0.0, -0.05], RADIUS) == np.inf  # behind the camera


def test_depth_zones_follow_the_papers_distances():
    assert depth_zone(0.0) is Zone.A and depth_zone(-0.03) is Zone.A
    assert depth_zone(0.031) is Zone.B and depth_zone(-0.05) is Zone.B
    assert depth_zone(0.051) is Zone.C and depth_zone(-0.2) is Zone.C


@pytest.mark.parametrize(("sequence", "expected"), [
    ([Zone.A, Zone.B, Zone.C], [False, False, True]),          # B -> C starts
    ([Zone.A, Zone.C], [False, True]),                         # A -> C (B skipped) starts
    ([Zone.C, Zone.C], [False, False]),                        # first seen in C: no crossing
    ([Zone.B, Zone.C, Zone.B, Zone.C], [False, True, True, True]),  # B keeps tracking
    ([Zone.B, Zone.C, Zone.A], [False, True, False]),          # A stops
    ([Zone.B, Zone.C, Zone.A, Zone.B], [False, True, False, False]),  # B after A: still held
    ([Zone.B, Zone.C, None, None, Zone.B], [False, True, True, True, True]),  # gaps keep state
])
def test_hysteresis_transitions(sequence, expected):
    h = Hysteresis()
    assert [h.step(z) for z in sequence] == expected


def test_hysteresis_request_starts_outside_a_only():
    h = Hysteresis()
    h.step(Zone.C)
    h.request()
    assert h.step(Zone.C) is True
    h.reset()
    h.request()
    assert h.step(Zone.B) is True
    h.reset()
    h.request()
    assert h.step(Zone.A) is False
    assert h.step(Zone.C) is True  # request spent; A -> C crossing


# -- instructions ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "instruction"), [
    ("focus on my right instrument", TrackTool(Target.RIGHT)),
    ("Track the left tool.", TrackTool(Target.LEFT)),
    ("follow the right hand", TrackTool(Target.RIGHT)),
    ("focus between the instruments", TrackBetween()),
    ("track both tools", TrackBetween()),
    ("dominance 70 % right", SetDominance(0.7)),
    ("dominance 70% left", SetDominance(0.3)),
    ("change dominance factor 10 % to the right", ChangeDominance(0.1)),
    ("change dominance 20% to the left", ChangeDominance(-0.2)),
    ("zoom in", ZoomStep(-1)),
    ("ZOOM OUT!", ZoomStep(+1)),
    ("zoom to 6 cm", SetZoom(0.06)),
    ("zoom to 75 mm", SetZoom(0.075)),
    ("stop tracking", StopTracking()),
    ("please go home", GoHome()),
    ("horizon off", SetHorizon(False)),
    ("keep the horizon level", SetHorizon(True)),
])
def test_phrases_parse_to_typed_instructions(text, instruction):
    assert parse_instruction(text) == instruction


def test_every_listed_phrase_parses():
    for phrase in accepted_phrases():
        parse_instruction(phrase)


def test_unknown_phrase_lists_the_accepted_ones():
    with pytest.raises(InstructionError) as info:
        parse_instruction("make the coffee")
    message = str(info.value)
    assert "make the coffee" in message
    assert all(p in message for p in accepted_phrases())
    with pytest.raises(InstructionError, match="between 0 and 100"):
        parse_instruction("dominance 150 % right")


def test_dominance_formula_and_between_fallback():
    s_l, s_r = np.array([-0.02, 0.0, 0.08]), np.array([0.02, 0.01, 0.1])
    s, source = tracked_point(Target.BETWEEN, s_l, s_r, 0.7)
    np.testing.assert_allclose(s, 0.3 * s_l + 0.7 * s_r)
    assert source == "between"
    assert tracked_point(Target.BETWEEN, None, s_r, 0.7)[1] == "right (left missing)"
    np.testing.assert_allclose(tracked_point(Target.BETWEEN, s_l, None, 0.7)[0], s_l)
    assert tracked_point(Target.BETWEEN, None, None, 0.7)[0] is None
    assert tracked_point(Target.RIGHT, s_l, None, 0.7) == (None, "right missing")
    np.testing.assert_allclose(tracked_point(Target.LEFT, s_l, s_r, 0.7)[0], s_l)


def test_instructions_change_target_dominance_and_zoom():
    sup = Supervisor()
    assert sup.target is Target.RIGHT and sup.z_star == 0.08  # the paper's right-hand default
    sup.instruct("track the left tool", t=0.0)
    assert sup.target is Target.LEFT
    sup.instruct(TrackBetween(dominance=0.25), t=0.0)
    assert sup.target is Target.BETWEEN and sup.dominance == 0.25
    sup.instruct("dominance 70 % right", t=0.0)
    assert sup.dominance == 0.7
    sup.instruct("change dominance 20 % to the right", t=0.0)
    assert np.isclose(sup.dominance, 0.9)
    sup.instruct(ChangeDominance(0.5), t=0.0)
    assert sup.dominance == 1.0  # clipped
    sup.instruct("zoom in", t=0.0)
    assert np.isclose(sup.z_star, 0.07)
    sup.instruct("zoom out", t=0.0)
    sup.instruct("zoom out", t=0.0)
    assert np.isclose(sup.z_star, 0.09)
    sup.instruct("zoom to 6 cm", t=0.0)
    assert np.isclose(sup.z_star, 0.06)
    with pytest.raises(InstructionError, match="outside"):
        sup.instruct("zoom to 40 cm", t=0.0)
    assert np.isclose(sup.z_star, 0.06)  # unchanged
    with pytest.raises(InstructionError, match="dominance"):
        sup.instruct(SetDominance(1.5), t=0.0)
    sup.instruct("horizon off", t=0.0)
    assert sup.step(0.0, right=tip(0.1)).horizon_enabled is False
    with pytest.raises(InstructionError, match="not understood"):
        sup.instruct("dance", t=0.0)


def test_between_tracks_the_weighted_point_and_falls_back_to_the_visible_tool():
    sup = Supervisor(SupervisorConfig(target=Target.BETWEEN, dominance=0.7))
    left, right = tip(0.3, angle=np.pi), tip(0.2)
    out = sup.step(0.0, left=left, right=right)
    np.testing.assert_allclose(out.s, 0.3 * left.position + 0.7 * right.position)
    out = sup.step(0.1, left=left, right=None)
    np.testing.assert_allclose(out.s, left.position)
    assert out.source == "left (right missing)" and out.mode is Mode.HOLDING


# -- modes ---------------------------------------------------------------------------------------

def _modes(sup):
    return [(tr.previous, tr.mode) for tr in sup.transitions]


def test_tracking_starts_on_b_to_c_and_stops_in_a():
    sup = Supervisor()
    assert sup.step(0.0, right=tip(0.5)).mode is Mode.HOLDING
    out = sup.step(0.1, right=tip(0.8))
    assert out.mode is Mode.TRACKING and out.move and out.image_active
    np.testing.assert_allclose(out.s_star, [0.0, 0.0, 0.08])  # depth group is in A
    assert out.station_mode == 0
    assert sup.step(0.2, right=tip(0.5)).mode is Mode.TRACKING  # B: keep going
    out = sup.step(0.3, right=tip(0.3))
    assert out.mode is Mode.HOLDING and not out.move
    np.testing.assert_allclose(out.s_star, out.s)  # holding: zero error
    assert _modes(sup) == [(Mode.HOLDING, Mode.TRACKING), (Mode.TRACKING, Mode.HOLDING)]
    assert [tr.time for tr in sup.transitions] == [0.1, 0.3]
    assert sup.transitions[0].cause == "image zone C entered"


def test_groups_act_separately_and_set_the_goal():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.1, z=0.12))            # depth error 4 cm: B
    out = sup.step(0.1, right=tip(0.1, z=0.14))      # 6 cm: C -> depth only
    assert out.depth_active and not out.image_active and out.mode is Mode.TRACKING
    s = out.s
    np.testing.assert_allclose(out.s_star, [s[0] / s[2] * 0.08, s[1] / s[2] * 0.08, 0.08])
    sup2 = Supervisor()
    sup2.step(0.0, right=tip(0.5, z=0.09))
    out = sup2.step(0.1, right=tip(0.9, z=0.09))     # image only: keep the depth
    np.testing.assert_allclose(out.s_star, [0.0, 0.0, 0.09])


def _uncertain(o: TipObservation, depth_std_m: float = 0.0, lateral_std_m: float = 0.0,
               accepted: int | None = 10) -> TipObservation:
    P = np.diag([lateral_std_m**2, lateral_std_m**2, depth_std_m**2])
    return TipObservation(o.position, o.age_s, P, accepted)


def test_zone_seen_takes_an_uncertain_or_young_c_for_b():
    assert zone_seen(Zone.C, 2.5, 2.0) is Zone.C
    assert zone_seen(Zone.C, 1.5, 2.0) is Zone.B
    assert zone_seen(Zone.C, 2.5, 2.0, confirmed=False) is Zone.B
    assert zone_seen(Zone.A, -9.0, 2.0) is Zone.A and zone_seen(Zone.B, -1.0, 2.0) is Zone.B
    assert zone_seen(None, 0.0, 2.0) is None


def test_image_radius_fraction_std_is_the_first_order_spread():
    rng = np.random.default_rng(3)
    s = tip(0.55, z=0.07, angle=0.7).position
    P = np.diag([2e-6, 1e-6, 4e-5])
    samples = rng.multivariate_normal(s, P, 20000)
    spread = np.std([image_radius_fraction(x, RADIUS) for x in samples])
    assert image_radius_fraction_std(s, P, RADIUS) == pytest.approx(spread, rel=0.05)
    assert image_radius_fraction_std(s, np.zeros((3, 3)), RADIUS) == 0.0
    centre = np.array([0.0, 0.0, 0.08])  # at the centre: the most uncertain direction
    assert image_radius_fraction_std(centre, np.diag([1e-6, 4e-6, 0.0]), RADIUS) == \
        pytest.approx(2e-3 / 0.08 / RADIUS)


def test_an_uncertain_estimate_in_zone_c_does_not_move_the_scope():
    # The estimate leaves depth zone C's border (z* + 5 cm) by 1 cm, with a depth standard
    # deviation of 2 cm (a far tip of a few pixels of disparity): not sure enough to move.
    sup = Supervisor()
    sup.step(0.0, right=_uncertain(tip(0.1, z=0.09), 0.005))
    out = sup.step(0.1, right=_uncertain(tip(0.1, z=0.14), 0.02))
    assert out.depth_zone is Zone.C and not out.depth_active and out.mode is Mode.HOLDING
    assert sup.zone_c_held_back == {"image": 0, "depth": 1}
    # ... and once the estimate has converged (4 mm), the correction starts
    out = sup.step(0.2, right=_uncertain(tip(0.1, z=0.14), 0.004))
    assert out.depth_active and out.mode is Mode.TRACKING
    assert sup.transitions[-1].cause == "depth zone C entered"


def test_an_uncertain_image_c_is_held_back_and_a_sure_one_is_not():
    sup = Supervisor()
    sup.step(0.0, right=_uncertain(tip(0.5), 0.001, 0.001))
    # 0.65 of the radius, 5 % past C's border; a lateral spread of 1 cm at 8 cm is 0.07
    out = sup.step(0.1, right=_uncertain(tip(0.65), 0.001, 0.01))
    assert out.image_zone is Zone.C and out.mode is Mode.HOLDING
    out = sup.step(0.2, right=_uncertain(tip(0.65), 0.001, 0.0005))
    assert out.image_active and out.mode is Mode.TRACKING


def test_a_young_track_does_not_start_a_correction():
    # A tip re-acquired far from where the last one was (its track restarted): its first
    # measurements are not taken at face value.
    sup = Supervisor(SupervisorConfig(zone_c_confirmations=3))
    sup.step(0.0, right=_uncertain(tip(0.5), accepted=8))
    for k, accepted in enumerate((1, 2)):
        out = sup.step(0.1 * (k + 1), right=_uncertain(tip(0.9), accepted=accepted))
        assert out.image_zone is Zone.C and out.mode is Mode.HOLDING
    out = sup.step(0.3, right=_uncertain(tip(0.9), accepted=3))
    assert out.mode is Mode.TRACKING
    assert sup.zone_c_held_back["image"] == 2


def test_between_combines_the_sides_uncertainty():
    sup = Supervisor(SupervisorConfig(target=Target.BETWEEN))
    left, right = tip(0.1, z=0.09), tip(0.1, z=0.09)
    sup.step(0.0, left=_uncertain(left, 0.001), right=_uncertain(right, 0.001))
    far = tip(0.1, z=0.14)
    # the right track is young: the between point is not sure either
    out = sup.step(0.1, left=_uncertain(far, 0.001), right=_uncertain(far, 0.001, accepted=1))
    assert out.depth_zone is Zone.C and out.mode is Mode.HOLDING
    out = sup.step(0.2, left=_uncertain(far, 0.001), right=_uncertain(far, 0.001))
    assert out.mode is Mode.TRACKING


def test_a_broken_covariance_counts_and_holds_back():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    o = tip(0.9)
    out = sup.step(0.1, right=TipObservation(o.position, 0.0, np.full((3, 3), np.nan), 5))
    assert out.mode is Mode.HOLDING and sup.bad_inputs == 1
    bad_shape = TipObservation(o.position, 0.0, np.zeros(3), 5)
    assert sup.step(0.2, right=bad_shape).mode is Mode.HOLDING and sup.bad_inputs == 2


def test_a_track_instruction_recentres_a_tool_outside_a():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.8))                     # first seen in C: nothing
    assert sup.mode is Mode.HOLDING
    sup.instruct("track the right tool", t=0.05)
    assert sup.step(0.1, right=tip(0.8)).mode is Mode.TRACKING


def test_stop_and_resume():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    sup.step(0.1, right=tip(0.8))
    sup.instruct(StopTracking(), t=0.15)
    out = sup.step(0.2, right=tip(0.9))
    assert out.mode is Mode.STOPPED and not out.move
    sup.instruct("track the right tool", t=0.3)
    assert sup.mode is Mode.HOLDING
    assert sup.step(0.4, right=tip(0.9)).mode is Mode.TRACKING
    assert (Mode.TRACKING, Mode.STOPPED) in _modes(sup)
    assert (Mode.STOPPED, Mode.HOLDING) in _modes(sup)


def test_gap_makes_the_estimate_stale_after_one_second_and_recovers():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    sup.step(0.1, right=tip(0.8))
    # The EKF keeps predicting: the estimate ages.
    assert sup.step(1.0, right=tip(0.8, age=0.9)).mode is Mode.TRACKING
    assert sup.step(1.1, right=tip(0.8, age=1.0)).mode is Mode.TRACKING   # at the limit: fresh
    out = sup.step(1.2, right=tip(0.8, age=1.1))
    assert out.mode is Mode.STALE and not out.move and out.s is None
    assert sup.step(5.0, right=None).mode is Mode.STALE
    out = sup.step(5.1, right=tip(0.8))                                     # measured again
    assert out.mode is Mode.TRACKING   # it was being tracked when it was lost
    assert _modes(sup)[-2:] == [(Mode.TRACKING, Mode.STALE), (Mode.STALE, Mode.TRACKING)]
    assert sup.transitions[-1].cause == "measured again"


def test_lost_for_ten_seconds_falls_back_to_comanipulation_until_reset():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.3))
    assert sup.step(9.9, right=None).mode is Mode.STALE
    assert sup.step(10.0, right=None).mode is Mode.STALE   # exactly 10 s: not yet
    out = sup.step(10.1, right=None)
    assert out.mode is Mode.COMANIPULATION and out.station_mode == 1
    assert "lost for 10.1 s" in sup.transitions[-1].cause
    # Tools come back: still comanipulation, waiting for the manual reset.
    assert sup.step(11.0, right=tip(0.3)).mode is Mode.COMANIPULATION
    out = sup.step(12.0, right=tip(0.3), reset=True)
    assert out.mode is Mode.HOMING and out.station_mode == 2
    assert sup.step(13.0, right=tip(0.3)).mode is Mode.HOMING
    assert sup.step(14.0, right=tip(0.3), home_reached=True).mode is Mode.HOLDING
    assert _modes(sup) == [(Mode.HOLDING, Mode.STALE), (Mode.STALE, Mode.COMANIPULATION),
                           (Mode.COMANIPULATION, Mode.HOMING), (Mode.HOMING, Mode.HOLDING)]


def test_lost_clock_uses_the_age_of_the_estimate():
    sup = Supervisor()
    # Never seen: the first call already reports 10.5 s since the last measurement.
    assert sup.step(20.0, right=tip(0.3, age=10.5)).mode is Mode.COMANIPULATION


def test_grab_switches_to_comanipulation_and_release_returns_to_ait():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    sup.step(0.1, right=tip(0.8))                                # tracking
    out = sup.step(0.2, right=tip(0.8), external_force_n=5.0)
    assert out.mode is Mode.COMANIPULATION and "external force 5.0 N" in sup.transitions[-1].cause
    assert sup.step(0.3, right=tip(0.9), external_force_n=0.5).mode is Mode.COMANIPULATION
    assert sup.step(1.0, right=tip(0.9), external_force_n=2.0).mode is Mode.COMANIPULATION
    assert sup.step(1.1, right=tip(0.9), external_force_n=0.2).mode is Mode.COMANIPULATION
    out = sup.step(2.1, right=tip(0.9), external_force_n=0.2)   # 1 s below the release force
    assert out.mode is Mode.HOLDING  # the view the surgeon chose stays: no B -> C yet
    assert sup.step(2.2, right=tip(0.5)).mode is Mode.HOLDING
    assert sup.step(2.3, right=tip(0.8)).mode is Mode.TRACKING


def test_go_home_from_any_mode_and_grab_during_homing():
    sup = Supervisor()
    sup.instruct("stop tracking", t=0.0)
    sup.instruct(GoHome(), t=0.1)
    assert sup.mode is Mode.HOMING and sup.transitions[-1].cause == "instruction: go home"
    assert sup.step(0.2, external_force_n=4.0).mode is Mode.COMANIPULATION
    # a reset while the scope is held is ignored
    assert sup.step(0.3, external_force_n=4.0, reset=True).mode is Mode.COMANIPULATION


def test_every_transition_has_time_and_cause():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    sup.step(0.1, right=tip(0.8))
    sup.step(2.0, right=None)
    sup.step(13.0, right=None)
    sup.step(14.0, reset=True)
    sup.step(15.0, home_reached=True)
    # ... and at home without tools the estimate is stale again.
    assert [tr.mode for tr in sup.transitions] == [
        Mode.TRACKING, Mode.STALE, Mode.COMANIPULATION, Mode.HOMING, Mode.HOLDING, Mode.STALE]
    for tr in sup.transitions:
        assert tr.cause and tr.previous is not tr.mode and tr.time >= 0.0


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="zoom_min_m"):
        SupervisorConfig(z_star_m=0.5)
    with pytest.raises(ValueError, match="dominance"):
        SupervisorConfig(dominance=2.0)
    with pytest.raises(InstructionError):
        TrackTool(Target.BETWEEN)


# -- horizon -------------------------------------------------------------------------------------

UP = np.array([0.0, -1.0, 0.0])  # "up" in {i}: the paper's roll-free chain keeps x_c level


def test_papers_chain_keeps_the_horizon_level():
    model = EndoscopeModel()
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = [rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5), rng.uniform(0.02, 0.2), 0.0]
        assert abs(horizon_angle(model.camera_pose(q)[:3, :3], UP)) < 1e-12
    assert abs(horizon_angle(model.camera_pose([0, 0, 0.1, 0.3])[:3, :3], UP)) > 0.1


@pytest.mark.parametrize("oblique_deg", [0.0, 30.0, 45.0])
def test_horizon_controller_levels_the_image(oblique_deg):
    model = EndoscopeModel(np.deg2rad(oblique_deg))
    q = np.array([0.3, -0.2, 0.1, 0.8])
    dt, gain = 0.01, 2.0
    for _ in range(400):
        rate = horizon_roll_rate(model.tip_pose(q), model.camera_pose(q), UP, gain, max_rate=1.0)
        assert abs(rate) <= 1.0
        q[3] += rate * dt  # shaft fixed: the roll coordinate moves by the roll rate
    assert abs(horizon_angle(model.camera_pose(q)[:3, :3], UP)) < 1e-3


def test_horizon_undefined_when_looking_along_up():
    model = EndoscopeModel(0.0)
    up_along_view = model.camera_pose([0, 0, 0.1])[:3, 2]
    assert np.isnan(horizon_angle(model.camera_pose([0, 0, 0.1])[:3, :3], up_along_view))
    assert horizon_roll_rate(model.tip_pose([0, 0, 0.1]), model.camera_pose([0, 0, 0.1]),
                             up_along_view, 2.0, 1.0) == 0.0


def test_horizon_controller_can_be_disabled():
    model = EndoscopeModel()
    q = [0.1, 0.1, 0.1, 0.4]
    ctrl = HorizonController()
    rate = ctrl.roll_rate(model.tip_pose(q), model.camera_pose(q))
    assert rate != 0.0 and abs(rate) <= ctrl.max_rate
    assert ctrl.roll_rate(model.tip_pose(q), model.camera_pose(q), enabled=False) == 0.0


def test_each_typed_instruction_applies():
    sup = Supervisor()
    assert sup.instruct(TrackTool(Target.LEFT), 0.0) == TrackTool(Target.LEFT)
    assert sup.target is Target.LEFT
    sup.instruct(TrackBetween(), 0.0)
    assert sup.target is Target.BETWEEN and sup.dominance == 0.5
    sup.instruct(SetDominance(0.2), 0.0)
    assert sup.dominance == 0.2
    sup.instruct(ChangeDominance(-0.1), 0.0)
    assert np.isclose(sup.dominance, 0.1)
    sup.instruct(SetZoom(0.1), 0.0)
    assert sup.z_star == 0.1
    sup.instruct(ZoomStep(-2), 0.0)
    assert np.isclose(sup.z_star, 0.08)
    sup.instruct(SetHorizon(False), 0.0)
    assert not sup.horizon_enabled
    sup.instruct(StopTracking(), 0.0)
    assert sup.mode is Mode.STOPPED
    sup.instruct(GoHome(), 0.0)
    assert sup.mode is Mode.HOMING
    with pytest.raises(InstructionError, match="not an instruction"):
        sup.instruct(42, 0.0)


def test_broken_tip_estimate_is_ignored_and_counted():
    sup = Supervisor()
    sup.step(0.0, right=tip(0.3))
    out = sup.step(0.1, right=TipObservation(np.array([np.nan, 0.0, 0.08])))
    assert out.s is None and sup.bad_inputs == 1
    assert sup.step(0.2, right=TipObservation(np.array([0.0, 0.08])), external_force_n=np.nan
                    ).mode in (Mode.HOLDING, Mode.STALE)
    assert sup.bad_inputs == 2
    assert sup.step(0.3, right=tip(0.3)).mode is Mode.HOLDING


def test_a_copy_steps_on_its_own():
    """Drake deep-copies the supervisor (abstract state) at every update: the copy shares the
    frozen config and changes nothing of the original."""
    import copy

    sup = Supervisor()
    sup.step(0.0, right=tip(0.5))
    twin = copy.deepcopy(sup)
    assert twin.config is sup.config
    out = twin.step(0.1, right=tip(0.8))
    assert out.mode is Mode.TRACKING and twin.image.active
    assert sup.mode is Mode.HOLDING and not sup.image.active and sup.transitions == []
    again = sup.step(0.1, right=tip(0.8))
    assert again.mode is out.mode and sup.transitions == twin.transitions
    np.testing.assert_array_equal(again.s_star, out.s_star)
