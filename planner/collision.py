"""Signed distances and their configuration gradients for a whole cell, batched over knots.

Three groups of capsule pairs, matching the paper's three penalties:

* ``self``  -- non-adjacent capsules of one arm (excluding the pairs in ur5e_collision.toml);
* ``inter`` -- every moving capsule of one arm against every moving capsule of another;
* ``env``   -- an arm's moving capsules against the floor, the obstacles and the other arms'
  bases (which never move, so to another arm they are obstacles like any other).

Capsule-capsule, capsule-sphere and capsule-floor distances are closed-form and batched in
numpy; capsule-box and capsule-cylinder distances come from coal (witness points + normal),
called only for pairs whose bounding spheres are within ``cull_distance``.

The gradient of a distance d between points p_a (on a) and p_b (on b) with unit normal n from
a to b is n' (J_b(p_b) - J_a(p_a)): the closest-point parameters are stationary (envelope
theorem), so only the witness points' motion matters.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from .geometry import capsule_capsule
from .kinematics import Frames, forward_kinematics, point_jacobian_dot, transform_points
from .problem import Obstacle, Problem, ProblemError
from .robot import DOF, ArmModel, base_transform


@dataclass
class PairDistances:
    """Distances of one group at M knots; ``d`` is +inf where a pair was culled as far away.

    For ``self`` and ``env``: d (M, N, K), grad (M, N, K, 6) w.r.t. the arm's own joints.
    For ``inter``: d (M, P, K), grad_a / grad_b (M, P, K, 6) w.r.t. the joints of arms
    ``arm_pairs[p, 0]`` and ``arm_pairs[p, 1]``.
    """

    d: np.ndarray
    grad: np.ndarray | None = None
    grad_b: np.ndarray | None = None


@dataclass
class CellDistances:
    self_: PairDistances
    inter: PairDistances
    env: PairDistances

    def minimum(self) -> float:
        values = [g.d.min() for g in (self.self_, self.inter, self.env) if g.d.size]
        return float(min(values)) if values else float("inf")


def _capsule_geometry(arm: ArmModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    caps = arm.capsules
    return (np.array([c.p0 for c in caps]), np.array([c.p1 for c in caps]),
            np.array([c.radius for c in caps]), np.array([c.joint for c in caps], dtype=int))


class CellCollision:
    """Collision model of one problem's cell (arms at their bases, floor, obstacles)."""

    def __init__(self, problem: Problem, cull_distance: float = 0.25):
        arm = problem.robot
        self.arm = arm
        self.n_arms = problem.n_arms
        self.bases = np.array([base_transform(a.base) for a in problem.arms])
        self.cull_distance = cull_distance
        self.p0, self.p1, self.radius, self.joint = _capsule_geometry(arm)
        self.capsule_names = [c.name for c in arm.capsules]
        self.moving = arm.moving_capsules
        self.static = arm.base_capsules
        self.self_pairs = arm.self_pairs
        n = self.n_arms
        self.arm_pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)],
                                  dtype=int).reshape(-1, 2)
        grid = np.array(np.meshgrid(self.moving, self.moving, indexing="ij")).reshape(2, -1).T
        self.inter_caps = grid  # (K, 2) capsule indices on arm a, arm b

        # Static capsule-like things every arm's moving capsules are checked against: all arms'
        # base capsules (an arm's own base is masked out: that is self-collision) and spheres.
        seg0, seg1, rad, owner = [], [], [], []
        for b in range(n):
            for c in self.static:
                seg0.append(transform_points(self.bases[b], self.p0[c]))
                seg1.append(transform_points(self.bases[b], self.p1[c]))
                rad.append(self.radius[c])
                owner.append(b)
        for obs in problem.obstacles:
            if obs.type == "sphere":
                seg0.append(obs.center)
                seg1.append(obs.center)
                rad.append(obs.radius)
                owner.append(-1)
        self.static_p0 = np.array(seg0).reshape(-1, 3)
        self.static_p1 = np.array(seg1).reshape(-1, 3)
        self.static_r = np.array(rad, dtype=float)
        self.static_owner = np.array(owner, dtype=int)
        self.static_names = [f"{problem.arms[o].name}:base" if o >= 0 else "sphere"
                             for o in self.static_owner]
        # own-base mask (N, S): True where the static capsule is the arm's own
        self.own_static = self.static_owner[None, :] == np.arange(n)[:, None]

        # Obstacles that need coal (box, cylinder).
        self.coal_obstacles = [o for o in problem.obstacles if o.type in ("box", "cylinder")]
        self._coal_geoms = [_coal_shape(o) for o in self.coal_obstacles]
        self._coal_tfs = [coal.Transform3s(np.eye(3), o.center.astype(float))
                          for o in self.coal_obstacles]
        self._coal_centers = np.array([o.center for o in self.coal_obstacles]).reshape(-1, 3)
        self._coal_bound = np.array([o.bounding_radius() for o in self.coal_obstacles])
        self._capsule_shapes = [coal.Capsule(float(c.radius), c.length) for c in arm.capsules]
        self._capsule_frames = np.array([c.local_frame for c in arm.capsules])
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()
        self.env_names = (["floor"] + self.static_names
                          + [o.type for o in self.coal_obstacles])

    # ----------------------------------------------------------------------------------------
    def frames(self, q: np.ndarray) -> Frames:
        """Frames for q of shape (M, N, 6)."""
        return forward_kinematics(self.arm, self.bases, q)

    def evaluate(self, q: np.ndarray, gradients: bool = True) -> CellDistances:
        """Distances (and gradients) of every pair group at configurations q (M, N, 6)."""
        frames = self.frames(q)
        poses = frames.poses  # (M, N, 7, 4, 4)
        link_pose = poses[:, :, self.joint]  # (M, N, C, 4, 4)
        w0 = transform_points(link_pose, self.p0)  # (M, N, C, 3)
        w1 = transform_points(link_pose, self.p1)
        axes, origins = frames.axes, frames.origins  # (M, N, 6, 3)
        return CellDistances(
            self_=self._self(w0, w1, axes, origins, gradients),
            inter=self._inter(w0, w1, axes, origins, gradients),
            env=self._env(w0, w1, link_pose, axes, origins, gradients))

    def _self(self, w0, w1, axes, origins, gradients) -> PairDistances:
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        d, ca, cb, n = capsule_capsule(w0[:, :, a], w1[:, :, a], self.radius[a],
                                       w0[:, :, b], w1[:, :, b], self.radius[b])
        if not gradients:
            return PairDistances(d)
        ax, org = axes[:, :, None], origins[:, :, None]
        grad = (point_jacobian_dot(ax, org, self.joint[b], cb, n)
                - point_jacobian_dot(ax, org, self.joint[a], ca, n))
        return PairDistances(d, grad)

    def _inter(self, w0, w1, axes, origins, gradients) -> PairDistances:
        m = w0.shape[0]
        if len(self.arm_pairs) == 0:
            empty = np.zeros((m, 0, len(self.inter_caps)))
            return PairDistances(empty, empty[..., None].repeat(DOF, -1),
                                 empty[..., None].repeat(DOF, -1))
        ia, ib = self.arm_pairs[:, 0], self.arm_pairs[:, 1]
        ca_idx, cb_idx = self.inter_caps[:, 0], self.inter_caps[:, 1]
        sel_a = (slice(None), ia[:, None], ca_idx[None, :])
        sel_b = (slice(None), ib[:, None], cb_idx[None, :])
        d, ca, cb, n = capsule_capsule(w0[sel_a], w1[sel_a], self.radius[ca_idx],
                                       w0[sel_b], w1[sel_b], self.radius[cb_idx])
        if not gradients:
            return PairDistances(d)
        grad_a = -point_jacobian_dot(axes[:, ia, None], origins[:, ia, None], self.joint[ca_idx], ca, n)
        grad_b = point_jacobian_dot(axes[:, ib, None], origins[:, ib, None], self.joint[cb_idx], cb, n)
        return PairDistances(d, grad_a, grad_b)

    def _env(self, w0, w1, link_pose, axes, origins, gradients) -> PairDistances:
        mv = self.moving
        p0, p1, r = w0[:, :, mv], w1[:, :, mv], self.radius[mv]  # (M, N, Cm, 3)
        jm = self.joint[mv]
        m, n_arms, cm = p0.shape[:3]
        parts_d, parts_g = [], []

        # Floor: the lower end of the axis, normal pointing down.
        low_is_0 = p0[..., 2] <= p1[..., 2]
        low = np.where(low_is_0[..., None], p0, p1)
        d_floor = low[..., 2] - r
        parts_d.append(d_floor[..., None])  # (M, N, Cm, 1)
        if gradients:
            down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), low.shape)
            g = -point_jacobian_dot(axes[:, :, None], origins[:, :, None], jm, low, down)
            parts_g.append(g[..., None, :])

        # Static capsules and spheres.
        s = len(self.static_r)
        if s:
            shape = (m, n_arms, cm, s, 3)
            d, ca, _, nrm = capsule_capsule(
                np.broadcast_to(p0[..., None, :], shape), np.broadcast_to(p1[..., None, :], shape),
                r[:, None], self.static_p0, self.static_p1, self.static_r)
            d = np.where(self.own_static[None, :, None, :], np.inf, d)
            parts_d.append(d)
            if gradients:
                g = -point_jacobian_dot(axes[:, :, None, None], origins[:, :, None, None],
                                        jm[:, None], ca, nrm)
                parts_g.append(g)

        # Boxes and cylinders through coal, only where the bounding spheres are close.
        k = len(self.coal_obstacles)
        if k:
            d = np.full((m, n_arms, cm, k), np.inf)
            g = np.zeros((m, n_arms, cm, k, DOF)) if gradients else None
            mid = (p0 + p1) / 2
            reach = np.linalg.norm(p1 - p0, axis=-1) / 2 + r  # (M, N, Cm)
            gap = (np.linalg.norm(mid[..., None, :] - self._coal_centers, axis=-1)
                   - reach[..., None] - self._coal_bound)
            close = np.argwhere(gap < self.cull_distance)
            if len(close):
                cap_pose = link_pose[:, :, mv] @ self._capsule_frames[mv]  # (M, N, Cm, 4, 4)
                req, res = self._request, self._result
                tf = coal.Transform3s()
                for (t, a, c, o) in close:
                    pose = cap_pose[t, a, c]
                    tf.setRotation(pose[:3, :3])
                    tf.setTranslation(pose[:3, 3])
                    res.clear()
                    dist = coal.distance(self._capsule_shapes[mv[c]], tf, self._coal_geoms[o],
                                         self._coal_tfs[o], req, res)
                    d[t, a, c, o] = dist
                    if gradients:
                        nrm = np.asarray(res.normal, dtype=float)
                        point = np.asarray(res.getNearestPoint1(), dtype=float)
                        g[t, a, c, o] = -point_jacobian_dot(axes[t, a], origins[t, a], jm[c],
                                                            point, nrm)
            parts_d.append(d)
            if gradients:
                parts_g.append(g)
        d_all = np.concatenate(parts_d, axis=-1).reshape(m, n_arms, -1)
        if not gradients:
            return PairDistances(d_all)
        g_all = np.concatenate(parts_g, axis=-2).reshape(m, n_arms, -1, DOF)
        return PairDistances(d_all, g_all)

    # ----------------------------------------------------------------------------------------
    def describe_worst(self, dist: CellDistances, knot: int) -> str:
        """Human-readable closest pair at one knot (for error messages)."""
        best = (np.inf, "")
        cm = len(self.moving)
        n_env = dist.env.d.shape[-1] // max(cm, 1)
        for a in range(self.n_arms):
            ds = dist.self_.d[knot, a]
            if ds.size and ds.min() < best[0]:
                k = int(ds.argmin())
                i, j = self.self_pairs[k]
                best = (ds[k], f"self-collision {self.capsule_names[i]} vs {self.capsule_names[j]}")
            de = dist.env.d[knot, a]
            if de.size and de.min() < best[0]:
                k = int(de.argmin())
                best = (de[k], f"{self.capsule_names[self.moving[k // n_env]]} vs "
                               f"{self.env_names[k % n_env]}")
        for p, (a, b) in enumerate(self.arm_pairs):
            di = dist.inter.d[knot, p]
            if di.size and di.min() < best[0]:
                k = int(di.argmin())
                i, j = self.inter_caps[k]
                best = (di[k], f"{self.capsule_names[i]} vs arm {b} {self.capsule_names[j]}")
        return f"{best[1]} (distance {best[0]:.3f} m)"

    def worst_arm(self, dist: CellDistances, knot: int) -> list[int]:
        """Arms involved in a contact (distance < 0) at one knot."""
        arms = set()
        for a in range(self.n_arms):
            if (dist.self_.d[knot, a].size and dist.self_.d[knot, a].min() < 0) or \
                    (dist.env.d[knot, a].size and dist.env.d[knot, a].min() < 0):
                arms.add(a)
        for p, (a, b) in enumerate(self.arm_pairs):
            if dist.inter.d[knot, p].size and dist.inter.d[knot, p].min() < 0:
                arms.update((int(a), int(b)))
        return sorted(arms)


def _coal_shape(obs: Obstacle) -> coal.CollisionGeometry:
    if obs.type == "box":
        return coal.Box(*(float(v) for v in obs.size))
    if obs.type == "cylinder":
        return coal.Cylinder(float(obs.radius), float(obs.length))
    return coal.Sphere(float(obs.radius))


def check_problem_states(problem: Problem, clearance: float = 0.0) -> None:
    """Reject a problem whose start or goal state is in collision (ProblemError)."""
    cell = CellCollision(problem)
    for key in ("start", "goal"):
        q = np.array([[getattr(a, key) for a in problem.arms]])
        dist = cell.evaluate(q, gradients=False)
        if dist.minimum() < clearance:
            involved = cell.worst_arm(dist, 0) or list(range(problem.n_arms))
            where = ", ".join(f"arms[{a}].{key}" for a in involved)
            raise ProblemError(where, f"in collision: {cell.describe_worst(dist, 0)}")
