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

from .compiled import kernel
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
    # C-contiguous writable copies where needed (a broadcast view is read-only): the kernel's
    # one compiled specialisation (planner/compiled.py)
    flat_q = np.require(q.reshape(-1, DOF), float, ("C", "W"))
    flat_bases = np.empty(lead + (4, 4))
    flat_bases[...] = bases
    poses = np.empty((len(flat_q), DOF + 1, 4, 4))
    _chain(flat_bases.reshape(-1, 4, 4), np.require(arm.joint_placements, float, ("C", "W")),
           flat_q, poses)
    return Frames(poses.reshape(lead + (DOF + 1, 4, 4)))


@kernel("(f8[:, :, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, :, :, ::1])", fastmath=True)
def _chain(bases: np.ndarray, placements: np.ndarray, q: np.ndarray, poses: np.ndarray) -> None:
    """poses[i, k] = bases[i] * prod_{j<=k} placement_j * Rz(q[i, j]) (k = 0: the base)."""
    joint = np.empty((4, 4))
    for i in range(q.shape[0]):
        for r in range(4):  # elementwise: an array assignment compiles numba's shape checks
            for c in range(4):
                poses[i, 0, r, c] = bases[i, r, c]
        for k in range(DOF):
            prev, pl = poses[i, k], placements[k]
            for r in range(4):
                for c in range(4):
                    joint[r, c] = (prev[r, 0] * pl[0, c] + prev[r, 1] * pl[1, c]
                                   + prev[r, 2] * pl[2, c] + prev[r, 3] * pl[3, c])
            ck, sk = np.cos(q[i, k]), np.sin(q[i, k])
            new = poses[i, k + 1]
            for r in range(4):  # T_k = T_{k-1} * placement_k * Rz(q_k)
                new[r, 0] = joint[r, 0] * ck + joint[r, 1] * sk
                new[r, 1] = -joint[r, 0] * sk + joint[r, 1] * ck
                new[r, 2] = joint[r, 2]
                new[r, 3] = joint[r, 3]


def transform_points(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply 4x4 ``poses`` (..., 4, 4) to ``points`` (..., 3)."""
    return (poses[..., :3, :3] @ points[..., None])[..., 0] + poses[..., :3, 3]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross spends most of its time on axis bookkeeping here)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def point_rates(axes: np.ndarray, moments: np.ndarray, joint: np.ndarray, point: np.ndarray,
                direction: np.ndarray) -> np.ndarray:
    """``direction' J(point)``: how fast ``point`` moves along ``direction`` per unit joint rate.

    axes, moments: (..., 6, 3) joint axes z_j and Plucker moments w_j = z_j x o_j of the arm
    that carries the point; joint: (...) index 0..6 of the joint that moves the point's link
    (0: fixed); point, direction: (..., 3). Returns (..., 6). The velocity of p under joint j is
    z_j x p - w_j, so direction . v = z_j . (p x direction) - w_j . direction.
    """
    m = cross(point, direction)
    rate = (axes @ m[..., None])[..., 0] - (moments @ direction[..., None])[..., 0]
    return rate * (np.arange(1, DOF + 1) <= np.asarray(joint)[..., None])


def point_rates_at(poses: np.ndarray, moments: np.ndarray, sample: np.ndarray, arm: np.ndarray,
                   joint: np.ndarray, point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``point_rates`` (E, 6) of E points, each on arm ``arm[e]`` at configuration ``sample[e]``
    of a batch with link poses (M, N, 7, 4, 4) and Plucker moments (M, N, 6, 3): one compiled
    pass instead of gathering every entry's axes and moments first (the cost's gradients)."""
    out = np.empty((len(sample), DOF))
    _point_rates_at(poses, moments, np.ascontiguousarray(sample, np.int64), np.ascontiguousarray(arm, np.int64),
                    np.ascontiguousarray(joint, np.int64), np.ascontiguousarray(point, float),
                    np.ascontiguousarray(direction, float), out)
    return out


@kernel("(f8[:, :, :, :, ::1], f8[:, :, :, ::1], i8[::1], i8[::1], i8[::1], f8[:, ::1], f8[:, ::1],"
        " f8[:, ::1])", fastmath=True)
def _point_rates_at(poses, moments, sample, arm, joint, point, direction, out) -> None:
    for e in range(sample.shape[0]):
        s, a, moved = sample[e], arm[e], joint[e]
        px, py, pz = point[e, 0], point[e, 1], point[e, 2]
        dx, dy, dz = direction[e, 0], direction[e, 1], direction[e, 2]
        mx, my, mz = py * dz - pz * dy, pz * dx - px * dz, px * dy - py * dx  # p x direction
        for j in range(DOF):
            if j < moved:  # z_j . (p x direction) - w_j . direction; joint j + 1 is poses' link
                out[e, j] = (poses[s, a, j + 1, 0, 2] * mx + poses[s, a, j + 1, 1, 2] * my
                             + poses[s, a, j + 1, 2, 2] * mz
                             - moments[s, a, j, 0] * dx - moments[s, a, j, 1] * dy - moments[s, a, j, 2] * dz)
            else:
                out[e, j] = 0.0


def point_jacobian_dot(axes: np.ndarray, origins: np.ndarray, joint: np.ndarray,
                       point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``point_rates`` from joint axes and origins (..., 6, 3) instead of Plucker moments."""
    return point_rates(axes, cross(axes, origins), joint, point, direction)


def chain_reach(arm: ArmModel, p0: np.ndarray, p1: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """(..., 6): bound on the distance from joint j's axis to the capsule with axis ends p0, p1
    (..., 3) in the frame of joint ``joint`` (...), any configuration: the capsule's reach in
    its frame plus the chain lengths from joint j + 1 to it (0 where joint j does not move it)."""
    steps = np.linalg.norm(np.array([arm.joint_placements[k][:3, 3] for k in range(DOF)]), axis=1)
    cs = np.concatenate([[0.0], np.cumsum(steps)])  # cs[k] = steps[0] + ... + steps[k - 1]
    reach = np.maximum(np.linalg.norm(p0, axis=-1), np.linalg.norm(p1, axis=-1))
    J = np.asarray(joint)[..., None]
    j = np.arange(DOF)
    return np.where(j < J, reach[..., None] + cs[J] - cs[j + 1], 0.0)


def axis_reach_bounds(arm: ArmModel) -> np.ndarray:
    """R (C, 6): bound on the distance from joint j's axis to capsule c's axis, any configuration
    (0 where joint j does not move capsule c)."""
    caps = arm.capsules
    return chain_reach(arm, np.array([c.p0 for c in caps]).reshape(-1, 3),
                       np.array([c.p1 for c in caps]).reshape(-1, 3), np.array([c.joint for c in caps], int))
