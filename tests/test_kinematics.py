"""The generalized endoscope model: forward kinematics, the analytic view solver, rates."""

import numpy as np
import pytest

from endo_drake.kinematics import (
    EndoscopeModel,
    ViewUnreachableError,
    camera_twist,
    endoscope_q,
    homogeneous,
    rot_x,
    rot_y,
    rot_z,
    shaft_angles,
    skew,
    tip_twist,
    twist_transform,
)


def _random_model(rng, max_angle_deg=45.0, max_offset=0.01) -> EndoscopeModel:
    return EndoscopeModel(np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg)),
                          tuple(rng.uniform(-max_offset, max_offset, 3)))


def _random_q(rng) -> np.ndarray:
    return np.array([rng.uniform(-0.9, 0.9), rng.uniform(-0.9, 0.9), rng.uniform(0.02, 0.2),
                     rng.uniform(-np.pi, np.pi)])


def test_rotations_and_skew():
    a = 0.3
    for R in (rot_x(a), rot_y(a), rot_z(a)):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    p, v = np.array([0.1, -2.0, 3.0]), np.array([4.0, 0.5, -1.0])
    np.testing.assert_allclose(skew(p) @ v, np.cross(p, v))


def test_zero_configuration_puts_tip_at_incision_and_camera_at_offset():
    model = EndoscopeModel(np.deg2rad(30), (0.001, -0.002, 0.003))
    np.testing.assert_allclose(model.tip_pose([0, 0, 0]), np.eye(4))
    np.testing.assert_allclose(model.camera_pose([0, 0, 0]), model.X_TC)
    np.testing.assert_allclose(model.X_TC[:3, :3], rot_x(np.deg2rad(30)))
    np.testing.assert_allclose(model.X_TC[:3, 3], [0.001, -0.002, 0.003])
    # The 30 deg oblique camera looks down the shaft, tilted towards -y of {t}.
    np.testing.assert_allclose(model.X_TC[:3, 2], [0, -0.5, np.sqrt(3) / 2])


def test_forward_kinematics_is_the_papers_chain():
    rng = np.random.default_rng(1)
    model = _random_model(rng)
    for _ in range(20):
        th1, th2, l, roll = _random_q(rng)
        expected = (homogeneous(rot_y(th1), np.zeros(3)) @ homogeneous(rot_x(th2), np.zeros(3))
                    @ homogeneous(np.eye(3), [0, 0, l]) @ homogeneous(rot_z(roll), np.zeros(3)))
        np.testing.assert_allclose(model.tip_pose([th1, th2, l, roll]), expected, atol=1e-15)
        # The paper's closed form of the tip position, and l = ||p^i_t||.
        p = l * np.array([np.sin(th1) * np.cos(th2), -np.sin(th2), np.cos(th1) * np.cos(th2)])
        np.testing.assert_allclose(model.tip_position([th1, th2, l]), p, atol=1e-15)
        assert np.isclose(np.linalg.norm(p), l)
        np.testing.assert_allclose(model.camera_pose([th1, th2, l, roll]), expected @ model.X_TC)
        # Roll only turns the tip frame about the shaft.
        np.testing.assert_allclose(model.tip_pose([th1, th2, l])[:3, 2], expected[:3, 2])


@pytest.mark.parametrize("oblique_deg", [-45.0, -30.0, -10.0, 0.0, 10.0, 30.0, 45.0])
def test_solve_view_round_trip(oblique_deg):
    rng = np.random.default_rng(int(oblique_deg) + 100)
    for trial in range(200):
        offset = (0.0, 0.0, 0.0) if trial % 2 else tuple(rng.uniform(-0.005, 0.005, 3))
        model = EndoscopeModel(np.deg2rad(oblique_deg), offset)
        q = _random_q(rng)
        roll = q[3] if trial % 3 else 0.0
        q[3] = roll
        s_star = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03),
                           rng.uniform(0.03, 0.12)])
        p_I = (model.camera_pose(q) @ np.append(s_star, 1.0))[:3]
        q_star = model.solve_view(p_I, s_star, roll=roll)
        assert q_star.shape == (3,) and np.all(np.isfinite(q_star))
        assert q_star[2] > 0.0
        seen = model.camera_pose(np.append(q_star, roll)) @ np.append(s_star, 1.0)
        np.testing.assert_allclose(seen[:3], p_I, atol=1e-12)
        # The configuration that generated the view is one of the solutions ...
        solutions = model.view_solutions(p_I, s_star, roll=roll)
        assert 1 <= len(solutions) <= 4
        assert np.min(np.linalg.norm(solutions - q[:3], axis=1)) < 1e-8
        # ... and solve_view picks the valid one with the smallest angles.
        valid = [x for x in solutions
                 if x[2] > 0 and np.cos(x[0]) * np.cos(x[1]) > 0]
        smallest = min(x[0] ** 2 + x[1] ** 2 for x in valid)
        assert np.isclose(q_star[0] ** 2 + q_star[1] ** 2, smallest, atol=1e-12)


def test_every_view_solution_satisfies_the_view():
    rng = np.random.default_rng(7)
    model = _random_model(rng)
    counts = set()
    for _ in range(300):
        q, s_star = _random_q(rng), np.array([0.0, 0.0, 0.08])
        p_I = (model.camera_pose(q) @ np.append(s_star, 1.0))[:3]
        solutions = model.view_solutions(p_I, s_star, roll=q[3])
        counts.add(len(solutions))
        for x in solutions:
            seen = model.camera_pose(np.append(x, q[3])) @ np.append(s_star, 1.0)
            np.testing.assert_allclose(seen[:3], p_I, atol=1e-12)
    assert 4 in counts  # the appendix's four solutions


def test_solve_view_raises_when_point_too_close_to_incision():
    model = EndoscopeModel()
    with pytest.raises(ViewUnreachableError, match="no endoscope configuration"):
        model.solve_view([0.0, 0.0, 0.01], [0.0, 0.0, 0.08])


def test_solve_view_raises_when_only_solutions_leave_the_body():
    model = EndoscopeModel()
    p_outside = [0.0, 0.0, -0.2]  # beyond the body wall: only a flipped shaft would see it
    assert len(model.view_solutions(p_outside, [0, 0, 0.08])) > 0
    with pytest.raises(ViewUnreachableError):
        model.solve_view(p_outside, [0, 0, 0.08])
    assert issubclass(ViewUnreachableError, ValueError)


def test_bad_inputs_name_the_argument():
    model = EndoscopeModel()
    with pytest.raises(ValueError, match="q must have 3 or 4 entries"):
        model.tip_pose([0.0, 0.1])
    with pytest.raises(ValueError, match="p_I must be finite"):
        model.solve_view([np.nan, 0, 0.1], [0, 0, 0.08])
    with pytest.raises(ValueError, match="camera_offset"):
        EndoscopeModel(0.5, (0.0, 0.0))


def _body_twist(X0: np.ndarray, X1: np.ndarray, X_1: np.ndarray, h: float) -> np.ndarray:
    """[v; w] in the body frame from a central difference X(-h), X(0), X(h)."""
    dX = np.linalg.inv(X0) @ (X1 - X_1) / (2.0 * h)
    w_hat = dX[:3, :3]
    return np.concatenate([dX[:3, 3], [w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]]])


def test_configuration_rate_moves_tip_with_commanded_velocity_about_the_incision():
    rng = np.random.default_rng(3)
    model = _random_model(rng)
    h = 1e-6
    for _ in range(50):
        q, v, roll_rate = _random_q(rng), rng.uniform(-0.02, 0.02, 3), rng.uniform(-1, 1)
        dq = model.configuration_rate(q, v, roll_rate)
        twist = _body_twist(model.tip_pose(q), model.tip_pose(q + h * dq),
                            model.tip_pose(q - h * dq), h)
        np.testing.assert_allclose(twist[:3], v, atol=1e-9)  # v^t_t as commanded
        l = q[2]
        np.testing.assert_allclose(twist[3:5], [-v[1] / l, v[0] / l], atol=1e-8)  # pivoting
        assert np.isclose(twist[5], roll_rate, atol=1e-8)


def test_configuration_rate_is_singular_at_zero_insertion():
    with pytest.raises(np.linalg.LinAlgError):
        EndoscopeModel().configuration_rate([0.1, 0.1, 0.0], [0.01, 0, 0])


def test_shaft_angles_and_endoscope_q_invert_the_chain():
    model = EndoscopeModel(np.deg2rad(30.0), (0.0, 0.002, 0.0))
    rng = np.random.default_rng(3)
    qs = np.column_stack([rng.uniform(-1.2, 1.2, 50), rng.uniform(-1.2, 1.2, 50),
                          rng.uniform(0.01, 0.3, 50), rng.uniform(-3.0, 3.0, 50)])
    positions = np.array([model.tip_position(q) for q in qs])
    np.testing.assert_allclose(shaft_angles(positions), qs[:, :3], atol=1e-12)
    for q in qs:
        X = model.tip_pose(q)
        np.testing.assert_allclose(shaft_angles(X[:3, 3]), q[:3], atol=1e-12)
        np.testing.assert_allclose(endoscope_q(X[:3, 3], X[:3, :3]), q, atol=1e-12)


def test_camera_twist_is_twist_transform_and_tip_twist_inverts_it():
    model = EndoscopeModel(np.deg2rad(30.0), (0.001, 0.002, 0.003))
    X_TC = model.X_TC
    rng = np.random.default_rng(4)
    for _ in range(10):
        v, w = rng.normal(size=3), rng.normal(size=3)
        # in {t}: the matrix and the function agree
        np.testing.assert_allclose(camera_twist(v, w, X_TC[:3, :3], X_TC[:3, 3]),
                                   twist_transform(X_TC) @ np.concatenate([v, w]), atol=1e-12)
        # in {i}, and back
        X_IT = model.tip_pose([0.3, -0.2, 0.1, 0.5])
        X_IC = X_IT @ X_TC
        p_TC_I = X_IC[:3, 3] - X_IT[:3, 3]
        twist = camera_twist(v, w, X_IC[:3, :3], p_TC_I)
        v_back, w_back = tip_twist(twist, X_IC[:3, :3], p_TC_I)
        np.testing.assert_allclose(v_back, v, atol=1e-12)
        np.testing.assert_allclose(w_back, w, atol=1e-12)
