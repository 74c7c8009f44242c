"""The last step of loading a problem: its start and goal states against the cell, its
horizon against the joint limits.

A state that touches or penetrates anything is refused with the closest pair named; one that is
only closer than the problem's clearance is kept,
with a warning in ``Problem.warnings`` (the validator lets the plan be that close near it).
A horizon shorter than the motion's minimum duration at the limits is kept with a warning: the
pure game cannot meet it, the strategy's plan will be longer (its sampling stage times the path
at its own duration). Kept apart from ``problem`` so that reading a file does not need the
collision model. "Touches" and "closer" are the capsules' verdict where they can prove the
contrary, else the fine model's (``planner.fine``: the meshes' convex pieces): a state the
capsules put in contact only because a round capsule end bulges past a flat joint cap is
accepted.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from .collision import CellCollision
from .fields import ProblemError
from .fine import refined

GOAL_DWELL_S = 1.0  # s: a moving sphere must not reach an arm's goal this long after the horizon

if TYPE_CHECKING:  # planner.problem calls this module while loading
    from collections.abc import Sequence

    from .problem import ArmSpec, Problem
    from .robot import ArmModel


def check_states(problem: Problem, cell: CellCollision | None = None) -> Problem:
    """``problem`` with the start/goal and horizon warnings attached; ProblemError if the start
    or the goal touches. ``cell``: the problem's collision model when the caller has it."""
    warnings = tuple(check_problem_states(problem, cell)) + tuple(horizon_warnings(problem))
    return problem if warnings == problem.warnings else dataclasses.replace(problem, warnings=warnings)


def check_problem_states(problem: Problem, cell: CellCollision | None = None) -> list[str]:
    """Reject a problem whose start or goal touches or penetrates anything (ProblemError,
    naming the closest pair); return a warning for each one that is closer than the problem's
    clearance without touching (the plan may then be that close near it). With moving spheres:
    the start at t = 0, the goal from the horizon for ``GOAL_DWELL_S`` (the arms stay there)."""
    cell = cell or CellCollision(problem)
    warnings = []
    goal_times = [problem.horizon]
    if len(cell.moving_spheres):
        goal_times = problem.horizon + np.linspace(0.0, GOAL_DWELL_S, 11)
    for key, times in (("start", [0.0]), ("goal", goal_times)):
        q = np.array([[getattr(a, key) for a in problem.arms]] * len(times))
        dist = cell.evaluate(q, gradients=False, times=np.asarray(times, float))
        # what the capsules put inside the clearance, measured again on the meshes' pieces
        dist = refined(cell.fine, dist, q, problem.clearance, times=np.asarray(times, float))
        per_time = [min((g.d[i].min() for g in (dist.self_, dist.inter, dist.env) if g.d[i].size),
                        default=np.inf) for i in range(len(times))]
        worst = int(np.argmin(per_time))
        d = dist.minimum()
        if d <= 0.0:
            involved = cell.worst_arm(dist, worst) or list(range(problem.n_arms))
            where = ", ".join(f"arms[{a}].{key}" for a in involved)
            later = f" (at t = {times[worst]:.2f} s: a moving sphere)" if times[worst] > problem.horizon else ""
            raise ProblemError(where, f"in collision: {cell.describe_worst(dist, worst)}{later}")
        if d < problem.clearance:
            warnings.append(f"the {key} is inside the {problem.clearance:g} m clearance: "
                            f"{cell.describe_worst(dist, worst)}; the plan may be that close near it")
    return warnings


def minimum_duration(arms: Sequence[ArmSpec], robot: ArmModel) -> tuple[float, int, int]:
    """The shortest time (s) any plan needs to move every arm from start to goal within the
    joint limits, and the (arm, joint) that needs it."""
    need = np.array([robot.limits.min_durations(a.goal - a.start) for a in arms])
    arm, joint = np.unravel_index(int(np.argmax(need)), need.shape)
    return float(need[arm, joint]), int(arm), int(joint)


def horizon_warnings(problem: Problem) -> list[str]:
    """A warning when no plan can reach every goal within the horizon at the joint limits."""
    need, arm, joint = minimum_duration(problem.arms, problem.robot)
    if problem.horizon >= need:
        return []
    a = problem.arms[arm]
    return [f"the horizon ({problem.horizon:g} s) is shorter than {a.name} "
            f"{problem.robot.joint_names[joint]} needs to move {abs(a.goal[joint] - a.start[joint]):.2f} rad "
            f"within its limits ({need:.2f} s): the plan will be longer (or, with --planner ilq, fail)"]


def with_starts(problem: Problem, starts) -> Problem:
    """``problem`` starting from ``starts`` (arms x 6 rad, e.g. the arms' measured states after a
    stop), checked again like a file's start: within the joint limits, not touching anything
    (ProblemError naming ``arms[i].start``), warnings recomputed."""
    starts = np.asarray(starts, dtype=float)
    dof = len(problem.robot.joint_names)
    if starts.shape != (problem.n_arms, dof) or not np.all(np.isfinite(starts)):
        raise ProblemError("arms", f"the start states must be finite, {problem.n_arms} x {dof}, "
                                   f"got shape {starts.shape}")
    limits = problem.robot.limits
    for i, q in enumerate(starts):
        bad = np.flatnonzero((q < limits.position_lower) | (q > limits.position_upper))
        if bad.size:
            j = int(bad[0])
            raise ProblemError(f"arms[{i}].start[{j}]",
                               f"{problem.robot.joint_names[j]} = {q[j]:.4f} rad is outside the limits "
                               f"[{limits.position_lower[j]:.4f}, {limits.position_upper[j]:.4f}]")
    arms = tuple(dataclasses.replace(a, start=starts[i].copy()) for i, a in enumerate(problem.arms))
    return check_states(dataclasses.replace(problem, arms=arms, warnings=()))
