"""Decoupled sampling paths: each arm's own path, then a schedule that keeps them apart.

RRT-Connect over the stacked joint space of two arms (``planner.sampling``) has to find a
narrow passage for one arm and the timing against the other at the same time, in 12
dimensions. When one arm's way around the obstacles is hard to find, it finds neither. This
module splits the two problems (path-velocity decomposition, as in Kant & Zucker's and
O'Donnell & Lozano-Perez's coordination diagrams):

1. **Paths.** Every arm alone in the cell -- the obstacles, the floor, and in place of each
   other arm a vertical cylinder around its base that holds its base and shoulder in every
   pan angle (``base_keepouts``: what that arm occupies whatever it does) -- gets a shortcut
   RRT-Connect path from its start to its goal: a 6-dimensional search.
2. **Schedule.** For two arms, the coordination space (s_0, s_1) -- how far along its path
   each arm is -- is sampled on a grid at about ``step`` rad of joint motion per cell; a grid
   node is free when the two arms at those points keep the margin from each other (and from
   the other arm's base). A breadth-first search over the 8-neighbour grid (an arm may wait or
   back up) finds the schedule with the fewest steps from (0, 0) to (end, end); every edge of
   it is then proven clear with ``MotionChecker.segment_clear``, and a node whose edge fails
   is dropped and the search repeated.

The result is an ordinary stacked-space polyline (``SampledPath``), shortcut in the stacked
space like every sampling path, that the strategy times, refines with the game or returns.
It is complete for the given paths (up to the grid), not for the problem: when every schedule
of these two paths collides, another seed gives other paths.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import replace

import numpy as np

from .baselines.common import MotionChecker, start_goal
from .problem import Problem, parse_problem
from .sampling import SampledPath, SamplingSettings, problem_seed, rrt_connect, shortcut

MAX_GRID = 160  # points per arm path on the coordination grid
REPAIRS = 40  # failed edges dropped before giving up on a pair of paths


def base_keepouts(problem: Problem, index: int) -> list[dict]:
    """Problem-file cylinders enclosing every other arm's base and shoulder capsules at any pan
    angle (the capsules on joints 0 and 1 turn about the base's vertical axis)."""
    arm = problem.robot
    fixed = [c for c in arm.capsules if c.joint <= 1]
    radius = max(max(np.hypot(*c.p0[:2]), np.hypot(*c.p1[:2])) + c.radius for c in fixed)
    lo = min(min(c.p0[2], c.p1[2]) - c.radius for c in fixed)
    hi = max(max(c.p0[2], c.p1[2]) + c.radius for c in fixed)
    out = []
    for k, other in enumerate(problem.arms):
        if k != index:
            x, y, z = (float(v) for v in other.base[:3])
            out.append({"type": "cylinder", "center": [x, y, z + (lo + hi) / 2],
                        "radius": float(radius), "length": float(hi - lo)})
    return out


def arm_alone(problem: Problem, index: int) -> Problem:
    """Arm ``index`` alone with the obstacles and the other arms' ``base_keepouts``."""
    data = problem.to_dict()
    data["arms"] = [data["arms"][index]]
    data["obstacles"] = list(data.get("obstacles", [])) + base_keepouts(problem, index)
    return parse_problem(data, robot=problem.robot)


def resample(waypoints: np.ndarray, step: float, max_points: int = MAX_GRID) -> np.ndarray:
    """Points along a polyline (W, D) at most ``step`` apart (by arc length), ends included."""
    w = np.asarray(waypoints, float)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])
    count = int(np.clip(np.ceil(cum[-1] / step) + 1, 2, max_points))
    s = np.linspace(0.0, cum[-1], count)
    return np.stack([np.interp(s, cum, w[:, k]) for k in range(w.shape[1])], axis=1)


def _grid_path(free: np.ndarray) -> list[tuple[int, int]] | None:
    """Fewest-step 8-neighbour path over free grid nodes from (0, 0) to the far corner."""
    n0, n1 = free.shape
    goal = (n0 - 1, n1 - 1)
    if not free[0, 0] or not free[goal]:
        return None
    parent = {(0, 0): None}
    queue = deque([(0, 0)])
    moves = [(1, 1), (1, 0), (0, 1), (1, -1), (-1, 1), (-1, 0), (0, -1), (-1, -1)]  # forward first
    while queue:
        node = queue.popleft()
        if node == goal:
            out = []
            while node is not None:
                out.append(node)
                node = parent[node]
            return out[::-1]
        for di, dj in moves:
            nb = (node[0] + di, node[1] + dj)
            if 0 <= nb[0] < n0 and 0 <= nb[1] < n1 and nb not in parent and free[nb]:
                parent[nb] = node
                queue.append(nb)
    return None


def schedule(paths: list[np.ndarray], checker: MotionChecker, step: float
             ) -> np.ndarray | None:
    """A clear stacked-space polyline (W, 2, 6) moving two arms along their own ``paths``
    ((W_i, 6) each), or None when no schedule on the grid keeps them apart."""
    a, b = (resample(p, step) for p in paths)
    q = np.empty((len(a), len(b), 2, a.shape[1]))
    q[:, :, 0] = a[:, None]
    q[:, :, 1] = b[None, :]
    free = checker.valid(q.reshape(-1, 2, a.shape[1])).reshape(len(a), len(b))
    for _ in range(REPAIRS):
        nodes = _grid_path(free)
        if nodes is None:
            return None
        for u, v in zip(nodes[:-1], nodes[1:]):
            if not checker.segment_clear(q[u], q[v]):
                free[v if v != nodes[-1] else u] = False
                break
        else:
            return np.array([q[n] for n in nodes])
    return None


def coordinated_path(problem: Problem, checker: MotionChecker, salt: int = 0,
                     settings: SamplingSettings | None = None,
                     step: float = 0.05) -> SampledPath | None:
    """Each arm's own RRT-Connect path, scheduled against the other's (module doc); the same
    for the same problem and ``salt``. Two arms only (None otherwise, or when nothing is found
    within ``settings.time_limit``)."""
    s = settings or SamplingSettings()
    if problem.n_arms != 2:
        return None
    t0 = time.perf_counter()
    deadline = t0 + s.time_limit
    seed = problem_seed(problem, salt)
    rng = np.random.default_rng(seed)
    paths, nodes, raw_length = [], 0, 0.0
    for i in range(problem.n_arms):
        alone = arm_alone(problem, i)
        arm_checker = MotionChecker(alone, margin=checker.margin)
        left = deadline - time.perf_counter()
        if left <= 0:
            return None
        raw, used = rrt_connect(alone, arm_checker, rng, replace(s, time_limit=left))
        nodes += used
        if raw is None:
            return None
        raw_length += float(np.sum(np.linalg.norm(np.diff(raw[:, 0], axis=0), axis=1)))
        paths.append(shortcut(raw, arm_checker, rng, s)[:, 0])
    joint = schedule(paths, checker, step)
    t1 = time.perf_counter()
    if joint is None:
        return None
    start, goal = start_goal(problem)
    joint[0], joint[-1] = start, goal
    short = shortcut(joint, checker, rng, s)
    return SampledPath(short, seed, nodes, len(joint), raw_length, t1 - t0,
                       time.perf_counter() - t1, method="coordinated")
