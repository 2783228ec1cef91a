"""The paper's generalized endoscope model (the paper, "Generalized endoscope model",
Appendix A).

Frames (docs/design.md, "Frames and conventions"): {i} the incision frame, its z axis the
inward normal of the body wall; {t} the distal tip of the straight shaft, z along the shaft;
{c} the camera (OpenCV: z forward, x right, y down). Poses are 4x4 homogeneous arrays X_AB
(frame B in frame A), metres.

Configuration q = (theta1, theta2, l[, roll]):
    X_IT(q) = [R_y(theta1) R_x(theta2) R_z(roll) | l R_y(theta1) R_x(theta2) e3]
    X_TC    = [R_x(oblique_angle) | camera_offset]
At q = 0 the tip frame coincides with the incision frame. The paper's model has three joints;
the optional fourth, roll about the shaft, is ours: roll = 0 is the paper's chain, whose x axis
stays in the x-z plane of {i} (the level horizon of an ideal horizon controller).

Pure numpy; no Drake.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

ArrayLike = Sequence[float] | np.ndarray

__all__ = [
    "EndoscopeModel",
    "ViewUnreachableError",
    "as_finite_vector",
    "camera_twist",
    "cross3",
    "endoscope_q",
    "homogeneous",
    "roll_angle",
    "rot_x",
    "rot_y",
    "rot_z",
    "shaft_angles",
    "skew",
    "tip_twist",
    "twist_transform",
]


class ViewUnreachableError(ValueError):
    """No configuration with l > 0 puts the point at the desired position in the camera."""


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix about x by `angle` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation matrix about y by `angle` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix about z by `angle` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cross3(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """a x b of two 3-vectors (np.cross is slow for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def skew(p: ArrayLike) -> np.ndarray:
    """The skew-symmetric matrix [p]x with [p]x @ a == cross(p, a)."""
    x, y, z = np.asarray(p, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def homogeneous(R: np.ndarray, p: ArrayLike) -> np.ndarray:
    """The 4x4 transform with rotation R (3x3) and translation p (3,)."""
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


def _wrap(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return float(-np.remainder(-angle + np.pi, 2.0 * np.pi) + np.pi)


def as_finite_vector(name: str, value: ArrayLike, size: int | tuple[int, ...]) -> np.ndarray:
    """`value` as a flat float array of one of the allowed sizes; ValueError naming `name`."""
    v = np.asarray(value, dtype=float).reshape(-1)
    sizes = (size,) if isinstance(size, int) else size
    if v.size not in sizes:
        raise ValueError(f"{name} must have {' or '.join(map(str, sizes))} entries, got {v.size}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    return v


def shaft_angles(p: ArrayLike) -> np.ndarray:
    """(theta1, theta2, length) with R_y(theta1) R_x(theta2) (0, 0, length) = p: the pivot
    angles (rad) and length (m) of a shaft from the origin to p, the inverse of the chain of
    EndoscopeModel.tip_position (and of a grasper's pivot about its trocar). p of shape (3,)
    or (n, 3) gives (3,) or (n, 3); theta2 is in [-pi/2, pi/2]."""
    P = np.asarray(p, float)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    return np.stack([np.arctan2(x, z), np.arctan2(-y, np.hypot(x, z)),
                     np.sqrt(x * x + y * y + z * z)], axis=-1)


def roll_angle(R_IT: np.ndarray) -> float:
    """Roll of the shaft: the angle of {t}'s x axis from the paper's roll-free chain, rad.

    The roll-free chain R_y(th1) R_x(th2) keeps x_t in the x-z plane of {i}; roll rotates it
    about z_t (EndoscopeModel). In plain floats: the fixture's 500 Hz path."""
    z = R_IT[:, 2]
    th1 = math.atan2(z[0], z[2])  # shaft_angles(z)[0], written out
    c, s = math.cos(th1), math.sin(th1)
    # x0 = R_y(th1) R_x(th2) e_x = (c, 0, -s) (no th2 in it); y0 = z x x0
    y0 = (z[1] * -s, z[2] * c - z[0] * -s, -z[1] * c)
    x = R_IT[:, 0]
    return math.atan2(x[0] * y0[0] + x[1] * y0[1] + x[2] * y0[2], x[0] * c - x[2] * s)


def endoscope_q(p_IT: ArrayLike, R_IT: np.ndarray) -> np.ndarray:
    """q = (theta1, theta2, l, roll) of the endoscope model from the tip pose in {i} (the
    inverse of EndoscopeModel.tip_pose for l > 0 and |theta2| < pi/2)."""
    return np.append(shaft_angles(p_IT), roll_angle(np.asarray(R_IT, float)))


def twist_transform(X_TC: np.ndarray) -> np.ndarray:
    """J^c_t (6x6): the twist [v; w] of {t} in {t} -> the twist of {c} in {c}, for the rigid
    X_TC (4x4): the matrix of camera_twist with {t} as the common frame."""
    X_TC = np.asarray(X_TC, dtype=float)
    if X_TC.shape != (4, 4) or not np.all(np.isfinite(X_TC)):
        raise ValueError(f"X_TC must be a finite 4x4 transform, got shape {X_TC.shape}")
    R_ct = X_TC[:3, :3].T
    J = np.zeros((6, 6))
    J[:3, :3] = R_ct
    J[:3, 3:] = -R_ct @ skew(X_TC[:3, 3])
    J[3:, 3:] = R_ct
    return J


def camera_twist(v_AT: ArrayLike, w_AT: ArrayLike, R_AC: np.ndarray, p_TC_A: ArrayLike
                 ) -> np.ndarray:
    """[v; w] of the camera {c} expressed in {c} (m/s, rad/s), from the velocity of a point T
    of the same rigid body and the body's angular velocity, both in a frame A, the camera's
    orientation R_AC and its offset from T, p_TC, expressed in A. (The one rigid-body shift
    of the project: the stations, the hardware link and the servo's J^c_t use it.)"""
    R_CA = np.asarray(R_AC).T
    return np.concatenate([R_CA @ (np.asarray(v_AT) + cross3(w_AT, p_TC_A)),
                           R_CA @ np.asarray(w_AT)])


def tip_twist(twist_C: np.ndarray, R_AC: np.ndarray, p_TC_A: ArrayLike
              ) -> tuple[np.ndarray, np.ndarray]:
    """(v_AT, w_AT) in A from the camera's [v; w] in {c}: camera_twist's inverse."""
    w_A = R_AC @ twist_C[3:]
    return R_AC @ twist_C[:3] - cross3(w_A, p_TC_A), w_A


@dataclasses.dataclass(frozen=True)
class EndoscopeModel:
    """A rigid endoscope through an incision: straight shaft plus a camera at an offset.

    Args:
        oblique_angle: rotation of the camera about the tip's x axis, rad (30 deg Tipcam).
        camera_offset: p^t_c, the camera's optical centre in {t}, m (bent tips, stereo lens).
    """

    oblique_angle: float = float(np.deg2rad(30.0))
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        offset = as_finite_vector("camera_offset", self.camera_offset, 3)
        if not np.isfinite(self.oblique_angle):
            raise ValueError(f"oblique_angle must be finite, got {self.oblique_angle}")
        object.__setattr__(self, "oblique_angle", float(self.oblique_angle))
        object.__setattr__(self, "camera_offset", tuple(float(x) for x in offset))
        object.__setattr__(self, "_X_TC", homogeneous(rot_x(self.oblique_angle), offset))

    @property
    def X_TC(self) -> np.ndarray:
        """The camera frame in the tip frame, 4x4."""
        return self._X_TC.copy()

    @staticmethod
    def tip_rotation(q: ArrayLike) -> np.ndarray:
        """R_IT(q) = R_y(theta1) R_x(theta2) R_z(roll), the tip frame's orientation in {i}."""
        return EndoscopeModel.tip_pose_unchecked(as_finite_vector("q", q, (3, 4)))[:3, :3]

    @staticmethod
    def tip_pose_unchecked(q: np.ndarray) -> np.ndarray:
        """tip_pose of a q already known to be a finite float array of size 3 or 4: the
        product of the rotations written out (the loops' 100 Hz path)."""
        c1, s1 = math.cos(q[0]), math.sin(q[0])
        c2, s2 = math.cos(q[1]), math.sin(q[1])
        c3, s3 = (math.cos(q[3]), math.sin(q[3])) if len(q) == 4 else (1.0, 0.0)
        l = float(q[2])
        return np.array([
            [c1 * c3 + s1 * s2 * s3, s1 * s2 * c3 - c1 * s3, s1 * c2, l * (s1 * c2)],
            [c2 * s3, c2 * c3, -s2, -l * s2],
            [c1 * s2 * s3 - s1 * c3, s1 * s3 + c1 * s2 * c3, c1 * c2, l * (c1 * c2)],
            [0.0, 0.0, 0.0, 1.0]])

    @staticmethod
    def tip_position(q: ArrayLike) -> np.ndarray:
        """p^i_t(q) = l (sin th1 cos th2, -sin th2, cos th1 cos th2), m."""
        q = as_finite_vector("q", q, (3, 4))
        return EndoscopeModel.tip_pose_unchecked(q)[:3, 3].copy()

    def tip_pose(self, q: ArrayLike) -> np.ndarray:
        """X_IT(q), 4x4, for q = (theta1, theta2, l[, roll])."""
        return self.tip_pose_unchecked(as_finite_vector("q", q, (3, 4)))

    def camera_pose(self, q: ArrayLike) -> np.ndarray:
        """X_IC(q) = X_IT(q) X_TC, 4x4."""
        return self.tip_pose(q) @ self._X_TC

    def view_solutions(self, p_I: ArrayLike, s_star: ArrayLike, roll: float = 0.0) -> np.ndarray:
        """All real (theta1, theta2, l) with camera_pose(q) @ [s_star, 1] == [p_I, 1].

        Appendix A's problem, solved in closed form: with w = R_z(roll)(R_x(alpha) s* + p^t_c)
        the condition is R_y(th1) R_x(th2) (w + l e3) = p_I. Rotations keep length, so
        |w + l e3| = |p_I| gives l = -w_z +- sqrt(|p_I|^2 - w_x^2 - w_y^2); the x row gives
        p_x cos th1 - p_z sin th1 = w_x (two supplementary th1); th2 is then the plane rotation
        taking (w_y, w_z + l) to (p_y, p_x sin th1 + p_z cos th1). Up to four solutions,
        returned as rows of an (n, 3) array, n in {0, 2, 4}; l may be <= 0 in some of them.
        """
        p = as_finite_vector("p_I", p_I, 3)
        w = rot_z(roll) @ (rot_x(self.oblique_angle) @ as_finite_vector("s_star", s_star, 3)
                           + np.asarray(self.camera_offset))
        rho = np.hypot(p[0], p[2])
        h_sq = p @ p - w[0] ** 2 - w[1] ** 2
        scale = max(np.linalg.norm(p), np.linalg.norm(w), 1e-12)
        tol = 1e-12 * scale
        if rho + tol < abs(w[0]) or h_sq < -tol * scale:
            return np.zeros((0, 3))
        if rho <= tol:  # p on the y axis of {i} (and w_x == 0): theta1 is free, take 0
            theta1s = [0.0]
        else:
            phi = np.arctan2(p[2], p[0])
            delta = np.arccos(np.clip(w[0] / rho, -1.0, 1.0))
            theta1s = [_wrap(-phi + delta), _wrap(-phi - delta)]
        root = np.sqrt(max(h_sq, 0.0))
        solutions = []
        for h in (root, -root):
            for th1 in theta1s:
                r = p[0] * np.sin(th1) + p[2] * np.cos(th1)
                a_y, a_z = w[1], h
                th2 = np.arctan2(a_y * r - a_z * p[1], a_y * p[1] + a_z * r)
                solutions.append((th1, _wrap(th2), h - w[2]))
        return np.unique(np.round(np.array(solutions), 15), axis=0)

    def solve_view(self, p_I: ArrayLike, s_star: ArrayLike, roll: float = 0.0) -> np.ndarray:
        """q* = (theta1*, theta2*, l*): the camera then sees p_I (in {i}) at s_star (in {c}).

        Of the up to four solutions (view_solutions) it keeps those with l* > 0 whose tip is
        inside the body (cos theta1* cos theta2* > 0: z of the tip in {i} positive) and returns
        the one with the smallest theta1*^2 + theta2*^2. `roll` is the shaft roll the camera
        will have (0 for the paper's model).

        Raises:
            ViewUnreachableError: no such solution, e.g. the point is closer to the incision
                than the desired view allows, or outside the body wall.
        """
        solutions = self.view_solutions(p_I, s_star, roll)
        inside = np.cos(solutions[:, 0]) * np.cos(solutions[:, 1]) > 0.0
        valid = solutions[(solutions[:, 2] > 0.0) & inside]
        if valid.size == 0:
            raise ViewUnreachableError(
                f"no endoscope configuration with l > 0 and the tip inside the body shows "
                f"p_I={np.round(p_I, 6).tolist()} m at s*={np.round(s_star, 6).tolist()} m "
                f"(real solutions: {len(solutions)}, none valid)")
        best = np.argmin(valid[:, 0] ** 2 + valid[:, 1] ** 2)
        return valid[best].copy()

    def configuration_rate(self, q: ArrayLike, v_tip: ArrayLike, roll_rate: float = 0.0
                           ) -> np.ndarray:
        """dq/dt (4,) when the tip moves with linear velocity v_tip (v^t_t, in {t}, m/s).

        The shaft pivots about the incision, so its angular velocity is that of J_i plus
        `roll_rate`, the angular velocity about the shaft (rad/s, z of {t}). The chain's own
        roll coordinate then moves by roll_rate + dtheta1 sin(theta2); roll_rate =
        -dtheta1 sin(theta2) keeps roll constant (an ideal horizon controller).

        Raises:
            np.linalg.LinAlgError: at l = 0 or theta2 = +-pi/2, where the chain is singular.
        """
        q = as_finite_vector("q", q, (3, 4))
        th1, th2, l = q[:3]
        s1, c1, s2, c2 = np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)
        J_p = np.array([
            [l * c1 * c2, -l * s1 * s2, s1 * c2],
            [0.0, -l * c2, -s2],
            [-l * s1 * c2, -l * c1 * s2, c1 * c2],
        ])
        v_I = self.tip_rotation(q) @ as_finite_vector("v_tip", v_tip, 3)
        dq = np.linalg.solve(J_p, v_I)
        return np.array([dq[0], dq[1], dq[2], roll_rate + dq[0] * s2])
