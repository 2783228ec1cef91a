"""Grasper kinematics about its trocar (sdf/grasper.sdf): joint values for a wanted tip.

The chain pivot_y, pivot_x, insertion is the endoscope's (theta1, theta2, l) chain: the wrist is
at d R_y(a) R_x(b) e3 in the trocar frame {g} (z into the body). Pure numpy.
"""

from __future__ import annotations

import numpy as np

from endo_drake.kinematics import as_finite_vector, shaft_angles

__all__ = ["JAW_LENGTH_M", "grasper_q", "grasper_q_many"]

#: Jaw length of sdf/grasper.sdf, m.
JAW_LENGTH_M = 0.015


def grasper_q(p_G_tip: np.ndarray, opening: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(pivot_y, pivot_x, insertion, roll, jaw_a, jaw_b) that put the closed jaws' end at
    p_G_tip (m, in {g}); `opening` (rad) opens each jaw by half of it.

    Raises:
        ValueError: the tip is not in front of the trocar (z <= 0) or too close to it.
    """
    p = as_finite_vector("p_G_tip", p_G_tip, 3)
    if p[2] <= 0.0 or np.linalg.norm(p) <= JAW_LENGTH_M + 0.01:
        raise ValueError(f"grasper tip {p.tolist()} m is not reachable through the trocar")
    direction = p / np.linalg.norm(p)
    a, b, d = shaft_angles(p - JAW_LENGTH_M * direction)
    return np.array([a, b, d, roll, opening / 2.0, opening / 2.0])


def grasper_q_many(P_G_tip: np.ndarray, opening: np.ndarray) -> np.ndarray:
    """grasper_q (roll 0) of many tips at once: P_G_tip (n, 3) m in {g}, opening (n,) rad
    -> (n, 6); equal to grasper_q's to rounding.

    Raises:
        ValueError: a tip is not finite, not in front of the trocar or too close to it.
    """
    P = np.asarray(P_G_tip, float).reshape(-1, 3)
    opening = np.broadcast_to(np.asarray(opening, float), (len(P),))
    norm = np.sqrt(np.einsum("ij,ij->i", P, P))
    bad = ~(np.isfinite(norm) & (P[:, 2] > 0.0) & (norm > JAW_LENGTH_M + 0.01))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"grasper tip {P[i].tolist()} m (row {i}) is not reachable through "
                         "the trocar")
    q = np.zeros((len(P), 6))
    q[:, :3] = shaft_angles(P * (1.0 - JAW_LENGTH_M / norm)[:, None])
    q[:, 4] = q[:, 5] = opening / 2.0
    return q
