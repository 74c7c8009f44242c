"""Re-solving the game from a running plan, and splicing the result in without a jump (issue 16).

A plan is executing; the world changes (new goals, obstacles added, moved or removed). The game
is solved again from the state the running plan will be in at a *splice knot* k (a knot far
enough ahead that the solve is done before the executor gets there), warm-started from the
running plan itself, and the result replaces the running plan from knot k on:

    running:  knots 0 .. k .. T          (executing; the executor is before knot k - 1)
    tail:     the game from running[k] (position and velocity) to the new goals, at rest
    spliced:  running[0 .. k] + tail[1 ..]

Continuity. The executor (``ilqarm_exec.execution.interpolate``) streams the knots through
Ruckig segments whose boundary states are the knot positions, velocities and *knot
accelerations* (the mean of the two adjacent steps' constant accelerations). The spliced plan
has the running plan's knots up to k and its controls up to step k - 1, so every segment that
ends at or before knot k - 1 is the running plan's own, and the segment across the splice is
continuous in position, velocity and acceleration like every other. Swapping the plan while the
executor is in a segment that ends at or before knot k - 1 is therefore invisible in the
stream; ``earliest_splice_knot`` says which knot that is for a given plan time and solve time.

Warm start. The running plan's remaining controls, cut or padded (with zeros) to the tail's
horizon, plus the least-effort linear-acceleration correction that moves where they end to the
new goals at rest (``solver.state_change_controls``: the dynamics are linear, so this is exact).
With an unchanged world the warm start *is* the running plan's remainder, already converged.
A cold solve of the same tail problem (the solver's default initializations from the moving
start) is what the warm one is measured against (``tools/bench_replan.py``).

Nothing here knows about transport or execution: the executor decides when to re-solve and
whether to swap; ``prefix_report`` tells it whether the part of the running plan it will still
execute before the splice is safe in the new world.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .cell_models import CellModels
from .collision import CellCollision
from .fields import ProblemError
from .plan import Plan
from .problem import Problem
from .robot import DOF
from .solver import ILQGameSolver, PlannerOptions, state_change_controls
from .states import GOAL_DWELL_S, check_states, minimum_duration
from .validate import COLLISION_ISSUE, CellValidator, ValidationReport

SEGMENTS_AHEAD = 2  # the splice knot is at least this many knots after the executing segment's start
GOAL_WAIT_S = 5.0  # s: a tail may arrive this much later than planned to wait for a moving sphere at its goal
GOAL_LEAD_S = 0.5  # s: ... then its goal clear of the sphere from this long before it ends there


@dataclass(frozen=True)
class ReplanOptions:
    """How the tail is solved."""

    planner: PlannerOptions = field(default_factory=lambda: PlannerOptions(max_iterations=60, time_limit=2.0))
    min_steps: int = 10  # the tail is never shorter than this (a changed goal needs room)
    # The tail lasts at least this times the time the remaining motion needs at the joint limits.
    duration_margin: float = 1.5
    cold_fallback: bool = True  # warm start not valid: try the default initializations too
    # The tail's horizon times this (>= 1): a caller whose executor refuses a tail (its jerk
    # limit: the game bounds accelerations, not their change) asks again with a slower one.
    stretch: float = 1.0


@dataclass
class Splice:
    """A re-solve from ``running`` at ``knot`` and its result."""

    plan: Plan  # the spliced plan (running knots 0..knot, then the tail); valid when ``success``
    tail: Plan  # the re-solve alone, from the running plan's state at ``knot``
    knot: int
    warm: bool  # the warm start gave the tail (False: the cold fallback did)
    solve_time_s: float  # the tail's solve, set-up included

    @property
    def success(self) -> bool:
        return bool(self.tail.success)

    @property
    def iterations(self) -> int:
        return int(self.tail.iterations)

    def summary(self) -> dict:
        return {"knot": self.knot, "warm": self.warm, "success": self.success,
                "iterations": self.iterations, "solve_time_s": round(self.solve_time_s, 6),
                "route": self.tail.route, "message": self.tail.message}


def earliest_splice_knot(running: Plan, plan_time_s: float, solve_time_s: float) -> int | None:
    """The first knot a re-solve started at plan time ``plan_time_s`` and taking
    ``solve_time_s`` (of plan time: at a slowed clock that is less) can be spliced at without
    touching the segment the executor will be in when the result arrives. None when the plan
    ends before that."""
    if plan_time_s < 0 or solve_time_s < 0:
        raise ValueError("plan time and solve time must be >= 0")
    executing = math.floor((plan_time_s + solve_time_s) / running.dt + 1e-9)
    knot = executing + SEGMENTS_AHEAD
    return knot if knot <= running.steps else None


def tail_steps(running: Plan, world: Problem, knot: int, options: ReplanOptions) -> int:
    """The tail's horizon: what remains of the running plan, or longer when the new goals need
    it (``min_steps``, ``duration_margin`` x the time the motion needs at the joint limits)."""
    remaining = running.steps - knot
    need, _, _ = minimum_duration(_tail_arms(running, world, knot), world.robot)
    # A moving start also has to stop: add its time to rest at the acceleration limit.
    stop = float(np.max(np.abs(running.qd[knot]) / world.robot.limits.acceleration))
    steps = math.ceil(options.duration_margin * (need + stop) / running.dt - 1e-9)
    return math.ceil(max(remaining, options.min_steps, steps) * max(1.0, options.stretch) - 1e-9)


def _tail_arms(running: Plan, world: Problem, knot: int):
    names = tuple(a.name for a in world.arms)
    if names != tuple(running.arm_names):
        raise ProblemError("arms", f"the update's arms {list(names)} are not the running plan's "
                                   f"{list(running.arm_names)}")
    return tuple(dataclasses.replace(a, start=running.q[knot, i].copy(),
                                     start_velocity=running.qd[knot, i].copy())
                 for i, a in enumerate(world.arms))


def tail_problem(running: Plan, world: Problem, knot: int,
                 options: ReplanOptions | None = None, cell: CellCollision | None = None) -> Problem:
    """The problem the tail solves: ``world`` (goals, obstacles, clearance, tools: the updated
    cell) starting from the running plan's knot ``knot`` (its position and velocity). The start
    is checked like a file's (ProblemError when it touches something in the new world: then no
    splice can help, the arms must stop); ``cell``: the world's collision model, when kept."""
    options = options or ReplanOptions()
    if not 0 <= knot <= running.steps:
        raise ValueError(f"splice knot {knot} outside the running plan's 0..{running.steps}")
    if not math.isclose(running.dt, world.dt, rel_tol=0, abs_tol=1e-12):
        raise ProblemError("dt", f"the update's dt {world.dt} is not the running plan's {running.dt}")
    steps = tail_steps(running, world, knot, options)
    arms = _tail_arms(running, world, knot)
    if any(o.moves and o.type == "sphere" for o in world.obstacles):
        cell = cell or CellCollision(world)
        need = world.clearance + options.planner.weights.safety_margin  # (where the cost lets go)
        steps = _after_the_goals_are_clear(arms, world, cell, steps, need)
    problem = dataclasses.replace(world, name=f"{world.name}@{knot}", horizon=steps * world.dt,
                                  arms=arms, warnings=())
    return check_states(problem, cell)


def _after_the_goals_are_clear(arms, world: Problem, cell: CellCollision, steps: int, need: float) -> int:
    """The first horizon (steps, >= ``steps``) such that the goals stay ``need`` (m) from the
    moving spheres from ``GOAL_LEAD_S`` before it (the final approach) to ``GOAL_DWELL_S``
    after: a sphere passing through where an arm is to stop is waited for (the game keeps the
    arm out of its way meanwhile) rather than no re-solve at all. ``steps`` when they are clear
    already, or when none is within ``GOAL_WAIT_S`` (then the goal check says why)."""
    dt = world.dt
    step = dt / 2  # the goal checked every half step
    lead = int(round(GOAL_LEAD_S / step))
    grid = steps * dt - lead * step + np.arange(0.0, GOAL_LEAD_S + GOAL_WAIT_S + GOAL_DWELL_S + step / 2, step)
    goal = np.array([a.goal for a in arms])
    q = np.repeat(goal[None], len(grid), axis=0)
    clear = np.ones(len(grid), bool)
    for o in cell.moving_spheres:
        centres = o.center[None] + o.velocity[None] * grid[:, None]
        clear &= cell.sphere_distances(q, centres, o.radius) >= need
    span = lead + int(round(GOAL_DWELL_S / step))
    per_step = int(round(dt / step))
    for extra in range(0, int(round(GOAL_WAIT_S / dt)) + 1):
        first = per_step * extra  # grid index of (the horizon steps + extra) - the lead
        if first + span < len(grid) and clear[first:first + span + 1].all():
            return steps + extra
    return steps


def warm_controls(running: Plan, tail: Problem, knot: int) -> np.ndarray:
    """The tail's initial controls (T, N*6): the running plan's remaining controls, cut or
    padded to the tail's horizon, bent to end at the tail's goals at rest."""
    T, N, dt = tail.steps, tail.n_arms, tail.dt
    U = np.zeros((T, N, DOF))
    rest = running.qdd[knot:knot + T]
    U[:len(rest)] = rest
    # Where those controls end, from the running plan's state at the knot (closed form).
    v0, q0 = running.qd[knot], running.q[knot]
    v_end = v0 + dt * U.sum(axis=0)
    weights = dt * dt * (T - np.arange(T) - 0.5)
    q_end = q0 + v0 * T * dt + np.tensordot(weights, U, axes=1)
    goal = np.array([a.goal for a in tail.arms])
    U += state_change_controls(goal - q_end, -v_end, T, dt)
    return U.reshape(T, N * DOF)


def splice(running: Plan, tail: Plan, knot: int) -> Plan:
    """``running`` up to ``knot``, then ``tail`` (which starts at ``running``'s knot ``knot``)."""
    if tail.arm_names != running.arm_names or not math.isclose(tail.dt, running.dt, abs_tol=1e-12):
        raise ValueError("the tail is not a plan of the running plan's arms at its dt")
    gap_q = float(np.max(np.abs(tail.q[0] - running.q[knot])))
    gap_qd = float(np.max(np.abs(tail.qd[0] - running.qd[knot])))
    if gap_q > 1e-9 or gap_qd > 1e-9:
        raise ValueError(f"the tail does not start at knot {knot} of the running plan "
                         f"({gap_q:.2e} rad, {gap_qd:.2e} rad/s apart)")
    validation = dict(tail.validation or {})
    validation["splice"] = {"knot": knot, "running_route": running.route,
                            "running_steps": running.steps, "tail_steps": tail.steps}
    return Plan(problem=tail.problem, dt=running.dt, arm_names=running.arm_names,
                q=np.concatenate([running.q[:knot], tail.q]),
                qd=np.concatenate([running.qd[:knot], tail.qd]),
                qdd=np.concatenate([running.qdd[:knot], tail.qdd]),
                success=tail.success, iterations=tail.iterations,
                planning_time_s=tail.planning_time_s, route=f"splice@{knot}:{tail.route}",
                converged=tail.converged, message=tail.message, costs=list(tail.costs),
                validation=validation, goal=tail.goal)


def standing_plan(running: Plan, q: np.ndarray, steps: int) -> Plan:
    """The arms standing still at ``q`` (N, 6) for ``steps`` steps, as a plan of ``running``'s
    arms, dt and goals: what a re-solve from a standstill splices into (arms held off the knots
    of their plan, at rest: the tail then starts there, and the spliced plan stands still up to
    the segment before its splice knot)."""
    q = np.asarray(q, dtype=float)
    if q.shape != running.q.shape[1:]:
        raise ValueError(f"standing positions {q.shape} are not the running plan's {running.q.shape[1:]}")
    if steps < 1:
        raise ValueError(f"a standing plan needs at least one step, got {steps}")
    return Plan(problem=running.problem, dt=running.dt, arm_names=running.arm_names,
                q=np.repeat(q[None], steps + 1, axis=0), qd=np.zeros((steps + 1,) + q.shape),
                qdd=np.zeros((steps,) + q.shape), success=True, iterations=0, planning_time_s=0.0,
                route="standstill", converged=True, message="standing still", goal=running.goal)


class ReplanSession:
    """What the re-solves of one execution share (where they run: the solve worker): the
    collision models of its worlds (``planner.cell_models``: a goal change, or a moving sphere
    that moved, builds none; the model takes about as long to build as a goal change takes to
    re-solve). ``replan`` (the module function) is one with nothing kept."""

    def __init__(self, keep: int = 4):
        self.models = CellModels(keep)

    def replan(self, running: Plan, world: Problem, knot: int, options: ReplanOptions | None = None,
               *, warm: bool = True) -> Splice:
        """Solve the game again from ``running``'s knot ``knot`` in the updated ``world`` and
        splice it in. ``warm=False`` solves the same tail problem cold (the comparison: the
        solver's default initializations). ProblemError when the splice state touches something
        in the new world."""
        options = options or ReplanOptions()
        start = time.perf_counter()
        cell = self.models.get(world)
        problem = tail_problem(running, world, knot, options, cell)
        solver = ILQGameSolver(problem, options.planner, cell)
        used_warm = warm
        if warm:
            tail = solver.solve(initial=warm_controls(running, problem, knot))
            tail.route = "ilq:warm"
            left = options.planner.time_limit - (time.perf_counter() - start)
            if not tail.success and options.cold_fallback and left > 0:
                iterations = max(1, options.planner.max_iterations - tail.iterations)
                solver.options = dataclasses.replace(options.planner, time_limit=left, max_iterations=iterations)
                cold = solver.solve()
                if cold.success:
                    tail, used_warm = cold, False
        else:
            tail = solver.solve()
        elapsed = time.perf_counter() - start
        tail.planning_time_s = elapsed
        return Splice(plan=splice(running, tail, knot), tail=tail, knot=knot, warm=used_warm,
                      solve_time_s=elapsed)


def replan(running: Plan, world: Problem, knot: int, options: ReplanOptions | None = None,
           *, warm: bool = True) -> Splice:
    """``ReplanSession.replan`` with nothing kept from earlier re-solves (every model built)."""
    return ReplanSession().replan(running, world, knot, options, warm=warm)


def prefix_report(running: Plan, world: Problem, from_knot: int, to_knot: int,
                  models: CellModels | None = None) -> ValidationReport:
    """The running plan between two knots checked in the new ``world`` (collisions over the
    continuous motion and limits; goal and rest do not apply to a piece): what the arms will
    still do before a splice at ``to_knot`` takes over. Not collision-free: stop every arm."""
    if not 0 <= from_knot < to_knot <= running.steps:
        raise ValueError(f"knots {from_knot}..{to_knot} outside the running plan's 0..{running.steps}")
    piece = dataclasses.replace(world, arms=_tail_arms(running, world, from_knot),
                                horizon=(to_knot - from_knot) * world.dt, warnings=())
    validator = CellValidator(piece, models.get(piece) if models is not None else None)
    return validator.validate(running.q[from_knot:to_knot + 1], running.qd[from_knot:to_knot + 1],
                              running.qdd[from_knot:to_knot])


@dataclass
class AheadReport:
    """What the arms will do between two knots of the running plan, against a world whose
    obstacles may move (``ahead_report``)."""

    collision_free: bool
    min_distance: float  # m, to anything, over the checked motion
    issues: list[str] = field(default_factory=list)


def ahead_report(running: Plan, world: Problem, plan_time_s: float, from_knot: int, to_knot: int,
                 margin: float = 0.0, substeps: int = 4, standing_s: float | None = None,
                 models: CellModels | None = None, moving_only: bool = False) -> AheadReport:
    """The running plan between two knots in ``world`` (its obstacles where they are at plan
    time ``plan_time_s``): static obstacles, the floor and the arms by ``prefix_report``, at the
    clearance (they are where the plan was checked against); each moving obstacle (a velocity)
    where it will be at each checked moment (the knots and ``substeps`` points of each step, the
    plan's own constant-acceleration motion, from where the arms are at plan time on), at the
    clearance plus ``margin`` (what a moving obstacle may come closer by before the next look).
    ``moving_only``: the moving obstacles alone (the rest was checked before). A plan clock
    slower than real time only makes the arms arrive later than checked: the obstacle's
    positions are taken at the plan's time. ``standing_s``:
    the arms stand still (a held plan clock, or at the end of the plan) somewhere between
    ``from_knot`` and the next knot for that long from when they get there: both knot states
    against every position of the moving obstacles then. ``models``: kept collision models
    (checks made 10 times a second build none)."""
    moving = [o for o in world.obstacles if o.moves]
    if moving_only:
        out = AheadReport(True, math.inf)
    else:
        static = dataclasses.replace(world, obstacles=tuple(o for o in world.obstacles if not o.moves),
                                     warnings=())
        report = prefix_report(running, static, from_knot, to_knot, models)
        # (a piece of a plan does not end at its goal, at rest: only its collisions are issues here)
        out = AheadReport(report.collision_free, report.min_distance,
                          [i for i in report.issues if i.startswith(COLLISION_ISSUE)])
    if not moving:
        return out

    dt = running.dt
    if standing_s is None:
        # the checked moments: knots and sub-steps on the plan's constant-acceleration motion,
        # from where the arms are at plan time on (moments they have passed are not checked
        # against where the obstacle is now)
        moments = np.append(np.arange(from_knot * substeps, to_knot * substeps) * (dt / substeps), to_knot * dt)
        if from_knot * dt <= plan_time_s < to_knot * dt:
            moments = np.concatenate([[plan_time_s], moments[moments > plan_time_s]])
        k = np.clip(np.floor(moments / dt + 1e-9).astype(int), from_knot, to_knot - 1)
        tau = (moments - k * dt)[:, None, None]
        q = running.q[k] + running.qd[k] * tau + 0.5 * running.qdd[k] * tau ** 2
        times = moments - plan_time_s
    else:  # standing: the same configurations at every moment
        moments = max(0.0, from_knot * dt - plan_time_s) + np.linspace(0.0, standing_s, 4 * substeps + 1)
        here = running.q[[from_knot, min(from_knot + 1, running.steps)]]
        q = np.repeat(here, len(moments), axis=0)
        times = np.tile(moments, 2)
    bare = dataclasses.replace(world, obstacles=())
    cell = models.get(bare) if models is not None else CellCollision(bare)
    need = world.clearance + margin
    for o in moving:
        centres = o.center[None] + o.velocity[None] * np.maximum(times, 0.0)[:, None]
        # exact for spheres; boxes and cylinders by their bounding spheres (a lower bound)
        d = cell.sphere_distances(q, centres, o.radius if o.type == "sphere" else o.bounding_radius())
        dmin = float(d.min())
        out.min_distance = min(out.min_distance, dmin)
        if dmin < need:
            out.collision_free = False
            m = int(np.argmax(d < need))
            out.issues.append(f"moving obstacle {o.id or o.type} {d[m]:.3f} m from the arms at plan time "
                              f"{times[m] + plan_time_s:.2f} s (clearance {need:.3f} m)")
    return out

