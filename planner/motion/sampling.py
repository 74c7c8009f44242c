"""Collision-free joint-space paths by sampling: RRT-Connect over the stacked joint space of all
arms, then random shortcutting, both seeded per problem.

This is the same algorithm as OMPL's ``RRTConnect`` (two trees, one from the start and one from
the goal; each round extends one tree by at most ``range`` toward a uniform sample and then
greedily connects the other tree to the new node; the trees swap roles every round), with the
same edge check as the OMPL baseline (``MotionChecker.segment_clear``: a straight segment is
accepted only when every pair provably keeps the margin along all of it). It is written here
instead of calling OMPL because the OMPL bindings cannot seed a planner's sampler: OMPL seeds
every sampler from one process-wide generator that can be seeded only once, so an OMPL path
depends on everything planned before it in the process. Here the random generator is created
per call from the problem's content (``problem_seed``), so a problem always gets the same path.

Shortcutting: pick two random points along the path (by arc length); when the straight segment
between them is clear, it replaces the part of the path between them. Rounds stop after
``patience`` failed tries in a row or ``shortcut_rounds`` tries.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass

import numpy as np

from ..problem import Problem
from ..robot import DOF
from .checker import MotionChecker, start_goal


@dataclass(frozen=True)
class SamplingSettings:
    range: float = 2.0  # rad: longest tree edge in the stacked space (as the OMPL baseline)
    time_limit: float = 10.0  # s for the tree search
    max_nodes: int = 20000  # per tree
    shortcut_rounds: int = 80
    patience: int = 20  # failed shortcut tries in a row before shortcutting stops
    # m beyond the problem's clearance that every edge provably keeps (the validator demands the
    # clearance). The OMPL baselines' 1 cm shuts narrow passages: on the cell_obs instances
    # that nothing solved in 120 s with 2 cm (at the 1 cm clearance), 1.2 cm solved 5 of 20 in
    # 60 s, and 18 of the 19 the strategy had solved by sampling at 2 cm (BENCHMARKS.md). The
    # game's refinement moves the path off the margin.
    margin: float = 0.002
    # Samples are drawn per joint within this much (rad) of the interval between the joint's
    # start and goal (and within the joint limits); None: the whole joint range.
    padding: float | None = np.pi / 2
    guide_stride: int = 5  # knots of a guide trajectory between two tree nodes
    # Where edges are judged on the fine pieces too (``MotionChecker``): "near_ends" (a start or
    # goal the capsules put inside the margin) or "everywhere" (the real arm's passages; on the
    # full-range tables 3-5x slower sampling, 2 of cell_obs's 13 unsolved solved but 3 others
    # lost to the time limit: BENCHMARKS.md, not the default)
    pieces: str = "near_ends"


@dataclass
class SampledPath:
    """A collision-free polyline (W, N, 6) from the problem's start to its goal."""

    waypoints: np.ndarray
    seed: int
    nodes: int  # tree nodes of both trees
    raw_waypoints: int  # before shortcutting
    raw_length: float  # rad (Euclidean in the stacked space), before shortcutting
    search_s: float
    shortcut_s: float
    margin: float = 0.0  # m: the clearance its edges provably keep

    @property
    def length(self) -> float:
        return polyline_length(self.waypoints)

    def summary(self) -> dict:
        return {"seed": self.seed, "nodes": self.nodes, "raw_waypoints": self.raw_waypoints,
                "waypoints": len(self.waypoints), "raw_length": round(self.raw_length, 4),
                "length": round(self.length, 4), "search_s": round(self.search_s, 4),
                "shortcut_s": round(self.shortcut_s, 4), "margin": self.margin}


def problem_seed(problem: Problem, salt: int = 0) -> int:
    """A seed from the problem's content (arms, obstacles, timing) and ``salt``."""
    return zlib.crc32(f"{salt}\n{problem.to_toml()}".encode())


def polyline_length(waypoints: np.ndarray) -> float:
    """Euclidean length of a stacked-space polyline (W, ...)."""
    w = np.asarray(waypoints, float).reshape(len(waypoints), -1)
    return float(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1)))


class _Tree:
    """Nodes (stacked configurations) with parent links; brute-force nearest neighbour."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.q = np.empty((capacity, root.size))
        self.parent = np.empty(capacity, dtype=int)
        self.q[0], self.parent[0], self.size = root, -1, 1

    def full(self) -> bool:
        return self.size >= len(self.q)

    def nearest(self, x: np.ndarray) -> int:
        d = self.q[:self.size] - x
        return int(np.argmin(np.einsum("ij,ij->i", d, d)))

    def add(self, x: np.ndarray, parent: int) -> int:
        self.q[self.size], self.parent[self.size] = x, parent
        self.size += 1
        return self.size - 1

    def branch(self, node: int) -> list[np.ndarray]:
        """Configurations from ``node`` back to the root."""
        out = []
        while node >= 0:
            out.append(self.q[node])
            node = int(self.parent[node])
        return out


_TRAPPED, _ADVANCED, _REACHED = 0, 1, 2


def _grow(tree: _Tree, target: np.ndarray, step: float, clear) -> tuple[int, int]:
    """Extend ``tree`` toward ``target`` by at most ``step``: (status, new node or -1)."""
    near = tree.nearest(target)
    delta = target - tree.q[near]
    dist = float(np.linalg.norm(delta))
    reached = dist <= step
    new = target if reached else tree.q[near] + delta * (step / dist)
    if not clear(tree.q[near], new):
        return _TRAPPED, -1
    return (_REACHED if reached else _ADVANCED), tree.add(new, near)


def _seed_tree(tree: _Tree, guide: np.ndarray, clear) -> None:
    """Add the clear beginning of the polyline ``guide`` (K, D), which starts at the tree's root,
    as a chain of nodes."""
    node = 0
    for k in range(1, len(guide)):
        if tree.full() or not clear(tree.q[node], guide[k]):
            return
        node = tree.add(guide[k], node)


def rrt_connect(problem: Problem, checker: MotionChecker, rng: np.random.Generator,
                settings: SamplingSettings,
                guides: tuple[np.ndarray, ...] = ()) -> tuple[np.ndarray | None, int]:
    """RRT-Connect from start to goal: (waypoints (W, N, 6) or None, nodes used).

    ``guides``: trajectories (K, N, 6) from the start to (near) the goal, e.g. a game iterate
    that ends in collision; their clear beginnings grow the start tree and their clear ends
    (walked backward from the goal) the goal tree before sampling starts.
    """
    n = problem.n_arms
    start, goal = start_goal(problem)
    lim = problem.robot.limits
    lower, upper = np.tile(lim.position_lower, n), np.tile(lim.position_upper, n)
    if settings.padding is not None:
        lower = np.maximum(lower, np.minimum(start, goal).ravel() - settings.padding)
        upper = np.minimum(upper, np.maximum(start, goal).ravel() + settings.padding)

    def clear(a: np.ndarray, b: np.ndarray) -> bool:
        return checker.segment_clear(a.reshape(n, DOF), b.reshape(n, DOF))

    if clear(start.ravel(), goal.ravel()):
        return np.stack([start, goal]), 2
    trees = [_Tree(start.ravel(), settings.max_nodes), _Tree(goal.ravel(), settings.max_nodes)]
    for guide in guides:
        g = np.asarray(guide, float).reshape(len(guide), -1)[::settings.guide_stride]
        _seed_tree(trees[0], np.concatenate([start.reshape(1, -1), g[1:]]), clear)
        _seed_tree(trees[1], np.concatenate([goal.reshape(1, -1), g[::-1][1:]]), clear)
    deadline = time.perf_counter() + settings.time_limit
    grow_start = True  # which tree is extended toward the sample this round
    while time.perf_counter() < deadline and not any(t.full() for t in trees):
        a, b = (trees[0], trees[1]) if grow_start else (trees[1], trees[0])
        status, node = _grow(a, rng.uniform(lower, upper), settings.range, clear)
        if status != _TRAPPED:
            target = a.q[node]
            status_b, node_b = _grow(b, target, settings.range, clear)
            while status_b == _ADVANCED and not b.full():
                status_b, node_b = _grow(b, target, settings.range, clear)
            if status_b == _REACHED:
                from_a, from_b = a.branch(node), b.branch(node_b)[1:]  # b's last node is target
                from_start, from_goal = (from_a, from_b) if grow_start else (from_b, from_a)
                path = np.array(from_start[::-1] + from_goal).reshape(-1, n, DOF)
                path[0], path[-1] = start, goal
                return path, trees[0].size + trees[1].size
        grow_start = not grow_start
    return None, trees[0].size + trees[1].size


def _point_at(w: np.ndarray, cum: np.ndarray, s: float) -> tuple[int, np.ndarray]:
    """The segment index and the point at arc length s along the polyline w (W, D)."""
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(w) - 2))
    span = cum[i + 1] - cum[i]
    f = (s - cum[i]) / span if span > 0 else 0.0
    return i, w[i] + f * (w[i + 1] - w[i])


def shortcut(waypoints: np.ndarray, checker: MotionChecker, rng: np.random.Generator,
             settings: SamplingSettings) -> np.ndarray:
    """Shorten a clear polyline (W, N, 6) by replacing parts of it with clear straight segments."""
    shape = waypoints.shape[1:]
    w = np.asarray(waypoints, float).reshape(len(waypoints), -1)
    failures = 0
    for _ in range(settings.shortcut_rounds):
        if len(w) < 3 or failures >= settings.patience:
            break
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])
        s0, s1 = np.sort(rng.uniform(0.0, cum[-1], 2))
        i, p = _point_at(w, cum, s0)
        j, r = _point_at(w, cum, s1)
        if j <= i:  # both points on one segment: nothing to gain
            failures += 1
            continue
        if not checker.segment_clear(p.reshape(shape), r.reshape(shape)):
            failures += 1
            continue
        failures = 0
        w = np.concatenate([w[:i + 1], [p, r], w[j + 1:]])
        keep = np.concatenate([[True], np.any(np.abs(np.diff(w, axis=0)) > 1e-9, axis=1)])
        w = w[keep]
    return w.reshape((len(w),) + shape)


def sample_path(problem: Problem, checker: MotionChecker | None = None, salt: int = 0,
                settings: SamplingSettings | None = None,
                guides: tuple[np.ndarray, ...] = ()) -> SampledPath | None:
    """A shortcut RRT-Connect path for ``problem`` (None when none is found in time), the same
    for the same problem and ``salt`` (different salts: different paths, e.g. other homotopies)."""
    s = settings or SamplingSettings()
    checker = checker or MotionChecker(problem, margin=problem.clearance + s.margin, pieces=s.pieces)
    seed = problem_seed(problem, salt)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    raw, nodes = rrt_connect(problem, checker, rng, s, guides)
    t1 = time.perf_counter()
    if raw is None:
        return None
    short = shortcut(raw, checker, rng, s)
    return SampledPath(short, seed, nodes, len(raw), polyline_length(raw), t1 - t0,
                       time.perf_counter() - t1, checker.margin)
