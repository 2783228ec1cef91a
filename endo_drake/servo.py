"""Visual servoing laws for an endoscope through an incision (the paper, "Visual servoing with
generalized endoscope model" and "Hybrid PBVS and 3D IBVS").

All laws return v^t_t, the desired linear velocity of the tip of the straight shaft, expressed
in {t}, m/s. Twists are [v; w]. s and s* are points in the camera frame {c}, m (z > 0 in front
of the camera); normalized image coordinates are s_n = (x/z, y/z).

Pure numpy; no Drake.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from endo_drake.kinematics import (
    EndoscopeModel,
    ViewUnreachableError,
    as_finite_vector,
    skew,
    twist_transform,
)

ArrayLike = Sequence[float] | np.ndarray

METHODS = ("ibvs", "ibvs_dc", "ibvs_3d", "pbvs", "hybrid")

__all__ = [
    "METHODS",
    "PointBehindCameraError",
    "ServoCommand",
    "hybrid_weight",
    "incision_jacobian",
    "interaction_2d",
    "interaction_3d",
    "interaction_depth",
    "servo_command",
    "tip_velocity",
    "twist_transform",
]


class PointBehindCameraError(ValueError):
    """A servo input point (s or s*) lies on or behind the camera's image plane (z <= 0): no
    law is defined there. A ValueError, so callers that check inputs catch it as before."""


def _point(name: str, s: ArrayLike) -> np.ndarray:
    s = as_finite_vector(name, s, 3)
    if s[2] <= 0.0:
        raise PointBehindCameraError(
            f"{name} must lie in front of the camera (z > 0), got z = {s[2]} m")
    return s


def interaction_2d(s: ArrayLike) -> np.ndarray:
    """L_2D (2x6): d(s_n)/dt = L_2D t^c_c for a fixed point at s (in {c}, m)."""
    x, y, z = _point("s", s)
    xn, yn = x / z, y / z
    return np.array([
        [-1.0 / z, 0.0, xn / z, xn * yn, -(1.0 + xn**2), yn],
        [0.0, -1.0 / z, yn / z, 1.0 + yn**2, -xn * yn, -xn],
    ])


def interaction_depth(s: ArrayLike) -> np.ndarray:
    """L_z (1x6): dz/dt = L_z t^c_c for a fixed point at s (in {c}, m)."""
    x, y, _ = as_finite_vector("s", s, 3)
    return np.array([[0.0, 0.0, -1.0, -y, x, 0.0]])


def interaction_3d(s: ArrayLike) -> np.ndarray:
    """L_3D = [-I, [s]x] (3x6): ds/dt = L_3D t^c_c for a fixed point at s (in {c}, m)."""
    return np.hstack([-np.eye(3), skew(as_finite_vector("s", s, 3))])


def incision_jacobian(l: float) -> np.ndarray:
    """J_i (6x3): v^t_t -> t^t_t for a shaft inserted a length l (m) through the incision.

    The incision point, at -l e3 in {t}, stays fixed, and there is no roll about the shaft.
    """
    if not np.isfinite(l) or l <= 0.0:
        raise ValueError(f"inserted length l must be > 0 m, got {l}")
    J = np.zeros((6, 3))
    J[:3, :3] = np.eye(3)
    J[3, 1] = -1.0 / l
    J[4, 0] = 1.0 / l
    return J


def hybrid_weight(image_error: float, blend: tuple[float, float] = (0.6, 0.3)) -> float:
    """w of 3D IBVS in the hybrid law: 0 for ||e_n|| >= blend[0], 1 for <= blend[1], linear."""
    start, end = blend
    return float(np.clip((start - image_error) / (start - end), 0.0, 1.0))


@dataclasses.dataclass(frozen=True)
class ServoCommand:
    """One evaluation of a servo law.

    Attributes:
        v: v^t_t, the commanded tip velocity in {t}, m/s, after the speed limit.
        method: the law that was asked for.
        weight: share of 3D IBVS in the command (hybrid's w; 1 for ibvs_3d, 0 for pbvs).
        image_error: ||e_n||, the normalized image error.
        saturated: True when the speed limit scaled v down.
        view_solved: False when pbvs/hybrid could not solve the view and fell back to 3D IBVS.
    """

    v: np.ndarray
    method: str
    weight: float
    image_error: float
    saturated: bool
    view_solved: bool = True


def _gain(gain: float | ArrayLike, n: int) -> np.ndarray:
    """Diagonal gain (n,) from a scalar or a 3-vector (errors with n = 2 use its first two)."""
    g = np.asarray(gain, dtype=float).reshape(-1)
    if g.size not in (1, 3) or not np.all(np.isfinite(g)) or np.any(g <= 0.0):
        raise ValueError(f"gain must be a positive scalar or 3-vector (1/s), got {g.tolist()}")
    return np.full(n, g[0]) if g.size == 1 else g[:n]


def _image_error(s: np.ndarray, s_star: np.ndarray) -> np.ndarray:
    return s[:2] / s[2] - s_star[:2] / s_star[2]


def _constrained(L: np.ndarray, model: EndoscopeModel, l: float) -> np.ndarray:
    """L' = L J^c_t J_i: an interaction matrix in terms of v^t_t."""
    return L @ twist_transform(model.X_TC) @ incision_jacobian(l)


def _ibvs(s, s_star, q, model, gain) -> np.ndarray:
    L = _constrained(interaction_2d(s), model, q[2])
    return -np.linalg.pinv(L) @ (_gain(gain, 2) * _image_error(s, s_star))


def _ibvs_dc(s, s_star, q, model, gain) -> np.ndarray:
    L = _constrained(np.vstack([interaction_2d(s), interaction_depth(s)]), model, q[2])
    e = np.append(_image_error(s, s_star), s[2] - s_star[2])
    return -np.linalg.pinv(L) @ (_gain(gain, 3) * e)


def _ibvs_3d(s, s_star, q, model, gain) -> np.ndarray:
    L = _constrained(interaction_3d(s), model, q[2])
    return -np.linalg.pinv(L) @ (_gain(gain, 3) * (s - s_star))


def _pbvs(s, s_star, q, model, gain) -> np.ndarray:
    """Raises ViewUnreachableError when the view cannot be solved."""
    p_I = (model.camera_pose(q) @ np.append(s, 1.0))[:3]
    roll = q[3] if q.size == 4 else 0.0
    q_star = model.solve_view(p_I, s_star, roll=roll)
    e_I = model.tip_position(q) - model.tip_position(q_star)
    return -model.tip_rotation(q).T @ (_gain(gain, 3) * e_I)


_LAWS = {"ibvs": _ibvs, "ibvs_dc": _ibvs_dc, "ibvs_3d": _ibvs_3d}


def servo_command(method: str, s: ArrayLike, s_star: ArrayLike, q: ArrayLike,
                  model: EndoscopeModel, gain: float | ArrayLike,
                  v_max: float | None = 0.02,
                  blend: tuple[float, float] = (0.6, 0.3)) -> ServoCommand:
    """Evaluate a servo law; see tip_velocity for the arguments. Returns a ServoCommand.

    When pbvs or hybrid cannot solve the view (ViewUnreachableError), the command falls back
    to 3D IBVS, which is defined wherever l > 0 and moves s towards s* locally; the speed
    limit still applies and ServoCommand.view_solved is False.
    """
    if method not in METHODS:
        raise ValueError(f"unknown servo method {method!r}; choose one of {', '.join(METHODS)}")
    s = _point("s", s)
    s_star = _point("s_star", s_star)
    q = as_finite_vector("q", q, (3, 4))
    if q[2] <= 0.0:
        raise ValueError(f"q[2] (inserted length l) must be > 0 m, got {q[2]}")
    if v_max is not None and not (np.isfinite(v_max) and v_max > 0.0):
        raise ValueError(f"v_max must be > 0 m/s or None, got {v_max}")
    if not (len(blend) == 2 and blend[0] > blend[1] >= 0.0):
        raise ValueError(f"blend must be (start, end) with start > end >= 0, got {blend}")
    _gain(gain, 3)  # validate once, whatever the law

    image_error = float(np.linalg.norm(_image_error(s, s_star)))
    view_solved = True
    if method in _LAWS:
        v = _LAWS[method](s, s_star, q, model, gain)
        weight = 1.0 if method == "ibvs_3d" else 0.0
    else:
        weight = 0.0 if method == "pbvs" else hybrid_weight(image_error, blend)
        try:
            v_pbvs = _pbvs(s, s_star, q, model, gain) if weight < 1.0 else np.zeros(3)
        except ViewUnreachableError:
            view_solved, weight = False, 1.0
            v_pbvs = np.zeros(3)
        v_3d = _ibvs_3d(s, s_star, q, model, gain) if weight > 0.0 else np.zeros(3)
        v = (1.0 - weight) * v_pbvs + weight * v_3d

    speed = float(np.linalg.norm(v))
    saturated = v_max is not None and speed > v_max
    if saturated:
        v = v * (v_max / speed)
    return ServoCommand(v=v, method=method, weight=weight, image_error=image_error,
                        saturated=saturated, view_solved=view_solved)


def tip_velocity(method: str, s: ArrayLike, s_star: ArrayLike, q: ArrayLike,
                 model: EndoscopeModel, gain: float | ArrayLike,
                 v_max: float | None = 0.02,
                 blend: tuple[float, float] = (0.6, 0.3)) -> np.ndarray:
    """v^t_t (3,), m/s in {t}: the tip velocity that servos s (in {c}) towards s_star.

    Args:
        method: "ibvs" (image error only), "ibvs_dc" (image + decoupled depth), "ibvs_3d"
            (the 3D point), "pbvs" (the tip towards the configuration solve_view gives) or
            "hybrid" ((1 - w) pbvs + w ibvs_3d, w from ||e_n|| between blend[0] and blend[1]).
        s, s_star: current and desired position of the target in {c}, m.
        q: (theta1, theta2, l[, roll]) of the endoscope (kinematics.EndoscopeModel).
        model: the endoscope geometry.
        gain: lambda, 1/s; a 3-vector is a diagonal gain on the law's error components
            (x, y, depth for the image laws, whose 2D error uses the first two; x, y, z of {i}
            for pbvs).
        v_max: speed limit, m/s; ||v|| above it is scaled down to v_max. None: no limit.
        blend: the hybrid's (start, end) of the PBVS -> 3D IBVS transition in ||e_n||.

    Raises:
        ValueError: unknown method, non-finite input, a point not in front of the camera,
            l <= 0, or a bad gain, speed limit or blend.
    """
    return servo_command(method, s, s_star, q, model, gain, v_max, blend).v
