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
