"""Forward kinematics and point Jacobians of many arms at many time steps at once.

Pinocchio is the reference model (its joint placements are what this module multiplies, and
tests/test_kinematics.py checks positions and Jacobians against pinocchio's). The planner
needs the frames of every arm at every knot of a trajectory, many times per iteration; one
pinocchio call per configuration costs ~10 us from Python once the placements are read out,
while one batched product over all knots costs ~0.3 us per configuration. So the hot path
multiplies pinocchio's placements here, vectorized over time and arms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .robot import DOF, ArmModel


@dataclass(frozen=True)
class Frames:
    """Link frames of a batch of configurations.

    ``poses[..., k]`` is the world pose of link k (k = 0: the base, k = 1..6: the link that
    joint k moves). Joint k rotates about ``axes[..., k-1]`` through ``origins[..., k-1]``.
    """

    poses: np.ndarray  # (..., 7, 4, 4)

    @property
    def axes(self) -> np.ndarray:  # (..., 6, 3)
        return self.poses[..., 1:, :3, 2]

    @property
    def origins(self) -> np.ndarray:  # (..., 6, 3)
        return self.poses[..., 1:, :3, 3]


def forward_kinematics(arm: ArmModel, bases: np.ndarray, q: np.ndarray) -> Frames:
    """Link frames for configurations ``q`` (..., 6) of arms whose base poses are ``bases``.

    ``bases`` broadcasts against ``q``'s leading dimensions: (..., 4, 4).
    """
    q = np.asarray(q, dtype=float)
    lead = q.shape[:-1]
    poses = np.empty(lead + (DOF + 1, 4, 4))
    current = np.broadcast_to(bases, lead + (4, 4))
    poses[..., 0, :, :] = current
    c, s = np.cos(q), np.sin(q)
    for k in range(DOF):
        # T_k = T_{k-1} * placement_k * Rz(q_k); Rz only mixes the first two columns.
        joint = current @ arm.joint_placements[k]
        new = joint.copy()
        ck, sk = c[..., k, None], s[..., k, None]
        new[..., :, 0] = joint[..., :, 0] * ck + joint[..., :, 1] * sk
        new[..., :, 1] = -joint[..., :, 0] * sk + joint[..., :, 1] * ck
        poses[..., k + 1, :, :] = new
        current = new
    return Frames(poses)


def transform_points(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply 4x4 ``poses`` (..., 4, 4) to ``points`` (..., 3)."""
    return (poses[..., :3, :3] @ points[..., None])[..., 0] + poses[..., :3, 3]


def point_jacobian_dot(axes: np.ndarray, origins: np.ndarray, joint: np.ndarray,
                       point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``direction' J(point)``: how fast ``point`` moves along ``direction`` per unit joint rate.

    axes, origins: (..., 6, 3) for the arm that carries the point; joint: (...) index 0..6 of the
    joint that moves the point's link (0: fixed); point, direction: (..., 3). Returns (..., 6).
    For revolute joint j the point velocity is z_j x (p - o_j), so
    direction . (z_j x (p - o_j)) = z_j . ((p - o_j) x direction).
    """
    lever = point[..., None, :] - origins
    rate = np.einsum("...jk,...jk->...j", axes, np.cross(lever, direction[..., None, :]))
    moving = np.arange(1, DOF + 1) <= np.asarray(joint)[..., None]
    return np.where(moving, rate, 0.0)
