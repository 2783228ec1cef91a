"""The simulated station: ports, the holder controller, comanipulation and home."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from endo_drake.kinematics import roll_angle
from endo_drake.scenario import load_scenario
from endo_drake.signals import REFERENCE
from endo_drake.stations.fixture import critical_damping
from endo_drake.stations.sim import MakeSimStation, fix_inputs

INPUTS = {"tip_velocity_command": 3, "roll_rate_command": 1, "mode_command": 1,
          "applied_wrench": 6}
VECTOR_OUTPUTS = {"endoscope_q": 4, "camera_twist": 6, "rcm_deviation": 1}


@pytest.fixture(scope="module")
def station():
    """The station without rendering, for the dynamics (rendering: test_sim_cameras.py)."""
    return MakeSimStation(load_scenario("default", overrides={"station.render_cameras": False}))


def run(station, duration, v=(0.0, 0.0, 0.0), mode=0, wrench=(0.0,) * 6, roll_rate=0.0,
        samples=20):
    ctx = station.CreateDefaultContext()
    fix_inputs(station, ctx, v, roll_rate, mode, wrench)
    sim = Simulator(station, ctx)
    tips, rcm, qs = [], [], []
    for k in range(samples + 1):
        sim.AdvanceTo(duration * k / samples)
        tips.append(station.GetOutputPort("tip_pose").Eval(ctx).translation().copy())
        rcm.append(station.GetOutputPort("rcm_deviation").Eval(ctx)[0])
        qs.append(station.GetOutputPort("endoscope_q").Eval(ctx).copy())
    return np.array(tips), np.array(rcm), np.array(qs), ctx


def test_ports_exist_with_their_sizes(station):
    for name, size in INPUTS.items():
        assert station.GetInputPort(name).size() == size
    for name, size in VECTOR_OUTPUTS.items():
        assert station.GetOutputPort(name).size() == size
    ctx = station.CreateDefaultContext()
    X_IC = station.GetOutputPort("camera_pose").Eval(ctx)
    q = station.GetOutputPort("endoscope_q").Eval(ctx)
    scenario = load_scenario("default")
    np.testing.assert_allclose(q, scenario.station.initial_q, atol=1e-3)
    model = scenario.endoscope.model()
    np.testing.assert_allclose(X_IC.GetAsMatrix4(), model.camera_pose(q), atol=1e-3)


def test_constant_command_moves_the_tip_at_the_speed_limit_and_keeps_the_rcm(station):
    tips, rcm, _, _ = run(station, 2.0, v=(0.05, 0.0, 0.0), samples=40)
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) / 0.05
    assert np.all(speeds <= 0.02 * 1.03)  # the sampling of 1 ms steps in 50 ms: 3 %
    assert np.median(speeds[10:]) > 0.019
    assert rcm.max() < 0.001  # measured: 0.06 mm


def test_a_lagging_tip_does_not_catch_up_faster_than_the_speed_limit():
    """Issue 29: in a tilted, deep posture the tip lags its reference (1-3 mm) and its
    spring then pulled it up to 7 % above the speed limit; the fixture's speed fence keeps
    the actual tip within 2 % (0.1 s windows; it was 21.5 mm/s here before the fence)."""
    station = MakeSimStation(load_scenario("default", overrides={
        "station.render_cameras": False, "station.initial_q": [0.5, 0.3, 0.15, 0.0]}))
    tips, rcm, _, _ = run(station, 3.0, v=(0.05, 0.0, 0.0), samples=300)
    tips = tips[50:]  # after the start
    speeds = np.linalg.norm(tips[10:] - tips[:-10], axis=1) / 0.1
    assert speeds.max() <= 0.02 * 1.02
    assert np.median(speeds) > 0.019 and rcm.max() < 0.001


def test_the_tip_force_saturates_at_the_arms_peak_force():
    """robot.peak_force_n is the arm's force limit: a hand pushing 1.5 N on the scope is held
    by the fixture's spring (0.3 N/mm) when the arm may push back with 35 N, and pushes the
    scope away (at the speed fence's 2 cm/s) when it may push back with 0.5 N only."""
    moved = {}
    for peak in (35.0, 0.5):
        station = MakeSimStation(load_scenario("default", overrides={
            "station.render_cameras": False, "robot.peak_force_n": peak}))
        tips, rcm, _, _ = run(station, 1.5, wrench=(0.0, 0.0, 0.0, 1.5, 0.0, 0.0), samples=15)
        moved[peak] = np.linalg.norm(tips - tips[0], axis=1)
        assert rcm.max() < 0.002
    assert moved[35.0][-1] - moved[35.0][-2] < 0.0003  # settling: measured 13.4 mm, +0.2
    assert moved[0.5][-1] > 1.6 * moved[35.0][-1]  # measured 27.3 mm
    assert moved[0.5][-1] - moved[0.5][-2] > 0.0015  # still going at ~18 mm/s


def test_slow_command_is_followed(station):
    tips, _, _, _ = run(station, 2.0, v=(0.0, 0.005, 0.0), samples=20)
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) / 0.1
    assert abs(np.median(speeds[5:]) - 0.005) < 0.0005


def test_holding_still_and_roll_rate(station):
    tips, _, _, _ = run(station, 1.0)
    assert np.linalg.norm(tips[-1] - tips[0]) < 1e-4
    _, _, qs, _ = run(station, 1.0, roll_rate=0.2, samples=10)
    assert abs(qs[-1][3] - 0.2 * 1.0) < 0.03


def test_comanipulation_moves_with_a_force_and_stays_without(station):
    still, rcm, _, _ = run(station, 1.0, mode=1)
    assert np.linalg.norm(still[-1] - still[0]) < 5e-4
    pushed, rcm, _, _ = run(station, 1.0, mode=1, wrench=[0, 0, 0, 2.0, 0, 0])
    assert np.linalg.norm(pushed[-1] - pushed[0]) > 0.003
    assert rcm.max() < 0.002  # the incision still holds the shaft


def test_go_home(station):
    scenario = load_scenario("default")
    home = np.asarray(scenario.station.home_q)
    _, _, qs, _ = run(station, 3.0, mode=2, samples=10)
    np.testing.assert_allclose(qs[-1][:3], home[:3], atol=1e-3)


def test_bad_mode_and_commands_hold(station):
    tips, _, _, _ = run(station, 0.5, v=(np.nan, 0, 0), mode=7)
    assert np.all(np.isfinite(tips)) and np.linalg.norm(tips[-1] - tips[0]) < 1e-4


def test_roll_angle_and_critical_damping():
    from endo_drake.kinematics import EndoscopeModel
    m = EndoscopeModel()
    for roll in (-0.5, 0.0, 0.3):
        assert abs(roll_angle(m.tip_pose([0.2, -0.1, 0.1, roll])[:3, :3]) - roll) < 1e-12
    Lam, K = np.diag([2.0, 0.5]), np.diag([300.0, 300.0])
    D = critical_damping(Lam, K, 1.0)
    np.testing.assert_allclose(D, np.diag(2 * np.sqrt([600.0, 150.0])), rtol=1e-9)


def test_endoscope_outputs_equal_the_simulated_plants_frames(station):
    """endoscope_state computes on the arm-and-scope control model: its poses and twist are
    the simulated plant's own (tip and camera frames), during a move and on a changed state."""
    _, _, _, ctx = run(station, 0.5, v=(0.02, -0.01, 0.0), roll_rate=0.2, samples=5)
    plant = station.GetSubsystemByName("plant")
    pc = plant.GetMyContextFromRoot(ctx)
    X_IW = station.GetSubsystemByName("endoscope_state").X_IW
    world = plant.world_frame()
    for port, frame in (("tip_pose", "tip"), ("camera_pose", "camera")):
        got = station.GetOutputPort(port).Eval(ctx).GetAsMatrix4()
        want = (X_IW @ plant.CalcRelativeTransform(pc, world, plant.GetFrameByName(frame)))
        np.testing.assert_allclose(got, want.GetAsMatrix4(), atol=1e-12)
    camera = plant.GetFrameByName("camera")
    V = camera.CalcSpatialVelocity(pc, world, camera)  # of {c} in W, expressed in {c}
    np.testing.assert_allclose(station.GetOutputPort("camera_twist").Eval(ctx),
                               np.concatenate([V.translational(), V.rotational()]), atol=1e-12)
    assert np.linalg.norm(V.translational()) > 1e-3  # it moves


def test_a_reference_left_outside_the_workspace_comes_back_at_the_limits():
    """Issue 29 (the campaign): a hand left the scope 1 cm deep, outside the workspace
    (3-10 cm); back in tracking, the reference used to jump to the border in one step (the
    arm then followed at metres per second); now it returns at the speed and acceleration
    limits."""
    from pydrake.math import RigidTransform

    from endo_drake.stations.fixture import TipReference, Workspace
    T, v_max, a_max = 0.002, 0.02, 0.1
    start = np.array([0.0, 0.0, 0.01])
    ref = TipReference(T, v_max, a_max, start, 0.0, start, 0.0,
                       workspace=Workspace(0.03, 0.1, np.deg2rad(40.0)))
    ctx = ref.CreateDefaultContext()
    ref.GetInputPort("tip_velocity_command").FixValue(ctx, np.zeros(3))
    ref.GetInputPort("roll_rate_command").FixValue(ctx, [0.0])
    ref.GetInputPort("mode_command").FixValue(ctx, [0.0])
    ref.GetInputPort("tip_pose").FixValue(ctx, RigidTransform(start))
    sim = Simulator(ref, ctx)
    positions = []
    for k in range(1, 1501):
        sim.AdvanceTo(k * T)
        positions.append(ctx.get_discrete_state(0).value()[:3].copy())
    steps = np.linalg.norm(np.diff(np.array(positions), axis=0), axis=1) / T
    assert steps.max() <= v_max * (1 + 1e-9)
    # inside, a little past the border (it brakes at a_max once in), and still
    assert 0.03 <= np.linalg.norm(positions[-1]) < 0.035 and steps[-1] < 1e-9


def test_reference_limits_speed_and_acceleration_and_stops_at_the_workspace():
    """TipReference in mode TRACK, step by step against the law written with numpy: the
    command (in {t}) turned into {i}, its speed capped, its change per step capped, the
    position integrated, and the workspace's border a wall; a NaN command holds."""
    from pydrake.math import RigidTransform, RollPitchYaw

    from endo_drake.stations.fixture import TipReference, Workspace

    T, v_max, a_max = 0.002, 0.02, 0.5
    start = np.array([0.0, 0.0, 0.08])
    ref = TipReference(T, v_max, a_max, start, 0.0, start, 0.0,
                       workspace=Workspace(0.03, 0.1, np.deg2rad(40.0)))
    ctx = ref.CreateDefaultContext()
    X_IT = RigidTransform(RollPitchYaw(0.2, -0.3, 0.5), start)
    command = np.array([0.0, 0.0, 0.05])  # 5 cm/s along the shaft: capped at 2 cm/s
    ref.GetInputPort("tip_velocity_command").FixValue(ctx, command)
    ref.GetInputPort("roll_rate_command").FixValue(ctx, [0.1])
    ref.GetInputPort("mode_command").FixValue(ctx, [0.0])
    ref.GetInputPort("tip_pose").FixValue(ctx, X_IT)
    sim = Simulator(ref, ctx)
    p, v, roll = start.copy(), np.zeros(3), 0.0
    want = X_IT.rotation().matrix() @ command
    want *= v_max / np.linalg.norm(want)
    for k in range(1, 2001):
        sim.AdvanceTo((k - 1) * T + 1e-9)  # the k-th update is at (k - 1) T
        dv = want - v
        if np.linalg.norm(dv) > a_max * T:
            dv *= a_max * T / np.linalg.norm(dv)
        v_new = v + dv
        p_new = p + v_new * T
        if np.linalg.norm(p_new) > 0.1:  # the workspace's deepest insertion
            p_new = p_new / np.linalg.norm(p_new) * 0.1
            v_new = (p_new - p) / T
        x = ctx.get_discrete_state(0).value()
        np.testing.assert_allclose(REFERENCE.get(x, "p_I"), p_new, atol=1e-12)
        np.testing.assert_allclose(REFERENCE.get(x, "a_I"), (v_new - v) / T, atol=1e-9)
        p, v, roll = p_new, v_new, roll + 0.1 * T
        assert abs(REFERENCE.get(x, "roll") - roll) < 1e-12 and REFERENCE.get(x, "mode") == 0.0
    assert np.linalg.norm(p) == pytest.approx(0.1)  # reached the border and stays on it
    ref.GetInputPort("tip_velocity_command").FixValue(ctx, [np.nan, 0.0, 0.0])
    sim.AdvanceTo(sim.get_context().get_time() + 10 * T)
    assert ref.bad_commands(ctx) == 10
