"""Kinematic closed-loop simulation of a servo law on the endoscope model (no dynamics, no delay).

The endoscope follows the commanded tip velocity exactly while pivoting about the incision;
the target is a fixed point in {i}. This is the paper's simulation of the visual servoing
methods (the paper, "Simulation of visual servoing methods"). Pure numpy; no Drake.

Horizon modes (roll about the shaft is not the servo's to control):
  "level": an ideal horizon controller keeps the chain's roll coordinate constant (the paper's
           3-joint model; PBVS's solve_view is then exact).
  "free":  no roll rate at all, so the tip twist is exactly J_i v (the image laws' model).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from endo_drake.kinematics import EndoscopeModel, as_finite_vector
from endo_drake.servo import ServoCommand, servo_command

HORIZON_MODES = ("level", "free")

__all__ = ["HORIZON_MODES", "Trajectory", "convergence_time", "path_ratio", "simulate_servo"]


@dataclasses.dataclass
class Trajectory:
    """Samples of a simulated servo run, one row per time step.

    Attributes:
        t: time, s (N,).
        q: (theta1, theta2, l, roll) (N, 4).
        tip_I: p^i_t, tip position in {i}, m (N, 3).
        s: the target in {c}, m (N, 3).
        v: commanded v^t_t, m/s (N, 3).
        weight: the law's share of 3D IBVS (N,).
        view_solved: whether pbvs/hybrid solved the view (N,).
        image_error: ||e_n|| (N,).
        depth_error: z - z*, m (N,).
    """

    t: np.ndarray
    q: np.ndarray
    tip_I: np.ndarray
    s: np.ndarray
    v: np.ndarray
    weight: np.ndarray
    view_solved: np.ndarray
    image_error: np.ndarray
    depth_error: np.ndarray


def _target_in_camera(model: EndoscopeModel, q: np.ndarray, p_I: np.ndarray) -> np.ndarray:
    X_CI = np.linalg.inv(model.camera_pose(q))
    return X_CI[:3, :3] @ p_I + X_CI[:3, 3]


def simulate_servo(method: str, model: EndoscopeModel, q0: Sequence[float],
                   p_target_I: Sequence[float], s_star: Sequence[float],
                   gain: float | Sequence[float], v_max: float | None = None,
                   blend: tuple[float, float] = (0.6, 0.3), duration: float = 10.0,
                   dt: float = 0.005, horizon: str = "level") -> Trajectory:
    """Integrate q' = rate(q, servo(q)) with classical RK4 from q0 for `duration` seconds.

    Args:
        method, gain, v_max, blend: as servo.tip_velocity.
        model: endoscope geometry; q0: (theta1, theta2, l[, roll]) at t = 0.
        p_target_I: the fixed target in {i}, m; s_star: its desired position in {c}, m.
        dt: integration step, s. horizon: "level" or "free" (module docstring).

    Raises:
        ValueError: bad arguments, or the target leaves the half-space in front of the camera.
    """
    if horizon not in HORIZON_MODES:
        raise ValueError(f"horizon must be one of {HORIZON_MODES}, got {horizon!r}")
    if not (dt > 0.0 and duration > 0.0):
        raise ValueError(f"dt and duration must be > 0 s, got dt={dt}, duration={duration}")
    q = as_finite_vector("q0", q0, (3, 4))
    q = np.append(q, 0.0) if q.size == 3 else q.copy()
    p_I = as_finite_vector("p_target_I", p_target_I, 3)
    s_star = as_finite_vector("s_star", s_star, 3)

    def rate(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, ServoCommand]:
        s = _target_in_camera(model, q, p_I)
        cmd = servo_command(method, s, s_star, q, model, gain, v_max, blend)
        dq = model.configuration_rate(q, cmd.v)
        if horizon == "level":
            dq[3] = 0.0  # the horizon controller cancels the chain's roll
        return dq, s, cmd

    n = round(duration / dt) + 1
    rows = {k: [] for k in ("q", "tip", "s", "v", "w", "ok", "en", "ez")}
    for _ in range(n):
        k1, s, cmd = rate(q)
        rows["q"].append(q.copy())
        rows["tip"].append(model.tip_position(q))
        rows["s"].append(s)
        rows["v"].append(cmd.v)
        rows["w"].append(cmd.weight)
        rows["ok"].append(cmd.view_solved)
        rows["en"].append(cmd.image_error)
        rows["ez"].append(s[2] - s_star[2])
        k2 = rate(q + 0.5 * dt * k1)[0]
        k3 = rate(q + 0.5 * dt * k2)[0]
        k4 = rate(q + dt * k3)[0]
        q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return Trajectory(t=np.arange(n) * dt, q=np.array(rows["q"]), tip_I=np.array(rows["tip"]),
                      s=np.array(rows["s"]), v=np.array(rows["v"]), weight=np.array(rows["w"]),
                      view_solved=np.array(rows["ok"]), image_error=np.array(rows["en"]),
                      depth_error=np.array(rows["ez"]))


def path_ratio(points: np.ndarray) -> float:
    """Length of the polyline through `points` (N, 3) over its chord; 1.0 is a straight line.

    Returns 1.0 for a path that does not move (chord and length both below 1e-12 m).
    """
    points = np.asarray(points, dtype=float)
    length = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
    chord = float(np.linalg.norm(points[-1] - points[0]))
    if chord < 1e-12:
        return 1.0 if length < 1e-12 else float("inf")
    return length / chord


def convergence_time(traj: Trajectory, image_tol: float = 0.01,
                     depth_tol: float | None = 0.001) -> float:
    """First time after which ||e_n|| <= image_tol and |z - z*| <= depth_tol (m) for good.

    depth_tol None checks the image error only. Returns inf when it never converges.
    """
    ok = traj.image_error <= image_tol
    if depth_tol is not None:
        ok &= np.abs(traj.depth_error) <= depth_tol
    if not ok[-1]:
        return float("inf")
    bad = np.flatnonzero(~ok)
    return float(traj.t[bad[-1] + 1]) if bad.size else float(traj.t[0])
