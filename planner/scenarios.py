"""The paper's benchmark scenarios: seedable random instances for the ring cells and the real cell.

Scenarios (paper Section IV-A, plus the real two-arm cell of Section IV-C):

* ``ring2``, ``ring3``, ``ring4`` -- 2, 3, 4 UR5e arms evenly on a circle of radius 0.6 m
  (and, not the paper's, ``ring6`` / ``ring8`` in ``SCALING_SCENARIOS``: 6 / 8 arms whose
  neighbours are as far apart as ring4's)
  (base z = 0), each facing the centre: the arm at angle phi has base yaw phi + pi, so its
  base +x axis points at the centre. The floor is the only static obstacle.
* ``ring2_obs`` -- ``ring2`` plus 3-5 static obstacles (boxes, cylinders, spheres) in the
  workspace the two arms share.
* ``cell`` -- the real cell: two UR5e 0.8 m apart facing each other, bases (-0.4, 0, 0, yaw 0)
  and (0.4, 0, 0, yaw pi) (``configs/cells/dual_ur5e.toml``).
* ``cell_obs`` -- ``cell`` plus 3-5 static obstacles between the arms.

An instance's start and goal are random configurations (every joint uniform in [-pi, pi],
except shoulder_lift uniform in [-pi, 0]: the upper arm above the horizontal; below it the
floor makes most instances infeasible; with ``joint_range="full"``, every joint uniform over
its whole range, +-2 pi and the elbow +-pi) with a clearance of more than ``clearance``
(0.02 m) from everything, kept only where moving every arm straight to its goal (linear joint
interpolation, all arms together, checked at ``line_samples`` >= 50 points) collides -- the
paper's "collisions would occur if each agent moved directly toward its target". Any contact
counts (self, arm-arm, floor, obstacles); note that in ``ring2`` (bases 1.2 m apart) most such
instances collide only by self-collision along the line. ``line_collision="inter"`` keeps only
instances where two arms' links touch on the line (stricter, slower to sample). Both the
clearance and the contact are judged on the validator's model (``model="fine"``: where the
capsules are closer than that, the better of theirs and the fine pieces' distance, so a state
the real arm clears but the capsules do not is drawn too, and a line touching only on the
capsules does not count); ``model="capsules"`` draws the instances of the tables measured
before the fine model.

Obstacles: 3-5 of them, each a box, cylinder or sphere whose dimensions as written in the
problem file (box ``size`` components, sphere ``radius``, cylinder ``radius`` and ``length``)
are uniform in [0.05, 0.15] m. Their centres lie in the shared workspace -- within ``reach``
(0.8 m) of at least two bases in the xy plane -- at least 0.2 m plus the obstacle's bounding
radius from every base axis (so they never overlap a base or the shoulder above it), their
lowest point at least 0.05 m above the floor and their centre at most 0.8 m high; obstacles do
not overlap each other (bounding spheres).

Determinism: instance ``i`` of scenario ``s`` with seed ``k`` is drawn from its own stream
``numpy.random.default_rng([k, crc32(s), i])``, so the same seed gives the same instances, and
instance ``i`` does not depend on how many instances are generated. Candidates are checked in
batches through ``CellCollision.evaluate`` (many configurations per call), which keeps the
rejection sampling fast even where few straight-line motions collide (``ring2``).

Only problem values are produced here; ``write_instances`` writes them as TOML files.
"""

from __future__ import annotations

import inspect
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .collision import CellCollision
from .fine import refined
from .problem import DEFAULT_DT, DEFAULT_HORIZON, Problem, parse_problem
from .robot import DOF, ArmModel, load_arm_model

RING_RADIUS = 0.6  # m
CELL_BASES = ((-0.4, 0.0, 0.0, 0.0), (0.4, 0.0, 0.0, math.pi))
SHOULDER_LIFT = 1  # joint index of shoulder_lift_joint
FLOOR_WALLS = (-1.5 * math.pi, 0.5 * math.pi)  # shoulder_lift pointing the upper arm down, in +-2 pi
ALL_GROUPS = ("self_", "inter", "env")  # CellDistances fields
LINE_COLLISION_GROUPS = {"any": ALL_GROUPS, "inter": ("inter",)}
JOINT_RANGES = ("paper", "full")
MODELS = ("fine", "capsules")
# m: a configuration whose capsules penetrate deeper than this is not asked of the pieces (the
# capsules exceed the meshes by at most 57.5 mm on the pairs measured: BENCHMARKS.md)
CAPSULE_EXCESS = 0.08
# A motion's horizon over its minimum duration at the limits: the paper's 5 s for the longest
# motion of its joint ranges (2 pi: 2.73 s) is 1.83 times it.
HORIZON_SLACK = 1.8


def ring_bases(n_arms: int, radius: float = RING_RADIUS) -> tuple[tuple[float, ...], ...]:
    """Bases [x, y, z, yaw] of ``n_arms`` arms evenly on a circle, facing its centre."""
    bases = []
    for k in range(n_arms):
        phi = 2.0 * math.pi * k / n_arms
        yaw = math.atan2(math.sin(phi + math.pi), math.cos(phi + math.pi))  # wrapped to (-pi, pi]
        x, y = radius * math.cos(phi), radius * math.sin(phi)
        bases.append((_clean(x), _clean(y), 0.0, _clean(yaw)))
    return tuple(bases)


def _clean(v: float) -> float:
    """Round away floating-point dust (6e-17 -> 0.0) so files read naturally."""
    r = round(v, 12)
    return 0.0 if r == 0 else r


@dataclass(frozen=True)
class Scenario:
    name: str
    bases: tuple[tuple[float, ...], ...]
    obstacles: bool
    description: str

    @property
    def n_arms(self) -> int:
        return len(self.bases)


SCENARIOS: dict[str, Scenario] = {
    s.name: s for s in (
        Scenario("ring2", ring_bases(2), False, "2 arms on a 0.6 m circle, floor"),
        Scenario("ring3", ring_bases(3), False, "3 arms on a 0.6 m circle, floor"),
        Scenario("ring4", ring_bases(4), False, "4 arms on a 0.6 m circle, floor"),
        Scenario("ring2_obs", ring_bases(2), True, "2 arms on a 0.6 m circle, floor, 3-5 obstacles"),
        Scenario("cell", CELL_BASES, False, "real cell: 2 UR5e 0.8 m apart, floor"),
        Scenario("cell_obs", CELL_BASES, True, "real cell: 2 UR5e 0.8 m apart, floor, 3-5 obstacles"),
    )
}


# Larger cells for the planning time against the number of arms (issue 17): rings whose
# neighbours are as far apart as ring4's (0.85 m), so that each arm shares its space with two
# neighbours as there, and the cell grows with the arms (a 0.6 m circle would put 8 bases
# 0.46 m apart, inside each other's reach everywhere).
RING_SPACING = 2.0 * RING_RADIUS * math.sin(math.pi / 4)


def spaced_ring_radius(n_arms: int) -> float:
    """The radius of the circle whose ``n_arms`` bases are ``RING_SPACING`` apart."""
    return RING_SPACING / (2.0 * math.sin(math.pi / n_arms))


SCALING_SCENARIOS: dict[str, Scenario] = {
    f"ring{n}": Scenario(f"ring{n}", ring_bases(n, spaced_ring_radius(n)), False,
                         f"{n} arms on a {spaced_ring_radius(n):.2f} m circle (neighbours 0.85 m apart), floor")
    for n in (6, 8)
}


def get_scenario(name: str) -> Scenario:
    """The paper's scenarios (``SCENARIOS``) and the larger rings (``SCALING_SCENARIOS``)."""
    known = {**SCENARIOS, **SCALING_SCENARIOS}
    try:
        return known[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r} (known: {', '.join(known)})") from None


@dataclass(frozen=True)
class GeneratorSettings:
    clearance: float = 0.02  # m, start and goal: min signed distance strictly above this
    line_samples: int = 50  # points on the straight line (endpoints included), >= 50
    batch: int = 256  # candidate configurations drawn per batch
    max_batches: int = 40  # per obstacle draw; then the obstacles are drawn again
    max_obstacle_draws: int = 50
    n_obstacles: tuple[int, int] = (3, 5)  # inclusive
    obstacle_size: tuple[float, float] = (0.05, 0.15)  # m
    reach: float = 0.8  # m, xy distance from a base counted as that arm's workspace
    base_keepout: float = 0.2  # m, plus the obstacle's bounding radius, from every base axis
    min_height: float = 0.05  # m, obstacle's lowest point above the floor
    max_center_height: float = 0.8  # m
    dt: float = DEFAULT_DT
    horizon: float = DEFAULT_HORIZON
    chunk: int = 640  # configurations per CellCollision.evaluate call (cache-friendly)
    # Which contact on the straight line makes an instance: "any" (self, arm-arm, floor,
    # obstacles, other arms' bases: the paper's criterion) or "inter" (two arms' moving links).
    line_collision: str = "any"
    # Where starts and goals are drawn: "paper" (every joint in [-pi, pi], shoulder_lift in
    # [-pi, 0]) or "full" (every joint over its whole range)
    joint_range: str = "paper"
    problem_clearance: float = 0.01  # m: the instances' clearance (Problem.clearance)
    # The model that judges the states' clearance and the straight line's contact: "fine" (the
    # better of the capsules' and UR's meshes' convex pieces: the validator's verdicts) or
    # "capsules" (the cost's model alone: the instances of the tables before the fine model)
    model: str = "fine"

    def __post_init__(self):
        if self.line_samples < 50:
            raise ValueError("line_samples must be at least 50")
        if self.line_collision not in LINE_COLLISION_GROUPS:
            raise ValueError(f"line_collision must be one of {', '.join(LINE_COLLISION_GROUPS)}")
        if self.joint_range not in JOINT_RANGES:
            raise ValueError(f"joint_range must be one of {', '.join(JOINT_RANGES)}")
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {', '.join(MODELS)}")
        if self.clearance < self.problem_clearance:
            raise ValueError("the start/goal clearance must be at least the problems' clearance")


class GenerationError(RuntimeError):
    """No instance satisfying the scenario's conditions was found within the budget."""


def _rng(seed: int, scenario: str, index: int) -> np.random.Generator:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng([int(seed), zlib.crc32(scenario.encode()), int(index)])


def draw_configurations(rng: np.random.Generator, shape: tuple[int, ...],
                        joint_range: str = "paper") -> np.ndarray:
    """Random configurations of shape (*shape, 6): "paper": joints uniform in [-pi, pi],
    shoulder_lift in [-pi, 0]; "full": every joint uniform over its limits."""
    if joint_range == "full":
        lim = load_arm_model().limits
        return rng.uniform(lim.position_lower, lim.position_upper, size=(*shape, DOF))
    q = rng.uniform(-math.pi, math.pi, size=(*shape, DOF))
    q[..., SHOULDER_LIFT] = rng.uniform(-math.pi, 0.0, size=shape)
    return q


def same_floor_band(starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(M,) whether every arm's start and goal (M, N, 6) lie in one connected band of
    shoulder_lift. At shoulder_lift = pi/2 (+ 2 pi k) the upper arm points straight down and its
    elbow is 0.26 m below the floor whatever the other joints are, so no motion can pass it: a
    start and a goal on either side of it (possible over the full +-2 pi range) cannot be joined."""
    lo = np.minimum(starts[..., SHOULDER_LIFT], goals[..., SHOULDER_LIFT])
    hi = np.maximum(starts[..., SHOULDER_LIFT], goals[..., SHOULDER_LIFT])
    crossed = np.zeros(lo.shape, dtype=bool)
    for wall in FLOOR_WALLS:
        crossed |= (lo <= wall) & (wall <= hi)
    return ~crossed.any(axis=-1)


def _draw_obstacle(rng: np.random.Generator, settings: GeneratorSettings) -> dict[str, Any]:
    lo, hi = settings.obstacle_size
    kind = ("box", "cylinder", "sphere")[int(rng.integers(3))]
    if kind == "box":
        size = rng.uniform(lo, hi, size=3)
        return {"type": "box", "size": [float(v) for v in size], "_half_height": size[2] / 2,
                "_bound": float(np.linalg.norm(size) / 2), "_bound_xy": float(np.linalg.norm(size[:2]) / 2)}
    if kind == "sphere":
        r = float(rng.uniform(lo, hi))
        return {"type": "sphere", "radius": r, "_half_height": r, "_bound": r, "_bound_xy": r}
    r, length = float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))
    return {"type": "cylinder", "radius": r, "length": length, "_half_height": length / 2,
            "_bound": math.hypot(r, length / 2), "_bound_xy": r}


def draw_obstacles(rng: np.random.Generator, bases: np.ndarray,
                   settings: GeneratorSettings = GeneratorSettings()) -> list[dict[str, Any]]:
    """3-5 random obstacles (problem-file dicts) in the workspace shared by the arms at ``bases``."""
    bases_xy = np.asarray(bases, dtype=float)[:, :2]
    lo_n, hi_n = settings.n_obstacles
    count = int(rng.integers(lo_n, hi_n + 1))
    span_lo = bases_xy.min(axis=0) - settings.reach
    span_hi = bases_xy.max(axis=0) + settings.reach
    placed: list[dict[str, Any]] = []
    attempts = 0
    while len(placed) < count:
        attempts += 1
        if attempts > 10000:
            raise GenerationError("cannot place the obstacles in the shared workspace")
        obs = _draw_obstacle(rng, settings)
        xy = rng.uniform(span_lo, span_hi)
        z_lo = obs["_half_height"] + settings.min_height
        z = float(rng.uniform(z_lo, max(z_lo, settings.max_center_height)))
        dist = np.linalg.norm(bases_xy - xy, axis=1)
        if np.count_nonzero(dist <= settings.reach) < min(2, len(bases_xy)):
            continue
        if np.any(dist < settings.base_keepout + obs["_bound_xy"]):
            continue
        center = np.array([xy[0], xy[1], z])
        if any(np.linalg.norm(center - np.array(o["center"])) < obs["_bound"] + o["_bound"]
               for o in placed):
            continue
        obs["center"] = [float(v) for v in center]
        placed.append(obs)
    return [{k: v for k, v in o.items() if not k.startswith("_")} for o in placed]


def instance_horizon(starts: np.ndarray, goals: np.ndarray, settings: GeneratorSettings,
                     robot: ArmModel) -> float:
    """The settings' horizon, or, for a motion that needs more, ``HORIZON_SLACK`` times its
    minimum duration (whole dt steps). With the paper's joint ranges no motion needs more
    than 2.73 s, so every paper instance keeps the 5 s horizon."""
    need = float(np.max(robot.limits.min_durations(np.asarray(goals) - np.asarray(starts))))
    if HORIZON_SLACK * need <= settings.horizon:
        return settings.horizon
    return math.ceil(HORIZON_SLACK * need / settings.dt - 1e-9) * settings.dt


def _problem_dict(name: str, bases, starts, goals, obstacles, settings: GeneratorSettings,
                  robot: ArmModel | None = None) -> dict:
    horizon = settings.horizon if robot is None else instance_horizon(starts, goals, settings, robot)
    return {
        "name": name, "dt": settings.dt, "horizon": round(horizon, 9),
        "clearance": settings.problem_clearance,
        "arms": [{"name": f"a{i}", "base": [float(v) for v in b],
                  "start": [float(v) for v in s], "goal": [float(v) for v in g]}
                 for i, (b, s, g) in enumerate(zip(bases, starts, goals))],
        "obstacles": list(obstacles),
    }


def min_distances(cell: CellCollision, q: np.ndarray, chunk: int = 640,
                  groups: tuple[str, ...] = ALL_GROUPS,
                  exact_below: float | None = None) -> np.ndarray:
    """Minimum signed distance over all pairs for each configuration q (M, N, 6) -> (M,).

    ``groups``: which pair groups of ``CellCollision.evaluate`` count (default all). With
    ``exact_below``, the collision model's broad phase may skip pairs whose bounding spheres are
    farther apart than that: a result below ``exact_below`` is exact, one above it is only known
    to be above it -- all that threshold tests below ``exact_below`` need, and much faster.
    """
    m = q.shape[0]
    out = np.empty(m)
    kwargs = {"exact_below": exact_below} if exact_below is not None and _has_broad_phase(cell) else {}
    for lo in range(0, m, chunk):
        part = q[lo:lo + chunk]
        out[lo:lo + len(part)] = _per_config_minimum(cell.evaluate(part, gradients=False, **kwargs),
                                                     len(part), groups)
    return out


def verdict_minimum(cell: CellCollision, q: np.ndarray, below: float, chunk: int = 640,
                    groups: tuple[str, ...] = ALL_GROUPS) -> np.ndarray:
    """``min_distances`` on the validator's model: per configuration (M, N, 6), where the capsules
    read at most ``below``, the better of the capsules' and the fine pieces' distance of every
    entry closer than ``below`` (``planner.fine.refined``). Exact below ``below``."""
    out = min_distances(cell, q, chunk, groups, exact_below=below + 0.05)
    close = np.flatnonzero((out <= below) & (out > -CAPSULE_EXCESS))
    for lo in range(0, len(close), chunk):
        idx = close[lo:lo + chunk]
        dist = cell.evaluate(q[idx], gradients=False, exact_below=below + 1e-3)
        out[idx] = _per_config_minimum(refined(cell.fine, dist, q[idx], below), len(idx), groups)
    return out


def _has_broad_phase(cell: CellCollision) -> bool:
    try:
        return "exact_below" in inspect.signature(cell.evaluate).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return False


def _per_config_minimum(dist, m: int, names: tuple[str, ...] = ALL_GROUPS) -> np.ndarray:
    groups = [getattr(dist, g, None) for g in names]
    if all(g is not None and hasattr(g, "d") for g in groups):
        parts = [g.d.reshape(m, -1) for g in groups]
        parts = [p for p in parts if p.shape[1]]
        return np.min(np.concatenate(parts, axis=1), axis=1) if parts else np.full(m, np.inf)
    raise TypeError("CellCollision.evaluate result without per-group distances")


def straight_lines(starts: np.ndarray, goals: np.ndarray, samples: int) -> np.ndarray:
    """(P, S, N, 6): ``samples`` evenly spaced points (ends included) of each straight joint-space
    line from starts (P, N, 6) to goals."""
    s = np.linspace(0.0, 1.0, samples)
    return starts[:, None] + (goals - starts)[:, None] * s[None, :, None, None]


def straight_line_minimum(cell: CellCollision, starts: np.ndarray, goals: np.ndarray,
                          samples: int = 50, chunk: int = 640,
                          stop_at_collision: bool = False,
                          groups: tuple[str, ...] = ALL_GROUPS,
                          exact_below: float | None = None) -> np.ndarray:
    """Min distance along the straight joint-space line of each (start, goal) pair (P, N, 6).

    With ``stop_at_collision`` the pairs after the first colliding one are left at +inf;
    ``exact_below`` as in ``min_distances``.
    """
    n_pairs = starts.shape[0]
    out = np.full(n_pairs, np.inf)
    per_chunk = max(1, chunk // samples)
    for lo in range(0, n_pairs, per_chunk):
        a, b = starts[lo:lo + per_chunk], goals[lo:lo + per_chunk]
        line = straight_lines(a, b, samples)  # (p, S, N, 6)
        d = min_distances(cell, line.reshape(-1, *a.shape[1:]), chunk=len(a) * samples,
                          groups=groups, exact_below=exact_below)
        out[lo:lo + len(a)] = d.reshape(len(a), samples).min(axis=1)
        if stop_at_collision and np.any(out[lo:lo + len(a)] < 0):
            break
    return out


def generate_instance(scenario: str | Scenario, index: int, seed: int = 0,
                      settings: GeneratorSettings | None = None) -> Problem:
    """Instance ``index`` of a scenario (a validated ``Problem`` named like ``ring2-0007``)."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    st = settings or GeneratorSettings()
    rng = _rng(seed, sc.name, index)
    name = f"{sc.name}-{index:04d}"
    bases = np.array(sc.bases, dtype=float)
    n = sc.n_arms
    zeros = np.zeros((n, DOF))
    exact = max(st.clearance, 0.0) + 0.05  # the tests below are at clearance and at 0
    for _ in range(st.max_obstacle_draws if sc.obstacles else 1):
        obstacles = draw_obstacles(rng, bases, st) if sc.obstacles else []
        template = parse_problem(_problem_dict(name, bases, zeros, zeros, obstacles, st))
        cell = CellCollision(template)
        for _ in range(st.max_batches):
            q = draw_configurations(rng, (2 * st.batch, n), st.joint_range)
            if st.model == "fine":
                ok = verdict_minimum(cell, q, st.clearance, st.chunk) > st.clearance
            else:
                ok = min_distances(cell, q, st.chunk, exact_below=exact) > st.clearance
            valid = q[ok]
            pairs = len(valid) // 2
            if pairs == 0:
                continue
            starts, goals = valid[0:2 * pairs:2], valid[1:2 * pairs:2]
            keep = same_floor_band(starts, goals)
            starts, goals = starts[keep], goals[keep]
            if not len(starts):
                continue
            groups = LINE_COLLISION_GROUPS[st.line_collision]
            line_min = straight_line_minimum(cell, starts, goals, st.line_samples, st.chunk,
                                             stop_at_collision=True, groups=groups, exact_below=exact)
            for k in np.flatnonzero(line_min < 0.0):
                if st.model == "fine":  # the contact confirmed on the pieces
                    line = straight_lines(starts[k][None], goals[k][None], st.line_samples)[0]
                    if not verdict_minimum(cell, line, 0.0, st.chunk, groups).min() < 0.0:
                        continue
                return parse_problem(_problem_dict(name, bases, starts[k], goals[k], obstacles, st,
                                                   template.robot), robot=template.robot)
    raise GenerationError(f"{name}: no start/goal pair found whose straight-line motion collides")


def generate(scenario: str, count: int, seed: int = 0, settings: GeneratorSettings | None = None,
             first: int = 0, on_instance: Callable[[int, int, Problem], None] | None = None
             ) -> list[Problem]:
    """Instances ``first .. first + count - 1`` of a scenario.

    ``on_instance(done, count, problem)`` is called after each one (for progress display).
    """
    if count < 0:
        raise ValueError("count must be non-negative")
    sc = get_scenario(scenario)
    out = []
    for k in range(count):
        problem = generate_instance(sc, first + k, seed, settings)
        out.append(problem)
        if on_instance is not None:
            on_instance(k + 1, count, problem)
    return out


def write_problems(problems: list[Problem], out_dir: str | Path) -> list[Path]:
    """Write problems as ``<name>.toml`` files into ``out_dir`` (created); returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for p in problems:
        path = out / f"{p.name}.toml"
        path.write_text(p.to_toml())
        paths.append(path)
    return paths


def write_instances(scenario: str, count: int, out_dir: str | Path, seed: int = 0,
                    settings: GeneratorSettings | None = None,
                    on_instance: Callable[[int, int, Problem], None] | None = None) -> list[Path]:
    """Generate ``count`` instances of a scenario and write them as TOML files into ``out_dir``."""
    return write_problems(generate(scenario, count, seed, settings, on_instance=on_instance), out_dir)
