"""The paper's comparison of the servo methods: the behaviour its figure shows."""

import json

import numpy as np
import pytest

from endo_drake.analysis import vs_methods
from endo_drake.scenario import load_scenario
from endo_drake.servo import tip_velocity


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("default")


@pytest.fixture(scope="module")
def results(scenario):
    return vs_methods.run_study(scenario, duration=20.0, dt=0.02)


def _get(results, case, method):
    (r,) = [r for r in results if r.case == case and r.method == method]
    return r


CASES = [c.name for c in vs_methods.default_cases()]


@pytest.mark.parametrize("case", CASES)
def test_ibvs_centres_the_target_but_misses_and_drifts_in_depth(results, case):
    r = _get(results, case, "ibvs")
    assert r.final_image_error < vs_methods.IMAGE_TOL
    assert abs(r.final_depth_error_m) > 0.01  # at least 1 cm off z*
    z = r.trajectory.s[:, 2]
    assert np.ptp(z) > 0.005 and abs(z[-1] - z[0]) > 0.005  # the depth wandered
    assert np.isinf(r.time_to_converge_s)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("method", ["ibvs_dc", "ibvs_3d", "pbvs", "hybrid"])
def test_the_3d_methods_converge(results, case, method):
    r = _get(results, case, method)
    assert r.final_image_error < vs_methods.IMAGE_TOL
    assert abs(r.final_depth_error_m) < vs_methods.DEPTH_TOL_M
    assert np.isfinite(r.time_to_converge_s)


@pytest.mark.parametrize("case", CASES)
def test_pbvs_is_straight_and_the_image_laws_curve(results, case):
    assert _get(results, case, "pbvs").path_ratio < 1.0 + 1e-6
    for method in ("ibvs_dc", "ibvs_3d"):
        assert _get(results, case, method).path_ratio > 1.02


@pytest.mark.parametrize("case", CASES)
def test_hybrid_is_straight_far_from_the_goal_and_3d_ibvs_near_it(results, scenario, case):
    r = _get(results, case, "hybrid")
    tr = r.trajectory
    far = tr.weight == 0.0
    near = tr.weight == 1.0
    assert far[0] and near[-1] and far.sum() > 10 and near.sum() > 10
    # Far: on the straight line from the start to PBVS's goal.
    goal = _get(results, case, "pbvs").trajectory.tip_I[-1]
    direction = (goal - tr.tip_I[0]) / np.linalg.norm(goal - tr.tip_I[0])
    offsets = tr.tip_I[far] - tr.tip_I[0]
    off_line = offsets - np.outer(offsets @ direction, direction)
    assert np.max(np.linalg.norm(off_line, axis=1)) < 1e-6
    # Near: exactly the 3D IBVS command.
    model, servo = scenario.endoscope.model(), scenario.servo
    for k in np.flatnonzero(near)[::25]:
        expected = tip_velocity("ibvs_3d", tr.s[k], servo.s_star, tr.q[k], model,
                                servo.gain_per_s, servo.tip_speed_limit_m_per_s)
        np.testing.assert_allclose(tr.v[k], expected, atol=1e-15)
    assert r.path_ratio < _get(results, case, "ibvs_3d").path_ratio


def test_outputs_are_written(results, scenario, tmp_path):
    paths = vs_methods.write_outputs(results, scenario, tmp_path)
    for kind in ("figure", "errors"):
        assert paths[kind].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert paths[kind].stat().st_size > 20_000
    table = paths["table"].read_text()
    assert table.count("| hybrid PBVS/3D IBVS |") == len(vs_methods.default_cases())
    assert table.count("\n") == 4 + len(results)
    assert "PBVS" in table and "never" in table
    data = json.loads(paths["json"].read_text())
    assert len(data["results"]) == len(results)
    ibvs = [row for row in data["results"] if row["method"] == "ibvs"]
    assert all(row["time_to_converge_s"] is None for row in ibvs)


def test_target_starts_at_the_side_of_the_view(scenario):
    model = scenario.endoscope.model()
    for case in vs_methods.default_cases():
        q0, p_I = vs_methods.initial_state(case, model, scenario)
        s0 = (np.linalg.inv(model.camera_pose(q0)) @ np.append(p_I, 1.0))[:3]
        radius = np.tan(np.deg2rad(scenario.endoscope.field_of_view_deg / 2))
        assert np.isclose(s0[0] / s0[2], case.image_radius_fraction * radius)
        assert np.isclose(s0[2] - scenario.servo.depth_target_m, case.depth_error_m)
