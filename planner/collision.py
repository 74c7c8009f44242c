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

import copy
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import coal
import numpy as np

from .compiled import kernel
from .fine import FineModel, coal_shape
from .geometry import capsule_capsule, capsule_pairs, closest_point_segment, floor_and_static
from .kinematics import Frames, axis_reach_bounds, forward_kinematics, point_rates_at, transform_points
from .robot import DOF, base_transform

if TYPE_CHECKING:  # the problem's values are read, never built here: no import of the loader
    from .problem import Obstacle, Problem


@dataclass
class PairDistances:
    """Distances of one group at M knots.

    Where coal was not called because the bounding spheres are at least ``cull_distance``
    apart, ``d`` holds that bounding-sphere gap (a lower bound); pairs that do not exist (an
    arm against its own base in ``env``) are +inf.

    For ``self`` and ``env``: d (M, N, K) indexed by (knot, arm, pair); gradients are w.r.t. the
    arm's own joints. For ``inter``: d (M, P, K) indexed by (knot, arm pair, pair); ``grad`` and
    ``grad_b`` are w.r.t. the joints of arms ``arm_pairs[p, 0]`` and ``arm_pairs[p, 1]``.

    Gradients are computed only for the entries listed in ``active`` (index arrays into d, the
    pairs closer than the threshold given to ``evaluate``): ``active_grad`` (E, 6) and, for
    ``inter``, ``active_grad_b``. With no threshold every entry is active and the dense
    ``grad`` / ``grad_b`` (..., K, 6) are filled as well.
    """

    d: np.ndarray
    active: tuple[np.ndarray, ...] | None = None
    active_grad: np.ndarray | None = None
    active_grad_b: np.ndarray | None = None
    grad: np.ndarray | None = None
    grad_b: np.ndarray | None = None

    def densify(self) -> None:
        shape = self.d.shape + (DOF,)
        self.grad = np.zeros(shape)
        self.grad[self.active] = self.active_grad
        if self.active_grad_b is not None:
            self.grad_b = np.zeros(shape)
            self.grad_b[self.active] = self.active_grad_b


@dataclass
class CellDistances:
    self_: PairDistances
    inter: PairDistances
    env: PairDistances

    def minimum(self) -> float:
        values = [g.d.min() for g in (self.self_, self.inter, self.env) if g.d.size]
        return float(min(values)) if values else float("inf")

    def groups(self) -> dict[str, PairDistances]:
        """The pair groups by the names ``CellCollision.describe_entry`` takes."""
        return {"self": self.self_, "inter": self.inter, "env": self.env}


@dataclass
class _Geometry:
    """World capsule axes of one batch of configurations and what the groups share."""

    w0: np.ndarray  # (M, N, C, 3) axis start points
    w1: np.ndarray
    mid: np.ndarray
    poses: np.ndarray  # (M, N, 7, 4, 4) link poses (their z: the joint axes)
    moments: np.ndarray  # (M, N, 6, 3) axis x origin (Plucker moments)
    capsule_joint: np.ndarray  # (C,) the link each capsule is on
    gradients: bool
    threshold: float  # gradients below this distance
    exact_below: float  # exact distances below this bounding-sphere gap
    times: np.ndarray | None = None  # (M,) s: when each configuration is (moving spheres; None: 0)


class CellCollision:
    """Collision model of one problem's cell (arms at their bases, floor, obstacles).

    Arms may carry different tools, so each arm has its own capsules: the arm model's, in the
    same order on every arm, then its tool's. They are laid out in C slots per arm (the most
    any arm has); the slots an arm does not fill are ``valid`` False and every pair with one
    is skipped (distance +inf). Per-capsule arrays are (N, C, ...) where the arms differ
    (ends, radii, names) and (C,) where they cannot (``joint``: tool capsules are on wrist 3).
    """

    def __init__(self, problem: Problem, cull_distance: float = 0.25):
        self.arm = problem.robot  # the bare arm: kinematics and limits
        models = problem.arm_models
        self.arm_models = models
        self.n_arms = n = problem.n_arms
        self.clearance = problem.clearance  # what the problem's plans must keep
        self.obstacles = problem.obstacles  # (the moving spheres as placed: ``moving_spheres``)
        self.bases = np.array([base_transform(a.base) for a in problem.arms])
        self.cull_distance = cull_distance
        C = max(len(m.capsules) for m in models)
        bare = len(self.arm.capsules)
        self.p0, self.p1 = np.zeros((n, C, 3)), np.zeros((n, C, 3))
        self.radius = np.zeros((n, C))
        self.valid = np.zeros((n, C), bool)
        self.joint = np.full(C, DOF, dtype=int)  # unfilled slots: on wrist 3, like tools
        self.capsule_names = [[""] * C for _ in range(n)]
        for a, m in enumerate(models):
            for c, cap in enumerate(m.capsules):
                self.p0[a, c], self.p1[a, c], self.radius[a, c] = cap.p0, cap.p1, cap.radius
                self.valid[a, c] = True
                self.capsule_names[a][c] = cap.name
                if c < bare and cap.joint != self.arm.capsules[c].joint:
                    raise ValueError("every arm's capsules must start with the arm model's")
                self.joint[c] = cap.joint
        self.moving = np.nonzero(self.joint > 0)[0]
        # moving capsules' radii (N, Cm); -inf in the slots an arm does not fill: floor distance +inf
        self._moving_radius_or_inf = np.ascontiguousarray(  # (C order: the compiled floor pass's type)
            np.where(self.valid[:, self.moving], self.radius[:, self.moving], -np.inf))
        self.static = np.nonzero(self.joint == 0)[0]
        # self pairs: the union over the arms; self_valid (N, K) says which an arm has
        pair_keys = [np.asarray(m.self_pairs, dtype=np.int64).reshape(-1, 2) @ np.array([C, 1])
                     for m in models]  # pair (i, j) as i * C + j
        union = np.unique(np.concatenate(pair_keys))
        self.self_pairs = np.stack([union // C, union % C], axis=1).astype(int).reshape(-1, 2)
        self.self_valid = np.array([np.isin(union, keys) for keys in pair_keys], dtype=bool).reshape(n, -1)
        self.arm_pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)],
                                  dtype=int).reshape(-1, 2)
        grid = np.array(np.meshgrid(self.moving, self.moving, indexing="ij")).reshape(2, -1).T
        self.inter_caps = grid  # (K, 2) capsule indices on arm a, arm b

        # Static capsule-like things every arm's moving capsules are checked against: all arms'
        # base capsules (an arm's own base is masked out: that is self-collision) and spheres.
        seg0, seg1, rad, owner = [], [], [], []
        # What every env pair k % n_other refers to, in order: ("floor",), ("base", arm,
        # capsule) or ("obstacle", index into problem.obstacles).
        others: list[tuple] = [("floor",)]
        for b in range(n):
            for c in self.static:
                seg0.append(transform_points(self.bases[b], self.p0[b, c]))
                seg1.append(transform_points(self.bases[b], self.p1[b, c]))
                rad.append(self.radius[b, c])
                owner.append(b)
                others.append(("base", b, int(c)))
        for o, obs in enumerate(problem.obstacles):
            if obs.type == "sphere" and not obs.moves:
                seg0.append(obs.center)
                seg1.append(obs.center)
                rad.append(obs.radius)
                owner.append(-1)
                others.append(("obstacle", o))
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
        others += [("obstacle", o) for o, obs in enumerate(problem.obstacles)
                   if obs.type in ("box", "cylinder")]
        # Moving spheres (a velocity): at centre + velocity t at the time t of each
        # configuration (``evaluate(..., times=)``; t = 0 when no times are given), last.
        others += [("moving", o) for o, obs in enumerate(problem.obstacles)
                   if obs.type == "sphere" and obs.moves]
        self.env_others = others
        self._coal_geoms = [coal_shape(o) for o in self.coal_obstacles]
        self._coal_tfs = [coal.Transform3s(np.eye(3), o.center.astype(float))
                          for o in self.coal_obstacles]
        self._coal_centers = np.array([o.center for o in self.coal_obstacles]).reshape(-1, 3)
        self._coal_bound = np.array([o.bounding_radius() for o in self.coal_obstacles])
        self._capsule_frames = np.tile(np.eye(4), (n, C, 1, 1))
        for a, m in enumerate(models):
            for c, cap in enumerate(m.capsules):
                self._capsule_frames[a, c] = cap.local_frame
        # Bounding spheres (centre = axis midpoint) for the broad phase.
        self.bound_radius = np.linalg.norm(self.p1 - self.p0, axis=-1) / 2 + self.radius  # (N, C)
        self.static_mid = (self.static_p0 + self.static_p1) / 2
        self.static_bound = np.linalg.norm(self.static_p1 - self.static_p0, axis=-1) / 2 + self.static_r
        self._request = coal.DistanceRequest()
        self._request.gjk_tolerance = 1e-9  # default 1e-6 leaves ~1e-3 relative gradient error
        self._result = coal.DistanceResult()
        self.arm_names = [a.name for a in problem.arms]
        self._fixed_env_names = ["floor"] + self.static_names + [o.type for o in self.coal_obstacles]
        self._place_moving_spheres([o for o in problem.obstacles if o.type == "sphere" and o.moves])
        self._build_pair_table()

    def _place_moving_spheres(self, spheres: list[Obstacle]) -> None:
        """The moving spheres' arrays and names (the last ``env_others`` / ``env_names``)."""
        self.moving_spheres = list(spheres)
        self._mov_c0 = np.array([o.center for o in spheres], float).reshape(-1, 3)
        self._mov_v = np.array([o.velocity for o in spheres], float).reshape(-1, 3)
        self._mov_r = np.array([o.radius for o in spheres], float)
        self.env_names = self._fixed_env_names + [f"moving sphere {o.id}".rstrip() for o in spheres]

    @cached_property
    def fine(self):
        """The cell's fine model (``planner.fine``: convex pieces of the meshes), when first asked."""
        return FineModel(self)

    @cached_property
    def _capsule_shapes(self) -> list[list[coal.Capsule]]:
        """coal capsules of every arm, for the box and cylinder obstacles (built when first needed)."""
        return [[coal.Capsule(float(c.radius), c.length) for c in m.capsules] for m in self.arm_models]

    def _build_pair_table(self) -> None:
        """One table of every capsule pair for the compiled narrow phase, in group order:
        self (arm, pair), inter (arm pair, pair), env static (arm, moving capsule, static)."""
        n, C = self.n_arms, self.radius.shape[1]
        S, mv, ok = len(self.static_r), self.moving, self.valid
        # (capsule a, capsule b, arm a, arm b, skip) per row; capsule index arm * C + c
        cap_a, cap_b, arm_a, arm_b, skip = [], [], [], [], []

        def rows(ca, cb, aa, ab, sk) -> None:
            cap_a.append(ca)
            cap_b.append(cb)
            arm_a.append(np.full(len(ca), aa))
            arm_b.append(np.full(len(ca), ab))
            skip.append(sk)

        sa, sb = self.self_pairs[:, 0], self.self_pairs[:, 1]
        for arm in range(n):
            rows(arm * C + sa, arm * C + sb, arm, arm, ~self.self_valid[arm])
        ia_caps, ib_caps = self.inter_caps[:, 0], self.inter_caps[:, 1]
        for ia, ib in self.arm_pairs:
            rows(ia * C + ia_caps, ib * C + ib_caps, ia, ib, ~(ok[ia, ia_caps] & ok[ib, ib_caps]))
        env_c, env_o = np.repeat(mv, S), np.tile(np.arange(S), len(mv))  # moving-capsule major
        for arm in range(n):
            rows(arm * C + env_c, n * C + env_o, arm, 0, self.own_static[arm, env_o] | ~ok[arm, env_c])
        self._cap_a = np.concatenate(cap_a).astype(np.int64)
        self._cap_b = np.concatenate(cap_b).astype(np.int64)
        self._arm_a = np.concatenate(arm_a).astype(np.int64)
        self._arm_b = np.concatenate(arm_b).astype(np.int64)
        self._skip = np.concatenate(skip).astype(bool)
        self._joint_a = self.joint[self._cap_a % C]
        self._joint_b = np.where(self._cap_b < n * C, self.joint[self._cap_b % C], 0)  # static: 0
        self._n_self = n * len(self.self_pairs)
        self._n_inter = len(self.arm_pairs) * len(self.inter_caps)
        self._tile_bound = self.bound_radius.ravel()
        self._tile_radius = self.radius.ravel()
        self._build_link_groups()

    def _build_link_groups(self) -> None:
        """The broad phase's first level: every capsule's link (arm, joint; a tool is part of
        wrist 3), each link's bounding sphere about the mean of its capsules' midpoints, and
        every pair's link pair."""
        n, C = self.n_arms, self.radius.shape[1]
        link = np.where(self.valid, np.arange(n)[:, None] * (DOF + 1) + self.joint[None, :], -1)
        self._cap_link = link.ravel().astype(np.int64)
        L = n * (DOF + 1)
        mids = ((self.p0 + self.p1) / 2).reshape(-1, 3)
        member = np.nonzero(self._cap_link >= 0)[0]
        link_of = self._cap_link[member]
        count = np.bincount(link_of, minlength=L)
        # each link's centre: the mean of its capsules' midpoints (in the link frame: all
        # members share it), and the radius about it that holds all of them
        centre = np.stack([np.bincount(link_of, weights=mids[member, k], minlength=L)
                           for k in range(3)], axis=1) / np.maximum(count, 1)[:, None]
        radius = np.zeros(L)
        np.maximum.at(radius, link_of, np.linalg.norm(mids[member] - centre[link_of], axis=1)
                      + self._tile_bound[member])
        self._link_radius = radius
        la = self._cap_link[self._cap_a]
        lb = np.where(self._cap_b < n * C, self._cap_link[np.minimum(self._cap_b, n * C - 1)],
                      -1 - (self._cap_b - n * C))
        la = np.where(self._skip, 0, la)  # skipped rows never look at their group
        lb = np.where(self._skip, 0, lb)
        # unique (la, lb) pairs through one integer key (lb >= -1 - S, la < L)
        offset = 2 + len(self.static_r)
        keys, row_group = np.unique(la * (L + offset) + (lb + offset), return_inverse=True)
        self._group_a = np.ascontiguousarray(keys // (L + offset), dtype=np.int64)
        self._group_b = np.ascontiguousarray(keys % (L + offset) - offset, dtype=np.int64)
        self._row_group = np.ascontiguousarray(row_group.ravel(), dtype=np.int64)

    def reach_bounds(self) -> np.ndarray:
        """R (C, 6): ``kinematics.axis_reach_bounds`` per capsule slot, the largest over the
        arms that fill it (the bound holds for every arm)."""
        R = np.zeros((self.radius.shape[1], DOF))
        for m in self.arm_models:
            r = axis_reach_bounds(m)
            R[:len(r)] = np.maximum(R[:len(r)], r)
        return R

    def self_pair_motion(self, n_joints: int = DOF) -> tuple[np.ndarray, np.ndarray]:
        """For each self pair: its capsule on the later link (K,) and which of the first
        ``n_joints`` joints move it relative to the other capsule (K, n_joints) -- the joints
        between the two links; the joints before both move them together."""
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        first = self.joint[a] <= self.joint[b]
        lo, hi = np.where(first, a, b), np.where(first, b, a)
        cols = np.arange(n_joints)[None, :]
        return hi, (cols >= self.joint[lo][:, None]) & (cols < self.joint[hi][:, None])

    # ----------------------------------------------------------------------------------------
    def frames(self, q: np.ndarray) -> Frames:
        """Frames for q of shape (M, N, 6)."""
        return forward_kinematics(self.arm, self.bases, q)

    def moving_speed(self) -> np.ndarray:
        """(n_other,) how fast each env thing moves (m/s): 0 but for the moving spheres."""
        speed = np.zeros(len(self.env_others))
        if len(self.moving_spheres):
            speed[-len(self.moving_spheres):] = np.linalg.norm(self._mov_v, axis=-1)
        return speed

    def evaluate(self, q: np.ndarray, gradients: bool = True, active_below: float | None = None,
                 exact_below: float | None = None, times: np.ndarray | None = None) -> CellDistances:
        """Distances of every pair group at configurations q (M, N, 6).

        A broad phase (bounding spheres) skips the exact distance of pairs whose spheres are at
        least ``exact_below`` apart: their ``d`` is that gap, a lower bound. With ``gradients``,
        gradients are computed for the pairs closer than ``active_below``. Defaults: exact
        everywhere when ``active_below`` is None (and every gradient, densified), else exact
        below ``active_below`` -- all that a hinge penalty with that margin needs. ``times``
        (M,) s: when each configuration is, for the moving spheres (default 0).
        """
        if exact_below is None:
            exact_below = np.inf if active_below is None else active_below
        threshold = np.inf if active_below is None else active_below
        frames = self.frames(q)
        w0, w1, mid, moments = capsule_world(frames.poses, self.joint, self.p0, self.p1)
        geo = _Geometry(w0, w1, mid, frames.poses, moments, self.joint,
                        gradients, threshold, exact_below,
                        None if times is None else np.asarray(times, float).reshape(-1))
        groups = self._capsule_groups(geo)
        if gradients and active_below is None:
            for g in groups:
                g.densify()
        return CellDistances(*groups)

    def _capsule_groups(self, geo: _Geometry) -> tuple[PairDistances, ...]:
        """Every capsule pair (self, inter, env static) in one compiled pass, then the floor
        and coal obstacles; gradients of the active entries by point_rates_at."""
        m, n, C = geo.w0.shape[:3]
        K = len(self._cap_a)
        flat = lambda x: np.ascontiguousarray(x.reshape(m, n * C, 3))  # noqa: E731
        d = np.empty((m, K))
        act_m, act_k = np.empty(m * K, np.int64), np.empty(m * K, np.int64)
        pa, pb, nrm = (np.empty((m * K, 3)) for _ in range(3))
        count = capsule_pairs(
            flat(geo.w0), flat(geo.w1), flat(geo.mid), self._tile_bound, self._tile_radius,
            self.static_p0, self.static_p1, self.static_mid, self.static_bound, self.static_r,
            self._cap_a, self._cap_b, self._skip, float(geo.exact_below), float(geo.threshold),
            d, act_m, act_k, pa, pb, nrm, self._cap_link, self._link_radius, self._group_a,
            self._group_b, self._row_group)
        ns, ni = self._n_self, self._n_inter
        ks, ki = len(self.self_pairs), len(self.inter_caps)
        cm, n_static = len(self.moving), len(self.static_r)
        d_self = d[:, :ns].reshape(m, n, ks)
        d_inter = d[:, ns:ns + ni].reshape(m, len(self.arm_pairs), ki)
        d_static = d[:, ns + ni:].reshape(m, n, cm, n_static)
        if not geo.gradients:
            return (PairDistances(d_self), PairDistances(d_inter),
                    self._env(geo, d_static, None, (d, ns + ni)))
        am, ak = act_m[:count], act_k[:count]
        pa, pb, nrm = pa[:count], pb[:count], nrm[:count]
        arm_a, arm_b = self._arm_a[ak], self._arm_b[ak]
        rate_a = point_rates_at(geo.poses, geo.moments, am, arm_a, self._joint_a[ak], pa, nrm)
        rate_b = point_rates_at(geo.poses, geo.moments, am, arm_b, self._joint_b[ak], pb, nrm)
        is_self, is_static = ak < ns, ak >= ns + ni
        is_inter = ~is_self & ~is_static
        k = ak[is_self]
        self_ = PairDistances(d_self, (am[is_self], k // ks, k % ks),
                              rate_b[is_self] - rate_a[is_self])
        k = ak[is_inter] - ns
        inter = PairDistances(d_inter, (am[is_inter], k // ki, k % ki), -rate_a[is_inter],
                              rate_b[is_inter])
        k = ak[is_static] - ns - ni
        static = ((am[is_static], k // (cm * n_static), (k // n_static) % cm, k % n_static),
                  -rate_a[is_static])
        return self_, inter, self._env(geo, d_static, static, (d, ns + ni))

    def _env(self, geo: _Geometry, d_static: np.ndarray, static: tuple[tuple, np.ndarray] | None,
             d_pairs: tuple[np.ndarray, int]) -> PairDistances:
        """Moving capsules against the floor, the static capsules (distances ``d_static``
        (M, N, Cm, S) and, with gradients, the active entries and their gradients ``static``,
        both from ``_capsule_groups``; ``d_pairs``: all pair distances (M, K) and where the static
        ones start) and the coal obstacles. Entry k of an arm is moving capsule k // n_other
        against other thing k % n_other (``env_others``' order)."""
        mv = self.moving
        m, n_arms, cm = geo.w0.shape[0], geo.w0.shape[1], len(mv)

        # Boxes and cylinders through coal, behind a bounding-sphere broad phase.
        k = len(self.coal_obstacles)
        coal_act, coal_pts, coal_nrms = [], [], []
        d_coal = np.zeros((m, n_arms, cm, 0))
        if k:
            gap = (np.linalg.norm(geo.mid[:, :, mv, None] - self._coal_centers, axis=-1)
                   - self.bound_radius[:, mv][..., None] - self._coal_bound)
            gap[:, ~self.valid[:, mv]] = np.inf
            d_coal = gap.copy()
            close = np.argwhere(gap < min(geo.exact_below, self.cull_distance))
            if len(close):
                t_, a_, c_ = close[:, 0], close[:, 1], mv[close[:, 2]]  # the close entries' poses only
                cap_pose = geo.poses[t_, a_, geo.capsule_joint[c_]] @ self._capsule_frames[a_, c_]
                req, res = self._request, self._result
                tf = coal.Transform3s()
                for pose, (t, a, c, o) in zip(cap_pose, close):
                    tf.setRotation(pose[:3, :3])
                    tf.setTranslation(pose[:3, 3])
                    res.clear()
                    dist = coal.distance(self._capsule_shapes[a][mv[c]], tf, self._coal_geoms[o],
                                         self._coal_tfs[o], req, res)
                    d_coal[t, a, c, o] = dist
                    if geo.gradients and dist < geo.threshold:
                        coal_act.append((t, a, c, o))
                        coal_pts.append(np.array(res.getNearestPoint1()))  # coal reuses it
                        coal_nrms.append(np.array(res.normal))

        # Moving spheres where they are at each configuration's time: point to axis, exact.
        n_mov = len(self.moving_spheres)
        d_mov = np.zeros((m, n_arms, cm, 0))
        if n_mov:
            t_rows = np.zeros(m) if geo.times is None else geo.times
            centres = self._mov_c0[None] + self._mov_v[None] * t_rows[:, None, None]  # (M, S, 3)
            cl, d_mov = _points_to_axes(geo.w0[:, :, mv], geo.w1[:, :, mv], centres)  # (M, N, Cm, S, 3)
            d_mov = d_mov - self.radius[:, mv][None, :, :, None] - self._mov_r
            d_mov[:, ~self.valid[:, mv]] = np.inf
        # floor (lower axis end, normal down: exact) and static columns, active floor entries: compiled
        n_static = d_static.shape[-1]
        n_other = 1 + n_static + k + n_mov
        d_all = np.empty((m, n_arms, cm, n_other))
        floor_act, low = np.empty((m * n_arms * cm, 3), np.int64), np.empty((m * n_arms * cm, 3))
        n_floor = floor_and_static(geo.w0, geo.w1, mv, self._moving_radius_or_inf, *d_pairs,
                                   float(geo.threshold) if geo.gradients else -np.inf, d_all, floor_act, low)
        d_all[..., 1 + n_static:1 + n_static + k], d_all[..., 1 + n_static + k:] = d_coal, d_mov
        d_all = d_all.reshape(m, n_arms, -1)
        if not geo.gradients:
            return PairDistances(d_all)
        if n_mov:  # the active ones join the coal entries (a witness point and a normal each)
            for (t, a, c, j) in np.argwhere(d_mov < geo.threshold):
                nrm = centres[t, j] - cl[t, a, c, j]
                nrm = nrm / max(float(np.linalg.norm(nrm)), 1e-12)
                coal_act.append((t, a, c, k + j))
                coal_pts.append(cl[t, a, c, j] + self.radius[a, mv[c]] * nrm)
                coal_nrms.append(nrm)
        # Floor and coal entries: gradients here; static entries: from the compiled pass.
        t, a, c = floor_act[:n_floor].T
        floor_n, low = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (n_floor, 3)), low[:n_floor]
        ct, ca, cc, co = np.array(coal_act, dtype=int).reshape(-1, 4).T
        t2, a2, c2 = np.concatenate([t, ct]), np.concatenate([a, ca]), np.concatenate([c, cc])
        pts = np.concatenate([low, np.array(coal_pts, float).reshape(-1, 3)])
        nrms = np.concatenate([floor_n, np.array(coal_nrms, float).reshape(-1, 3)])
        grad = -point_rates_at(geo.poses, geo.moments, t2, a2, self.joint[mv][c2], pts, nrms)
        kk = c2 * n_other + np.concatenate([np.zeros(len(t), int), 1 + n_static + co])
        (st, sa, sc, so), s_grad = static
        return PairDistances(d_all, (np.concatenate([t2, st]), np.concatenate([a2, sa]),
                                     np.concatenate([kk, sc * n_other + 1 + so])),
                             np.concatenate([grad, s_grad]))

    def capsule_axes(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World capsule axis ends w0, w1 (M, N, C, 3) and link poses (M, N, C, 4, 4)."""
        poses = self.frames(q).poses
        w0, w1, _, _ = capsule_world(poses, self.joint, self.p0, self.p1)
        return w0, w1, poses[..., self.joint, :, :]

    def sphere_distances(self, q: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
        """Per configuration q[m] (M, N, 6): the smallest distance of any arm capsule to a
        sphere of ``radius`` at ``centres[m]`` (M, 3) (exact: point to axis)."""
        w0, w1, _ = self.capsule_axes(q)
        _, d = _points_to_axes(w0, w1, np.asarray(centres, float)[:, None, :])  # (M, N, C, 1)
        d = d[..., 0] - self.radius[None] - radius
        return np.where(self.valid[None], d, np.inf).min(axis=(1, 2))

    def distances_at(self, axes: tuple[np.ndarray, np.ndarray, np.ndarray], group: str,
                     rows: np.ndarray, g: np.ndarray, k: np.ndarray,
                     times: np.ndarray | None = None) -> np.ndarray:
        """Exact distances of chosen entries of one group at chosen configurations.

        axes: ``capsule_axes`` of S configurations; entry e is pair k[e] of arm (or arm pair,
        for ``inter``) g[e], at configuration rows[e]. Same layout as ``evaluate``'s groups.
        ``times`` (S,): when each configuration is (the moving spheres; default 0).
        """
        w0, w1, link_pose = axes
        if group == "self":
            a, b = self.self_pairs[k, 0], self.self_pairs[k, 1]
            return capsule_capsule(w0[rows, g, a], w1[rows, g, a], self.radius[g, a],
                                   w0[rows, g, b], w1[rows, g, b], self.radius[g, b])[0]
        if group == "inter":
            ia, ib = self.arm_pairs[g, 0], self.arm_pairs[g, 1]
            a, b = self.inter_caps[k, 0], self.inter_caps[k, 1]
            return capsule_capsule(w0[rows, ia, a], w1[rows, ia, a], self.radius[ia, a],
                                   w0[rows, ib, b], w1[rows, ib, b], self.radius[ib, b])[0]
        n_other = len(self.env_others)
        cap = self.moving[k // n_other]
        other = k % n_other
        p0, p1, r = w0[rows, g, cap], w1[rows, g, cap], self.radius[g, cap]
        d = np.empty(len(rows))
        floor = other == 0
        d[floor] = np.minimum(p0[floor, 2], p1[floor, 2]) - r[floor]
        n_static = len(self.static_r)
        static = (other >= 1) & (other <= n_static)
        o = other[static] - 1
        d[static] = capsule_capsule(p0[static], p1[static], r[static], self.static_p0[o],
                                    self.static_p1[o], self.static_r[o])[0]
        n_coal = len(self.coal_obstacles)
        mov = other > n_static + n_coal
        if mov.any():
            j = other[mov] - 1 - n_static - n_coal
            t = np.zeros(int(mov.sum())) if times is None else np.asarray(times, float)[rows[mov]]
            centres = self._mov_c0[j] + self._mov_v[j] * t[:, None]
            near = closest_point_segment(p0[mov], p1[mov], centres)
            d[mov] = np.linalg.norm(centres - near, axis=-1) - r[mov] - self._mov_r[j]
        req, res = self._request, self._result
        tf = coal.Transform3s()
        for e in np.nonzero((other > n_static) & ~mov)[0]:
            pose = link_pose[rows[e], g[e], cap[e]] @ self._capsule_frames[g[e], cap[e]]
            tf.setRotation(pose[:3, :3])
            tf.setTranslation(pose[:3, 3])
            res.clear()
            j = other[e] - 1 - n_static
            d[e] = coal.distance(self._capsule_shapes[g[e]][cap[e]], tf, self._coal_geoms[j],
                                 self._coal_tfs[j], req, res)
        d[~self.valid[g, cap]] = np.inf
        return d

    # ----------------------------------------------------------------------------------------
    def describe_entry(self, group: str, g: int, k: int) -> str:
        """Human-readable name of pair k of arm (or arm pair, for ``inter``) g of a group."""
        arm_names, names = self.arm_names, self.capsule_names
        if group == "self":
            i, j = self.self_pairs[k]
            return f"self-collision {arm_names[g]}/{names[g][i]} vs {arm_names[g]}/{names[g][j]}"
        if group == "inter":
            a, b = self.arm_pairs[g]
            i, j = self.inter_caps[k]
            return f"{arm_names[a]}/{names[a][i]} vs {arm_names[b]}/{names[b][j]}"
        n_other = len(self.env_others)
        return (f"{arm_names[g]}/{names[g][self.moving[k // n_other]]} vs "
                f"{self.env_names[k % n_other]}")

    def worst_entry(self, dist: CellDistances, index: int) -> tuple[str, int, int, float]:
        """(group, g, k, distance) of the closest pair at configuration ``index``."""
        best = ("", 0, 0, np.inf)
        for group, pd in dist.groups().items():
            d = pd.d[index]
            if d.size and d.min() < best[3]:
                g, k = np.unravel_index(int(d.argmin()), d.shape)
                best = (group, int(g), int(k), float(d[g, k]))
        return best

    def describe_worst(self, dist: CellDistances, index: int) -> str:
        """Human-readable closest pair at one configuration (for error messages)."""
        group, g, k, d = self.worst_entry(dist, index)
        return f"{self.describe_entry(group, g, k)} (distance {d:.3f} m)"

    def with_moving_spheres(self, spheres: list[Obstacle]) -> CellCollision:
        """This model with its moving spheres replaced by ``spheres`` (as many, in the same
        order: the same obstacles elsewhere and moving), sharing everything else: a re-solve
        after a moving sphere's update needs no new model (``planner.cell_models``)."""
        if len(spheres) != len(self.moving_spheres) or not all(o.type == "sphere" and o.moves for o in spheres):
            raise ValueError(f"{len(self.moving_spheres)} moving spheres expected")
        new = copy.copy(self)
        new.__dict__.pop("fine", None)  # it places the moving spheres of its own cell
        new._place_moving_spheres(spheres)
        return new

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


def capsule_world(poses: np.ndarray, joint: np.ndarray, p0: np.ndarray, p1: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World capsule axis ends w0, w1 and midpoints (..., N, C, 3), and the joints' Plucker
    moments axis x origin (..., N, 6, 3), from link poses (..., N, 7, 4, 4) of N arms whose
    capsule ends in their link frames are p0, p1 (N, C, 3)."""
    lead = poses.shape[:-3]
    flat = np.ascontiguousarray(poses.reshape(-1, DOF + 1, 4, 4))
    C = len(joint)
    p0 = np.ascontiguousarray(np.asarray(p0, float).reshape(-1, C, 3))
    p1 = np.ascontiguousarray(np.asarray(p1, float).reshape(-1, C, 3))
    if lead[-1] % len(p0):
        raise ValueError("capsule ends must be given per arm")
    w0, w1, mid = (np.empty((len(flat), C, 3)) for _ in range(3))
    moments = np.empty((len(flat), DOF, 3))
    _capsule_world_kernel(flat, joint, p0, p1, w0, w1, mid, moments)
    return (w0.reshape(lead + (C, 3)), w1.reshape(lead + (C, 3)), mid.reshape(lead + (C, 3)),
            moments.reshape(lead + (DOF, 3)))


@kernel("(f8[:, :, :, ::1], i8[::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1],"
        " f8[:, :, ::1], f8[:, :, ::1])", fastmath=True)
def _capsule_world_kernel(poses, joint, p0, p1, w0, w1, mid, moments) -> None:
    n_arms = p0.shape[0]  # poses are ordered (..., arm): configuration i is arm i % n_arms
    for i in range(poses.shape[0]):
        arm = i % n_arms
        for c in range(joint.shape[0]):
            T = poses[i, joint[c]]
            for r in range(3):
                a = T[r, 0] * p0[arm, c, 0] + T[r, 1] * p0[arm, c, 1] + T[r, 2] * p0[arm, c, 2] + T[r, 3]
                b = T[r, 0] * p1[arm, c, 0] + T[r, 1] * p1[arm, c, 1] + T[r, 2] * p1[arm, c, 2] + T[r, 3]
                w0[i, c, r], w1[i, c, r], mid[i, c, r] = a, b, 0.5 * (a + b)
        for k in range(DOF):
            T = poses[i, k + 1]  # joint k+1 turns about this frame's z axis through its origin
            z0, z1, z2, o0, o1, o2 = T[0, 2], T[1, 2], T[2, 2], T[0, 3], T[1, 3], T[2, 3]
            moments[i, k, 0] = z1 * o2 - z2 * o1
            moments[i, k, 1] = z2 * o0 - z0 * o2
            moments[i, k, 2] = z0 * o1 - z1 * o0


def _points_to_axes(w0: np.ndarray, w1: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points (M, N, C, S, 3) on the axes w0-w1 (M, N, C, 3) to the centres (M, S, 3),
    and their distances (M, N, C, S)."""
    c = centres[:, None, None]
    closest = closest_point_segment(w0[:, :, :, None], w1[:, :, :, None], c)
    return closest, np.linalg.norm(c - closest, axis=-1)
