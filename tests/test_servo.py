"""Interaction matrices, Jacobians and the five servo laws."""

import numpy as np
import pytest
from scipy.linalg import expm

from endo_drake.kinematic_sim import simulate_servo
from endo_drake.kinematics import EndoscopeModel, homogeneous, rot_x, rot_y, rot_z, skew
from endo_drake.servo import (
    METHODS,
    hybrid_weight,
    incision_jacobian,
    interaction_2d,
    interaction_3d,
    interaction_depth,
    servo_command,
    tip_velocity,
    twist_transform,
)


def _hat(twist: np.ndarray) -> np.ndarray:
    X = np.zeros((4, 4))
    X[:3, :3] = skew(twist[3:])
    X[:3, 3] = twist[:3]
    return X


def _random_pose(rng) -> np.ndarray:
    R = rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-1.5, 1.5)) @ rot_x(rng.uniform(-3, 3))
    return homogeneous(R, rng.uniform(-0.05, 0.05, 3))


def _twist_fd(X_of_t, h=1e-6) -> np.ndarray:
    """Body twist [v; w] of X(t) at t = 0 by central differences."""
    dX = np.linalg.inv(X_of_t(0.0)) @ (X_of_t(h) - X_of_t(-h)) / (2 * h)
    return np.concatenate([dX[:3, 3], [dX[2, 1], dX[0, 2], dX[1, 0]]])


def test_interaction_matrices_match_a_moving_camera_seeing_a_fixed_point():
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(50):
        s = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.03, 0.2)])
        t_c = rng.uniform(-1, 1, 6) * np.array([0.05, 0.05, 0.05, 1, 1, 1])

        def point_in_camera(dt, s=s, t_c=t_c):  # the camera moves by exp(t_c dt); s stays
            X_C0_C = expm(_hat(t_c) * dt)
            return (np.linalg.inv(X_C0_C) @ np.append(s, 1.0))[:3]

        s_dot = (point_in_camera(h) - point_in_camera(-h)) / (2 * h)
        sn_dot = ((point_in_camera(h)[:2] / point_in_camera(h)[2])
                  - (point_in_camera(-h)[:2] / point_in_camera(-h)[2])) / (2 * h)
        np.testing.assert_allclose(interaction_3d(s) @ t_c, s_dot, atol=1e-8)
        np.testing.assert_allclose(interaction_2d(s) @ t_c, sn_dot, atol=1e-7)
        np.testing.assert_allclose(interaction_depth(s) @ t_c, s_dot[2:], atol=1e-8)


def test_twist_transform_matches_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(30):
        X_IT, X_TC = _random_pose(rng), _random_pose(rng)
        t_t = rng.uniform(-1, 1, 6)
        t_c = _twist_fd(lambda dt, X_IT=X_IT, X_TC=X_TC, t_t=t_t:
                        X_IT @ expm(_hat(t_t) * dt) @ X_TC)
        np.testing.assert_allclose(twist_transform(X_TC) @ t_t, t_c, atol=1e-8)
    np.testing.assert_allclose(twist_transform(np.eye(4)), np.eye(6))


def test_incision_jacobian_matches_the_kinematics_and_fixes_the_incision():
    rng = np.random.default_rng(2)
    model = EndoscopeModel(np.deg2rad(30), (0.001, -0.002, 0.003))
    for _ in range(30):
        q = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(0.02, 0.2),
                      rng.uniform(-3, 3)])
        v = rng.uniform(-0.02, 0.02, 3)
        J = incision_jacobian(q[2])
        twist = J @ v
        # The shaft's material point at the incision (-l e3 in {t}) slides only along the shaft.
        v_at_incision = twist[:3] + np.cross(twist[3:], [0.0, 0.0, -q[2]])
        np.testing.assert_allclose(v_at_incision[:2], 0.0, atol=1e-15)
        # The endoscope moving under the incision constraint (with no roll rate) has this twist.
        dq = model.configuration_rate(q, v, roll_rate=0.0)
        t_fd = _twist_fd(lambda dt, q=q, dq=dq: model.tip_pose(q + dt * dq))
        np.testing.assert_allclose(t_fd, twist, atol=1e-8)
        # The camera's twist, from the forward kinematics, is J^c_t J_i v.
        c_fd = _twist_fd(lambda dt, q=q, dq=dq: model.camera_pose(q + dt * dq))
        np.testing.assert_allclose(c_fd, twist_transform(model.X_TC) @ twist, atol=1e-8)
        # ... and the incision point stays on the shaft line.
        p_I_in_t = np.linalg.inv(model.tip_pose(q + 1e-4 * dq))[:3, 3]
        assert np.linalg.norm(p_I_in_t[:2]) < 1e-10


def _errors(method, traj, model, p_I, s_star):
    """The error each law drives to zero exponentially, per sample."""
    s = traj.s
    e_n = s[:, :2] / s[:, 2:3] - s_star[:2] / s_star[2]
    if method == "ibvs":
        return e_n
    if method == "ibvs_dc":
        return np.hstack([e_n, s[:, 2:3] - s_star[2]])
    if method == "ibvs_3d":
        return s - s_star
    tip_star = model.tip_position(model.solve_view(p_I, s_star))
    return traj.tip_I - tip_star


@pytest.mark.parametrize("method", ["ibvs", "ibvs_dc", "ibvs_3d", "pbvs"])
@pytest.mark.parametrize("gain", [0.5, 2.0])
def test_each_law_decays_its_error_with_time_constant_one_over_gain(method, gain):
    model = EndoscopeModel(np.deg2rad(30), (0.0, 0.001, 0.002))
    q0 = np.array([0.1, -0.05, 0.09, 0.0])
    s0, s_star = np.array([0.02, -0.015, 0.075]), np.array([0.0, 0.0, 0.08])
    p_I = (model.camera_pose(q0) @ np.append(s0, 1.0))[:3]
    tau = 1.0 / gain
    # The image laws assume no roll about the shaft (J_i); PBVS assumes the paper's chain.
    horizon = "level" if method == "pbvs" else "free"
    traj = simulate_servo(method, model, q0, p_I, s_star, gain, v_max=None,
                          duration=2 * tau, dt=tau / 200, horizon=horizon)
    e = _errors(method, traj, model, p_I, s_star)
    for k, n_tau in ((100, 0.5), (200, 1.0), (400, 2.0)):
        np.testing.assert_allclose(e[k], e[0] * np.exp(-n_tau), rtol=1e-4,
                                   atol=1e-7 * np.abs(e[0]).max())


def test_diagonal_gain_scales_each_error_component():
    model = EndoscopeModel()
    q = np.array([0.1, 0.2, 0.1])
    s, s_star = np.array([0.01, 0.02, 0.07]), np.array([0.0, 0.0, 0.08])
    gain = np.array([1.0, 2.0, 3.0])
    L3 = interaction_3d(s) @ twist_transform(model.X_TC) @ incision_jacobian(q[2])
    v = tip_velocity("ibvs_3d", s, s_star, q, model, gain, v_max=None)
    np.testing.assert_allclose(L3 @ v, -gain * (s - s_star), atol=1e-12)
    L2 = interaction_2d(s) @ twist_transform(model.X_TC) @ incision_jacobian(q[2])
    v = tip_velocity("ibvs", s, s_star, q, model, gain, v_max=None)
    np.testing.assert_allclose(L2 @ v, -gain[:2] * (s[:2] / s[2]), atol=1e-12)
    v_scalar = tip_velocity("pbvs", s, s_star, q, model, 2.0, v_max=None)
    v_diag = tip_velocity("pbvs", s, s_star, q, model, [2.0, 2.0, 2.0], v_max=None)
    np.testing.assert_allclose(v_scalar, v_diag)


def test_hybrid_blends_pbvs_into_3d_ibvs_with_the_image_error():
    assert hybrid_weight(0.7) == 0.0 and hybrid_weight(0.6) == 0.0
    assert hybrid_weight(0.3) == 1.0 and hybrid_weight(0.1) == 1.0
    assert np.isclose(hybrid_weight(0.45), 0.5)
    model = EndoscopeModel()
    q, s_star = np.array([0.05, -0.1, 0.1]), np.array([0.0, 0.0, 0.08])
    for x_n in (0.8, 0.5, 0.4, 0.2):
        s = np.array([x_n * 0.07, 0.0, 0.07])
        cmd = servo_command("hybrid", s, s_star, q, model, 1.5, v_max=None)
        w = hybrid_weight(np.linalg.norm(s[:2] / s[2]))
        assert np.isclose(cmd.weight, w)
        expected = ((1 - w) * tip_velocity("pbvs", s, s_star, q, model, 1.5, v_max=None)
                    + w * tip_velocity("ibvs_3d", s, s_star, q, model, 1.5, v_max=None))
        np.testing.assert_allclose(cmd.v, expected, atol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_speed_limit_is_never_exceeded_and_keeps_the_direction(method):
    rng = np.random.default_rng(METHODS.index(method))
    model = EndoscopeModel(np.deg2rad(30), (0.0, 0.0, 0.001))
    for _ in range(300):
        q = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(0.03, 0.2)])
        s = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.02, 0.2)])
        s_star = np.array([0.0, 0.0, rng.uniform(0.04, 0.12)])
        gain = rng.uniform(0.1, 50.0, 3) if rng.random() < 0.5 else rng.uniform(0.1, 50.0)
        v_max = rng.uniform(0.001, 0.05)
        free = servo_command(method, s, s_star, q, model, gain, v_max=None)
        cmd = servo_command(method, s, s_star, q, model, gain, v_max=v_max)
        speed = np.linalg.norm(cmd.v)
        assert np.all(np.isfinite(cmd.v))
        assert speed <= v_max * (1 + 1e-12)
        if np.linalg.norm(free.v) > v_max:
            assert cmd.saturated and np.isclose(speed, v_max)
            np.testing.assert_allclose(cmd.v / speed, free.v / np.linalg.norm(free.v))
        else:
            assert not cmd.saturated
            np.testing.assert_allclose(cmd.v, free.v)


@pytest.mark.parametrize("method", ["pbvs", "hybrid"])
def test_unsolvable_view_falls_back_to_3d_ibvs(method):
    model = EndoscopeModel()
    q = np.array([0.0, 0.0, 0.02])
    # The target sits by the incision (||e_n|| = 0.8, so hybrid asks PBVS too): no view has it
    # 8 cm in front of the camera.
    s, s_star = np.array([0.004, 0.0, 0.005]), np.array([0.0, 0.0, 0.08])
    cmd = servo_command(method, s, s_star, q, model, 1.0, v_max=0.02)
    assert not cmd.view_solved and cmd.weight == 1.0
    assert np.all(np.isfinite(cmd.v)) and np.linalg.norm(cmd.v) <= 0.02 * (1 + 1e-12)
    np.testing.assert_allclose(cmd.v, tip_velocity("ibvs_3d", s, s_star, q, model, 1.0))
    assert cmd.v[2] < 0.0  # it backs out to make room for the desired depth


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"method": "visual"}, "unknown servo method"),
    ({"s": [0.0, 0.0, -0.05]}, "in front of the camera"),
    ({"s": [np.nan, 0.0, 0.05]}, "s must be finite"),
    ({"s_star": [0.0, 0.0, 0.0]}, "s_star must lie in front"),
    ({"q": [0.0, 0.0, 0.0]}, "inserted length"),
    ({"q": [0.0, 0.1]}, "q must have 3 or 4 entries"),
    ({"gain": -1.0}, "gain must be a positive"),
    ({"gain": [1.0, 2.0]}, "gain must be a positive"),
    ({"v_max": 0.0}, "v_max must be > 0"),
    ({"blend": (0.3, 0.6)}, "blend must be"),
])
def test_bad_inputs_raise_clear_errors(kwargs, message):
    args = {"method": "hybrid", "s": [0.01, 0.0, 0.05], "s_star": [0.0, 0.0, 0.08],
            "q": [0.0, 0.0, 0.1], "model": EndoscopeModel(), "gain": 1.0, "v_max": 0.02,
            "blend": (0.6, 0.3)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        tip_velocity(**args)


def test_incision_jacobian_rejects_nonpositive_length():
    with pytest.raises(ValueError, match="l must be > 0"):
        incision_jacobian(0.0)
