"""The simulated surgeon: reproducible, inside the trainer, the task's structure, and the
station's graspers following it."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from endo_drake.scenario import load_scenario
from endo_drake.stations.sim import MakeSimStation, fix_inputs
from endo_drake.surgeon import TRAINER_INTERIOR, min_jerk, pin_position, plan_lastt


def samples(plan, hand, n=2000):
    ts = np.linspace(0.0, plan.duration, n)
    return ts, [plan.evaluate(hand, t) for t in ts]


def test_min_jerk():
    assert min_jerk(0.0) == (0.0, 0.0) and min_jerk(1.0) == (1.0, 0.0)
    assert min_jerk(0.5)[0] == pytest.approx(0.5) and min_jerk(0.5)[1] == pytest.approx(1.875)


def test_deterministic_for_a_seed_and_different_across_seeds():
    a, b, c = plan_lastt(3), plan_lastt(3), plan_lastt(4)
    assert a.frames == b.frames
    assert a.frames != c.frames


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tools_stay_inside_the_trainer_and_keep_the_speed(seed):
    plan = plan_lastt(seed)
    lo = np.array([r[0] for r in TRAINER_INTERIOR])
    hi = np.array([r[1] for r in TRAINER_INTERIOR])
    for hand in ("left", "right"):
        _, states = samples(plan, hand)
        ps = np.array([s[0] for s in states])
        assert np.all(ps >= lo - 1e-9) and np.all(ps <= hi + 1e-9)
        speeds = np.array([np.linalg.norm(s[1]) for s in states])
        assert speeds.max() <= 0.12 * 1.875 + 1e-9  # min-jerk peak of the fast moves
        openings = np.array([s[2] for s in states])
        assert openings.min() >= 0.0 and openings.max() == pytest.approx(0.7)


def test_the_helper_picks_pins_and_the_dominant_hand_places_them():
    plan = plan_lastt(0, pins=4)
    left = [np.array(f.p) for f in plan.frames["left"]]
    right = [np.array(f.p) for f in plan.frames["right"]]
    pins = [pin_position(c, w) for c in range(6) for w in (0, 1)]
    low_left = [p for p in left if p[2] < 0.04]
    assert low_left and all(min(np.linalg.norm(p[:2] - q[:2]) for q in pins) < 1e-9
                            for p in low_left)
    assert any(p[1] < 0 and p[2] < 0.02 for p in right)  # over a pocket
    fast = plan_lastt(0, fast_probability=1.0)
    assert fast.duration > plan_lastt(0, fast_probability=0.0).duration


def test_bad_arguments():
    with pytest.raises(ValueError, match="dominant"):
        plan_lastt(0, dominant="both")
    with pytest.raises(ValueError, match="speed"):
        plan_lastt(0, speed=0.0)


def test_station_graspers_follow_the_surgeon():
    scenario = load_scenario("default", overrides={"station.render_cameras": False})
    station = MakeSimStation(scenario)
    ctx = station.CreateDefaultContext()
    fix_inputs(station, ctx)
    plant = station.GetSubsystemByName("plant")
    surgeon = station.GetSubsystemByName("surgeon")
    sim = Simulator(station, ctx)
    errors = []
    for t in np.arange(0.5, 6.0, 0.5):
        sim.AdvanceTo(t)
        pc = plant.GetMyContextFromRoot(ctx)
        for side in ("left", "right"):
            g = plant.GetModelInstanceByName(f"{side}_grasper")
            errors.append(np.abs(plant.GetPositions(pc, g)[:3] - surgeon.q(side, t)[:3]).max())
    assert max(errors) < 0.02  # rad / m: the PD joints track the plan closely


def test_many_times_at_once_equal_one_at_a_time():
    from endo_drake.stations.grasper import grasper_q, grasper_q_many

    plan = plan_lastt(1)
    ts = np.concatenate([[-0.5, 0.0], np.linspace(0.0, 2.5 * plan.duration, 3001)])
    for hand in ("left", "right"):
        p, v, opening = plan.evaluate_many(hand, ts)
        one = [plan.evaluate(hand, t) for t in ts]
        np.testing.assert_allclose(p, [o[0] for o in one], atol=1e-15)
        np.testing.assert_allclose(v, [o[1] for o in one], atol=1e-14)
        np.testing.assert_allclose(opening, [o[2] for o in one], atol=1e-14)
        p_G = p * [1.0, 1.0, -1.0] + [0.0, 0.0, 0.25]  # a trocar 25 cm up, looking down
        one_q = [grasper_q(pi, o) for pi, o in zip(p_G, opening, strict=True)]
        np.testing.assert_allclose(grasper_q_many(p_G, opening), one_q, atol=1e-14)
    with pytest.raises(ValueError, match=r"row 1\) is not reachable"):
        grasper_q_many([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]], [0.0, 0.0])


def test_the_surgeon_system_samples_its_plan():
    """The station's surgeon: [q; v] at every sample time from blocks computed ahead, equal to
    the plan through the grasper's inverse kinematics with a central difference."""
    from pydrake.math import RigidTransform, RotationMatrix

    from endo_drake.stations.grasper import grasper_q
    from endo_drake.stations.surgeon import SimulatedSurgeon

    plan = plan_lastt(2)
    down = RotationMatrix.MakeXRotation(np.pi)  # trocars 25 cm up, looking down
    X_WG = {"left": RigidTransform(down, [-0.1, 0.0, 0.25]),
            "right": RigidTransform(down, [0.1, 0.0, 0.25])}
    surgeon = SimulatedSurgeon(plan, X_WG, period=0.02)
    context = surgeon.CreateDefaultContext()
    simulator = Simulator(surgeon, context)
    h = 1e-3

    def expected(side, t):
        def q(t):
            p, _, opening = plan.evaluate(side, t)
            return grasper_q(X_WG[side].inverse() @ p, opening=opening)
        v = (q(t + h) - q(max(t - h, 0.0))) / (h + min(t, h))
        return np.concatenate([q(t), v])

    # 5.12 s: a new block. AdvanceTo(t) leaves the sample of the step before t.
    for k in (1, 2, 255, 256, 257, 512, round(2.0 * plan.duration / 0.02)):
        simulator.AdvanceTo(k * 0.02)
        for side in ("left", "right"):
            got = surgeon.GetOutputPort(f"{side}_desired_state").Eval(context)
            np.testing.assert_allclose(got, expected(side, (k - 1) * 0.02), atol=1e-10)
    np.testing.assert_allclose(surgeon.desired("left", 3.333), expected("left", 3.333),
                               atol=1e-10)
