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
from .kinematics import Frames, cross, forward_kinematics, point_rates, transform_points
from .problem import Obstacle, Problem, ProblemError
from .robot import DOF, ArmModel, base_transform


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


@dataclass
class _Geometry:
    """World capsule axes of one batch of configurations and what the groups share."""

    w0: np.ndarray  # (M, N, C, 3) axis start points
    w1: np.ndarray
    mid: np.ndarray
    axes: np.ndarray  # (M, N, 6, 3) joint axes
    moments: np.ndarray  # (M, N, 6, 3) axis x origin (Plucker moments)
    link_pose: np.ndarray  # (M, N, C, 4, 4)
    gradients: bool
    threshold: float  # gradients below this distance
    exact_below: float  # exact distances below this bounding-sphere gap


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
        # What every env pair k % n_other refers to, in order: ("floor",), ("base", arm,
        # capsule) or ("obstacle", index into problem.obstacles).
        others: list[tuple] = [("floor",)]
        for b in range(n):
            for c in self.static:
                seg0.append(transform_points(self.bases[b], self.p0[c]))
                seg1.append(transform_points(self.bases[b], self.p1[c]))
                rad.append(self.radius[c])
                owner.append(b)
                others.append(("base", b, int(c)))
        for o, obs in enumerate(problem.obstacles):
            if obs.type == "sphere":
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
        self.env_others = others
        self._coal_geoms = [_coal_shape(o) for o in self.coal_obstacles]
        self._coal_tfs = [coal.Transform3s(np.eye(3), o.center.astype(float))
                          for o in self.coal_obstacles]
        self._coal_centers = np.array([o.center for o in self.coal_obstacles]).reshape(-1, 3)
        self._coal_bound = np.array([o.bounding_radius() for o in self.coal_obstacles])
        self._capsule_shapes = [coal.Capsule(float(c.radius), c.length) for c in arm.capsules]
        self._capsule_frames = np.array([c.local_frame for c in arm.capsules])
        # Bounding spheres (centre = axis midpoint) for the broad phase.
        self.bound_radius = np.array([c.length / 2 + c.radius for c in arm.capsules])
        self.static_mid = (self.static_p0 + self.static_p1) / 2
        self.static_bound = np.linalg.norm(self.static_p1 - self.static_p0, axis=-1) / 2 + self.static_r
        self._request = coal.DistanceRequest()
        self._request.gjk_tolerance = 1e-9  # default 1e-6 leaves ~1e-3 relative gradient error
        self._result = coal.DistanceResult()
        self.arm_names = [a.name for a in problem.arms]
        self.env_names = (["floor"] + self.static_names
                          + [o.type for o in self.coal_obstacles])

    # ----------------------------------------------------------------------------------------
    def frames(self, q: np.ndarray) -> Frames:
        """Frames for q of shape (M, N, 6)."""
        return forward_kinematics(self.arm, self.bases, q)

    def evaluate(self, q: np.ndarray, gradients: bool = True, active_below: float | None = None,
                 exact_below: float | None = None) -> CellDistances:
        """Distances of every pair group at configurations q (M, N, 6).

        A broad phase (bounding spheres) skips the exact distance of pairs whose spheres are at
        least ``exact_below`` apart: their ``d`` is that gap, a lower bound. With ``gradients``,
        gradients are computed for the pairs closer than ``active_below``. Defaults: exact
        everywhere when ``active_below`` is None (and every gradient, densified), else exact
        below ``active_below`` -- all that a hinge penalty with that margin needs.
        """
        if exact_below is None:
            exact_below = np.inf if active_below is None else active_below
        threshold = np.inf if active_below is None else active_below
        frames = self.frames(q)
        link_pose = frames.poses[:, :, self.joint]  # (M, N, C, 4, 4)
        w0 = transform_points(link_pose, self.p0)  # (M, N, C, 3)
        w1 = transform_points(link_pose, self.p1)
        geo = _Geometry(w0, w1, (w0 + w1) / 2, frames.axes, cross(frames.axes, frames.origins),
                        link_pose, gradients, threshold, exact_below)
        groups = (self._self(geo), self._inter(geo), self._env(geo))
        if gradients and active_below is None:
            for g in groups:
                g.densify()
        return CellDistances(*groups)

    def _pairs(self, geo: "_Geometry", a_sel: tuple, b_sel: tuple, ca: np.ndarray,
               cb: np.ndarray) -> tuple[np.ndarray, tuple, np.ndarray, np.ndarray, np.ndarray]:
        """Capsule pairs between index sets a_sel / b_sel into the (M, N, C) capsule arrays.

        ca, cb: capsule indices (broadcast like the selections). Returns the distance (exact or
        the bounding-sphere gap) and, for the active entries, their indices, witness points on
        both axes and the normal from a to b.
        """
        gap = (np.linalg.norm(geo.mid[a_sel] - geo.mid[b_sel], axis=-1)
               - self.bound_radius[ca] - self.bound_radius[cb])
        exact = np.nonzero(gap < geo.exact_below)
        d = gap
        if len(exact[0]) == 0:
            empty = np.zeros((0, 3))
            return d, tuple(np.zeros(0, dtype=int) for _ in exact), empty, empty, empty
        sa = tuple(np.broadcast_to(ix, gap.shape)[exact] for ix in a_sel)
        sb = tuple(np.broadcast_to(ix, gap.shape)[exact] for ix in b_sel)
        cae, cbe = np.broadcast_to(ca, gap.shape)[exact], np.broadcast_to(cb, gap.shape)[exact]
        dist, pa, pb, nrm = capsule_capsule(geo.w0[sa], geo.w1[sa], self.radius[cae],
                                            geo.w0[sb], geo.w1[sb], self.radius[cbe])
        d = gap.copy()
        d[exact] = dist
        active = dist < geo.threshold
        return d, tuple(ix[active] for ix in exact), pa[active], pb[active], nrm[active]

    def _self(self, geo: "_Geometry") -> PairDistances:
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        m, n = geo.w0.shape[:2]
        t = np.arange(m)[:, None, None]
        arm = np.arange(n)[None, :, None]
        d, act, pa, pb, nrm = self._pairs(geo, (t, arm, a[None, None]), (t, arm, b[None, None]),
                                          a[None, None], b[None, None])
        if not geo.gradients:
            return PairDistances(d)
        t, arm, k = act
        z, mo = geo.axes[t, arm], geo.moments[t, arm]
        grad = (point_rates(z, mo, self.joint[b][k], pb, nrm) - point_rates(z, mo, self.joint[a][k], pa, nrm))
        return PairDistances(d, act, grad)

    def _inter(self, geo: "_Geometry") -> PairDistances:
        m = geo.w0.shape[0]
        if len(self.arm_pairs) == 0:
            empty = np.zeros((m, 0, len(self.inter_caps)))
            none = tuple(np.zeros(0, dtype=int) for _ in range(3))
            return PairDistances(empty, none, np.zeros((0, DOF)), np.zeros((0, DOF)))
        ia, ib = self.arm_pairs[:, 0], self.arm_pairs[:, 1]
        ca, cb = self.inter_caps[:, 0], self.inter_caps[:, 1]
        t = np.arange(m)[:, None, None]
        d, act, pa, pb, nrm = self._pairs(geo, (t, ia[None, :, None], ca[None, None]),
                                          (t, ib[None, :, None], cb[None, None]),
                                          ca[None, None], cb[None, None])
        if not geo.gradients:
            return PairDistances(d)
        t, p, k = act
        grad_a = -point_rates(geo.axes[t, ia[p]], geo.moments[t, ia[p]], self.joint[ca][k], pa, nrm)
        grad_b = point_rates(geo.axes[t, ib[p]], geo.moments[t, ib[p]], self.joint[cb][k], pb, nrm)
        return PairDistances(d, act, grad_a, grad_b)

    def _env(self, geo: "_Geometry") -> PairDistances:
        mv = self.moving
        p0, p1, r = geo.w0[:, :, mv], geo.w1[:, :, mv], self.radius[mv]  # (M, N, Cm, 3)
        m, n_arms, cm = p0.shape[:3]
        # Per part: distances (M, N, Cm, S_part) and the active entries (t, arm, cap, s) with
        # their witness points on the arm and normals (arm -> other).
        parts: list[tuple[np.ndarray, tuple, np.ndarray, np.ndarray]] = []

        # Floor: the lower end of the axis, normal pointing down. Always exact (cheap).
        low = np.where((p0[..., 2] <= p1[..., 2])[..., None], p0, p1)
        d = (low[..., 2] - r)[..., None]
        act = np.nonzero(d < geo.threshold)
        parts.append((d, act, low[act[:3]], np.tile([0.0, 0.0, -1.0], (len(act[0]), 1))))

        # Static capsules (other arms' bases) and spheres: closed form behind a broad phase.
        s = len(self.static_r)
        if s:
            gap = (np.linalg.norm(geo.mid[:, :, mv, None] - self.static_mid, axis=-1)
                   - self.bound_radius[mv][:, None] - self.static_bound)
            gap = np.where(self.own_static[None, :, None, :], np.inf, gap)
            exact = np.nonzero(gap < geo.exact_below)
            d = gap.copy()
            t, a, c, o = exact
            dist, pa, _, nrm = capsule_capsule(p0[t, a, c], p1[t, a, c], r[c], self.static_p0[o],
                                               self.static_p1[o], self.static_r[o])
            d[exact] = dist
            keep = dist < geo.threshold
            parts.append((d, tuple(ix[keep] for ix in exact), pa[keep], nrm[keep]))

        # Boxes and cylinders through coal, behind the same broad phase.
        k = len(self.coal_obstacles)
        if k:
            gap = (np.linalg.norm(geo.mid[:, :, mv, None] - self._coal_centers, axis=-1)
                   - self.bound_radius[mv][:, None] - self._coal_bound)
            d = gap.copy()
            close = np.argwhere(gap < min(geo.exact_below, self.cull_distance))
            pts, nrms, act = [], [], []
            if len(close):
                cap_pose = geo.link_pose[:, :, mv] @ self._capsule_frames[mv]  # (M, N, Cm, 4, 4)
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
                    if geo.gradients and dist < geo.threshold:
                        act.append((t, a, c, o))
                        pts.append(np.array(res.getNearestPoint1()))  # coal reuses it
                        nrms.append(np.array(res.normal))
            act_arr = np.array(act, dtype=int).reshape(-1, 4)
            parts.append((d, tuple(act_arr.T), np.array(pts, float).reshape(-1, 3),
                          np.array(nrms, float).reshape(-1, 3)))

        n_other = sum(part[0].shape[-1] for part in parts)
        d_all = np.concatenate([part[0] for part in parts], axis=-1).reshape(m, n_arms, -1)
        if not geo.gradients:
            return PairDistances(d_all)
        ts, arms, ks, pts, nrms = [], [], [], [], []
        offset = 0
        for d, (t, a, c, o), pt, nr in parts:
            ts.append(t)
            arms.append(a)
            ks.append(c * n_other + offset + o)
            pts.append(pt)
            nrms.append(nr)
            offset += d.shape[-1]
        t, a, kk = np.concatenate(ts), np.concatenate(arms), np.concatenate(ks)
        cap = kk // n_other
        grad = -point_rates(geo.axes[t, a], geo.moments[t, a], self.joint[mv][cap],
                       np.concatenate(pts), np.concatenate(nrms))
        return PairDistances(d_all, (t, a, kk), grad)

    def capsule_axes(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World capsule axis ends w0, w1 (M, N, C, 3) and link poses (M, N, C, 4, 4)."""
        link_pose = self.frames(q).poses[:, :, self.joint]
        return transform_points(link_pose, self.p0), transform_points(link_pose, self.p1), link_pose

    def distances_at(self, axes: tuple[np.ndarray, np.ndarray, np.ndarray], group: str,
                     rows: np.ndarray, g: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Exact distances of chosen entries of one group at chosen configurations.

        axes: ``capsule_axes`` of S configurations; entry e is pair k[e] of arm (or arm pair,
        for ``inter``) g[e], at configuration rows[e]. Same layout as ``evaluate``'s groups.
        """
        w0, w1, link_pose = axes
        if group == "self":
            a, b = self.self_pairs[k, 0], self.self_pairs[k, 1]
            return capsule_capsule(w0[rows, g, a], w1[rows, g, a], self.radius[a],
                                   w0[rows, g, b], w1[rows, g, b], self.radius[b])[0]
        if group == "inter":
            ia, ib = self.arm_pairs[g, 0], self.arm_pairs[g, 1]
            a, b = self.inter_caps[k, 0], self.inter_caps[k, 1]
            return capsule_capsule(w0[rows, ia, a], w1[rows, ia, a], self.radius[a],
                                   w0[rows, ib, b], w1[rows, ib, b], self.radius[b])[0]
        n_other = len(self.env_others)
        cap = self.moving[k // n_other]
        other = k % n_other
        p0, p1, r = w0[rows, g, cap], w1[rows, g, cap], self.radius[cap]
        d = np.empty(len(rows))
        floor = other == 0
        d[floor] = np.minimum(p0[floor, 2], p1[floor, 2]) - r[floor]
        n_static = len(self.static_r)
        static = (other >= 1) & (other <= n_static)
        o = other[static] - 1
        d[static] = capsule_capsule(p0[static], p1[static], r[static], self.static_p0[o],
                                    self.static_p1[o], self.static_r[o])[0]
        req, res = self._request, self._result
        tf = coal.Transform3s()
        for e in np.nonzero(other > n_static)[0]:
            pose = link_pose[rows[e], g[e], cap[e]] @ self._capsule_frames[cap[e]]
            tf.setRotation(pose[:3, :3])
            tf.setTranslation(pose[:3, 3])
            res.clear()
            j = other[e] - 1 - n_static
            d[e] = coal.distance(self._capsule_shapes[cap[e]], tf, self._coal_geoms[j],
                                 self._coal_tfs[j], req, res)
        return d

    # ----------------------------------------------------------------------------------------
    def describe_entry(self, group: str, g: int, k: int) -> str:
        """Human-readable name of pair k of arm (or arm pair, for ``inter``) g of a group."""
        arm_names = self.arm_names
        if group == "self":
            i, j = self.self_pairs[k]
            return f"self-collision {arm_names[g]}/{self.capsule_names[i]} vs {arm_names[g]}/{self.capsule_names[j]}"
        if group == "inter":
            a, b = self.arm_pairs[g]
            i, j = self.inter_caps[k]
            return f"{arm_names[a]}/{self.capsule_names[i]} vs {arm_names[b]}/{self.capsule_names[j]}"
        n_other = len(self.env_others)
        return (f"{arm_names[g]}/{self.capsule_names[self.moving[k // n_other]]} vs "
                f"{self.env_names[k % n_other]}")

    def worst_entry(self, dist: CellDistances, index: int) -> tuple[str, int, int, float]:
        """(group, g, k, distance) of the closest pair at configuration ``index``."""
        best = ("", 0, 0, np.inf)
        for group, pd in (("self", dist.self_), ("inter", dist.inter), ("env", dist.env)):
            d = pd.d[index]
            if d.size and d.min() < best[3]:
                g, k = np.unravel_index(int(d.argmin()), d.shape)
                best = (group, int(g), int(k), float(d[g, k]))
        return best

    def describe_worst(self, dist: CellDistances, index: int) -> str:
        """Human-readable closest pair at one configuration (for error messages)."""
        group, g, k, d = self.worst_entry(dist, index)
        return f"{self.describe_entry(group, g, k)} (distance {d:.3f} m)"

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
