"""The fine collision model: convex pieces of UR's CAD meshes, where the capsules cannot tell.

The capsules (``planner/collision.py``) are the planner's model: smooth, compiled, what the
cost and its gradients use. They enclose the meshes, so a capsule distance is a lower bound of
the real one -- a loose one where a round capsule end faces a flat joint cap (up to ~5 cm).
The fine model is a second lower bound, tight to ~1 mm: each link's mesh cut into convex
pieces (``tools/fit_pieces.py``; ``configs/robots/ur5e_pieces.json``, the 2F-85's in
``configs/tools/robotiq_2f85_pieces.json``; a custom tool's primitives as they are), measured
with coal. It is asked only where the capsules say "closer than allowed": a start or goal that
would be refused or warned about (``planner/states.py``), a knot or a plan step the validator
would reject (``planner/validate.py``). Both models enclose the meshes, so the larger of the
two distances is still a lower bound of the meshes'.

A pair of capsules belongs to a pair of *links* (or a link and the floor, a base, an
obstacle); the fine model answers for the whole link pair (every piece of one against every
piece of the other), which covers every capsule pair of the two links at once.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import cache

import coal
import numpy as np

from .robot import CONFIG_DIR, DOF, TOOL_LINK

ARM_PIECES = CONFIG_DIR / "robots" / "ur5e_pieces.json"
GRIPPER_PIECES = CONFIG_DIR / "tools" / "robotiq_2f85_pieces.json"
CYLINDER_SIDES = 32  # a custom tool's cylinder as a circumscribed prism (0.5 % of its radius out)


@dataclass(frozen=True)
class Piece:
    """One convex piece, rigid with a link: a coal shape at ``pose`` in the link frame, and a
    bounding sphere (``center`` in the link frame, ``radius``) for the broad phase."""

    shape: coal.CollisionGeometry
    pose: np.ndarray  # (4, 4) link frame -> shape frame
    center: np.ndarray
    radius: float


def _convex(points: np.ndarray) -> coal.Convex:
    """The convex hull of points (coal's own qhull: no scipy import on the planning path)."""
    verts = coal.StdVec_Vec3s()
    for p in np.asarray(points, float):
        verts.append(p)
    return coal.Convex.convexHull(verts, True, "Qt")


def _hull_piece(points: np.ndarray, placement: np.ndarray | None = None) -> Piece:
    pts = np.asarray(points, float)
    if placement is not None:
        pts = pts @ placement[:3, :3].T + placement[:3, 3]
    center = (pts.min(axis=0) + pts.max(axis=0)) / 2
    return Piece(_convex(pts), np.eye(4), center, float(np.linalg.norm(pts - center, axis=1).max()))


@cache
def _arm_piece_table() -> dict[str, tuple[Piece, ...]]:
    data = json.loads(ARM_PIECES.read_text())
    return {link: tuple(_hull_piece(np.array(p)) for p in pieces) for link, pieces in data["links"].items()}


@cache
def _gripper_piece_table(state: str, flange_key: tuple) -> tuple[Piece, ...]:
    data = json.loads(GRIPPER_PIECES.read_text())
    flange = np.array(flange_key).reshape(4, 4)
    return tuple(_hull_piece(np.array(p), flange) for p in data["states"][state])


def _primitive_piece(p: dict, flange: np.ndarray) -> Piece:
    """A custom tool's primitive (flange frame) as a piece in wrist 3's frame."""
    T = np.eye(4)
    kind = p["type"]
    if kind == "sphere":
        T[:3, 3] = p["center"]
        shape, radius = coal.Sphere(float(p["radius"])), float(p["radius"])
    elif kind == "capsule":
        p0, p1 = np.asarray(p["p0"], float), np.asarray(p["p1"], float)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        T[:3, :3] = _align_z(d / length if length > 1e-12 else np.array([0.0, 0.0, 1.0]))
        T[:3, 3] = (p0 + p1) / 2
        shape, radius = coal.Capsule(float(p["radius"]), length), length / 2 + float(p["radius"])
    elif kind == "box":
        T[:3, :3], T[:3, 3] = np.asarray(p["axes"], float), p["center"]
        shape, radius = coal.Box(*(float(s) for s in p["size"])), float(np.linalg.norm(p["size"]) / 2)
    else:  # cylinder: a prism around it, so the floor distance is a vertex's height
        R = float(p["radius"]) / np.cos(np.pi / CYLINDER_SIDES)
        ang = 2 * np.pi * np.arange(CYLINDER_SIDES) / CYLINDER_SIDES
        ring = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], axis=1)
        h = float(p["length"]) / 2
        local = np.vstack([ring + [0, 0, -h], ring + [0, 0, h]])
        T[:3, :3], T[:3, 3] = _align_z(np.asarray(p["axis"], float)), p["center"]
        return _hull_piece(local @ T[:3, :3].T + T[:3, 3], flange)
    pose = flange @ T
    return Piece(shape, pose, pose[:3, 3].copy(), radius)


def _align_z(axis: np.ndarray) -> np.ndarray:
    """A rotation taking z to ``axis`` (unit)."""
    z = axis / np.linalg.norm(axis)
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def tool_pieces(tool, flange: np.ndarray) -> tuple[Piece, ...]:
    """A tool's pieces in wrist 3's frame: a preset's fitted hulls, or its primitives."""
    if tool.preset is not None:
        if tool.preset != "robotiq_2f85":
            raise ValueError(f"no fine pieces for the tool preset {tool.preset!r}")
        return _gripper_piece_table(tool.state, tuple(np.asarray(flange, float).ravel()))
    return tuple(_primitive_piece(p, flange) for p in tool.spec["primitives"])


class FineModel:
    """The fine pieces of one problem's cell, answering for the link pairs of
    ``CellCollision`` entries (module doc). ``distance`` takes the link poses of one
    configuration of every arm (``Frames.poses``: (N, 7, 4, 4)) and a time (moving spheres)."""

    def __init__(self, cell):
        self.cell = cell
        table = _arm_piece_table()
        link_names = [c.link for c in cell.arm.capsules]
        # the joint whose frame each link is rigid with (``Frames.poses`` index)
        self.link_joint = {c.link: c.joint for c in cell.arm.capsules}
        self.link_joint[TOOL_LINK] = DOF
        self.pieces: list[dict[str, tuple[Piece, ...]]] = []
        for model in cell.arm_models:
            arm = {link: table[link] for link in dict.fromkeys(link_names)}
            if model.tool is not None:
                arm[TOOL_LINK] = tool_pieces(model.tool, model.flange_placement)
            self.pieces.append(arm)
        # which link every capsule slot of every arm is on
        self.capsule_link = [[""] * cell.radius.shape[1] for _ in cell.arm_models]
        for a, model in enumerate(cell.arm_models):
            for c, cap in enumerate(model.capsules):
                self.capsule_link[a][c] = cap.link
        self._req = coal.DistanceRequest()
        self._res = coal.DistanceResult()
        self._floor = coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)
        self._identity = coal.Transform3s()
        self._static_shapes = {o: coal_shape(obs) for o, obs in enumerate(cell.obstacles)
                               if not obs.moves}
        self._arrays: dict[tuple, tuple] = {}
        self._levers: dict[tuple, np.ndarray] = {}

    # --- what an entry is -----------------------------------------------------------------
    def entry_pair(self, group: str, g: int, k: int) -> tuple:
        """The link pair of entry (g, k) of a group: ((arm, link), (arm, link)) or
        ((arm, link), ("floor",) | ("obstacle", index))."""
        cell = self.cell
        if group == "self":
            i, j = cell.self_pairs[k]
            return (g, self.capsule_link[g][i]), (g, self.capsule_link[g][j])
        if group == "inter":
            a, b = cell.arm_pairs[g]
            i, j = cell.inter_caps[k]
            return (int(a), self.capsule_link[a][i]), (int(b), self.capsule_link[b][j])
        n_other = len(cell.env_others)
        cap = cell.moving[k // n_other]
        other = cell.env_others[k % n_other]
        mine = (g, self.capsule_link[g][cap])
        if other[0] == "floor":
            return mine, ("floor",)
        if other[0] == "base":
            return mine, (int(other[1]), self.capsule_link[other[1]][other[2]])
        if other[0] == "moving":  # the j-th moving sphere (``cell.moving_spheres``)
            return mine, ("moving", sum(1 for o in cell.env_others[:k % n_other] if o[0] == "moving"))
        return mine, ("obstacle", int(other[1]))

    # --- distances ---------------------------------------------------------------------
    def _obstacle(self, other: tuple, time: float):
        """(shape, pose, centre, bounding radius) of an obstacle; a moving sphere at ``time``."""
        if other[0] == "moving":
            o = self.cell.moving_spheres[other[1]]
            shape = coal.Sphere(float(o.radius))
            center = np.asarray(o.center, float) + np.asarray(o.velocity, float) * time
        else:
            o = self.cell.obstacles[other[1]]
            shape, center = self._static_shapes[other[1]], np.asarray(o.center, float)
        pose = np.eye(4)
        pose[:3, 3] = center
        return shape, pose, center, o.bounding_radius()

    def _link(self, arm: int, link: str) -> tuple:
        """(shapes, poses (P, 4, 4), centres (P, 3), radii (P,)) of a link's pieces, as arrays."""
        key = (arm, link)
        if key not in self._arrays:
            ps = self.pieces[arm][link]
            self._arrays[key] = ([p.shape for p in ps], np.array([p.pose for p in ps]),
                                 np.array([p.center for p in ps]), np.array([p.radius for p in ps]))
        return self._arrays[key]

    def _placed(self, arm: int, link: str, poses: np.ndarray):
        """A link's pieces at the link poses: shapes, world poses (P, 4, 4), centres, radii."""
        shapes, local, centers, radii = self._link(arm, link)
        T = poses[arm, self.link_joint[link]]
        return shapes, T @ local, centers @ T[:3, :3].T + T[:3, 3], radii

    def distance(self, pair: tuple, poses: np.ndarray, time: float = 0.0,
                 below: float = np.inf) -> float:
        """The fine distance of a link pair (``entry_pair``) at link poses (N, 7, 4, 4); once
        it is known to be at least ``below``, pieces farther apart are not measured (the
        result is then ``>= below``, a lower bound of the exact one). Piece pairs are measured
        in the order of their bounding spheres' gap, until that gap exceeds the best distance."""
        (a, la), other = pair
        req, res = self._req, self._res
        shapes, W, centers, radii = self._placed(a, la, poses)
        if other[0] == "floor":
            bound = centers[:, 2] - radii
            b_shapes, b_W = [self._floor], [None]
            pairs = [(i, 0) for i in np.argsort(bound)]
            bound = bound[:, None]
        else:
            if other[0] in ("obstacle", "moving"):
                shape, pose, center, radius = self._obstacle(other, time)
                b_shapes, b_W, b_centers, b_radii = [shape], pose[None], center[None], np.array([radius])
            else:
                b_shapes, b_W, b_centers, b_radii = self._placed(other[0], other[1], poses)
            bound = (np.linalg.norm(centers[:, None] - b_centers[None], axis=2)
                     - radii[:, None] - b_radii[None])
            order = np.argsort(bound, axis=None)
            pairs = zip(*np.unravel_index(order, bound.shape))
        best = np.inf
        tfs_a: dict[int, coal.Transform3s] = {}
        tfs_b: dict[int, coal.Transform3s] = {}
        for i, j in pairs:
            if bound[i, j] >= min(best, below):
                break  # neither this piece pair nor any after it is closer
            if i not in tfs_a:
                tfs_a[i] = _tf(W[i])
            if j not in tfs_b:
                tfs_b[j] = self._identity if b_W[j] is None else _tf(b_W[j])
            ta, tb = tfs_a[i], tfs_b[j]
            res.clear()
            best = min(best, coal.distance(shapes[i], ta, b_shapes[j], tb, req, res))
        if not np.isfinite(best):  # every piece pair culled
            best = below
        return best


    def levers(self, arm: int, link: str) -> np.ndarray:
        """(6,) for each joint j: a bound on the distance from joint j's axis to any point of the
        link's pieces, whatever the configuration (0 for the joints that do not move the link):
        the chain of joint origins from joint j to the link's own joint, each pair rigid in one
        link, then the farthest piece point from that joint's origin. A point of the link moves at
        most sum_j |path_j| * lever_j."""
        key = (arm, link)
        if key not in self._levers:
            poses = self.cell.frames(np.zeros((1, self.cell.n_arms, DOF))).poses[0, arm]
            origins = poses[1:, :3, 3]  # joint j + 1's axis passes through origins[j]
            jl = self.link_joint[link]
            out = np.zeros(DOF)
            if jl > 0:
                far = max(float(np.linalg.norm(poses[jl, :3, :3] @ p.center + poses[jl, :3, 3] - origins[jl - 1]))
                          + p.radius for p in self.pieces[arm][link])
                for j in range(jl - 1, -1, -1):  # joint j + 1
                    chain = sum(float(np.linalg.norm(origins[i + 1] - origins[i])) for i in range(j, jl - 1))
                    out[j] = chain + far
            self._levers[key] = out
        return self._levers[key]


    def pair_levers(self, pair: tuple) -> np.ndarray:
        """(N, 6): how far the two links of ``pair`` (``entry_pair``) can move closer per unit
        path of each joint of each arm (``levers``); a self pair moves only through the joints
        between its links, an obstacle or the floor not at all (a moving sphere's own speed is
        the caller's)."""
        (a, la), other = pair
        w = np.zeros((self.cell.n_arms, DOF))
        if len(other) == 2 and isinstance(other[1], str):  # a link of an arm
            b, lb = other
            if b == a:
                lo, hi = sorted((la, lb), key=self.link_joint.__getitem__)
                w[a] = self.levers(a, hi)
                w[a, :self.link_joint[lo]] = 0.0
            else:
                w[a], w[b] = self.levers(a, la), self.levers(b, lb)
        else:
            w[a] = self.levers(a, la)
        return w


def coal_shape(obs) -> coal.CollisionGeometry:
    """An obstacle of a problem (box, cylinder, sphere) as a coal shape at its centre."""
    if obs.type == "box":
        return coal.Box(*(float(v) for v in obs.size))
    if obs.type == "cylinder":
        return coal.Cylinder(float(obs.radius), float(obs.length))
    return coal.Sphere(float(obs.radius))


def _tf(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def refined(fine: FineModel, dist, q: np.ndarray, below, times: np.ndarray | None = None):
    """``dist`` (``CellCollision.evaluate`` at q (M, N, 6)) with every entry closer than
    ``below`` (a scalar, or per group a scalar or an array shaped like its ``d``) raised to its link pair's
    fine distance where that is larger: the better of two lower bounds of the meshes' distance.
    A link pair is measured once per configuration, however many of its capsule pairs are close.
    ``times`` (M,) s: when each configuration is (moving spheres); without, they are not refined."""
    out = {}
    poses = None
    memo: dict[tuple, float] = {}
    for name, pd in dist.groups().items():
        d = pd.d
        close = np.argwhere(d < (below[name] if isinstance(below, dict) else below)) if d.size else ()
        if not len(close):
            out[name] = pd
            continue
        if poses is None:
            poses = fine.cell.frames(q).poses
        d = d.copy()
        for m, g, k in close:
            pair = fine.entry_pair(name, int(g), int(k))
            if times is None and pair[1][0] == "moving":
                continue  # where the sphere is depends on when: the capsules' verdict stands
            key = (int(m), pair)
            if key not in memo:
                t = 0.0 if times is None else float(times[m])
                memo[key] = fine.distance(pair, poses[m], t)
            d[m, g, k] = max(d[m, g, k], memo[key])
        out[name] = dataclasses.replace(pd, d=d)
    return dataclasses.replace(dist, self_=out["self"], inter=out["inter"], env=out["env"])
