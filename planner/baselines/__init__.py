"""Baseline planners run side by side with ILQ-Arm on the same instances (paper Table I).

Every planner is ``fn(problem, time_limit=..., **settings) -> Plan``:

* ``strategy``   -- the project's default planner (``planner.strategy.plan``): the ILQ game first,
  then a game warm-started from an RRT-Connect path, then that path itself (issue 7);
* ``ilq``        -- the pure ILQ game (``planner.solver.plan``, the ``full`` variant);
* ``rrtconnect`` -- centralized RRT-Connect (OMPL) over the stacked joint space of all arms;
* ``rrtstar``    -- centralized RRT* (OMPL), anytime: runs ``rrtstar_time`` seconds (paper: 15);
* ``chomp``      -- centralized CHOMP over the composite state;
* ``br-chomp``   -- best-response CHOMP (each arm in turn against the others' trajectories).

Their plans have the same form as ILQ's (knots at the problem's dt, constant accelerations in
between, at rest at both ends) and go through the same ``CellValidator``; ``judge`` re-checks
any plan from scratch (validator, knot dynamics, start state, time limit), which is what the
benchmark counts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..motion.checker import make_validator, start_goal
from ..motion.timing import consistency_error
from ..plan import Plan
from ..problem import Problem

PlannerFn = Callable[..., Plan]


def _ilq(problem: Problem, time_limit: float = 120.0, max_iterations: int | None = None,
         **_ignored) -> Plan:
    from ..solver import PlannerOptions, plan

    overrides = {"time_limit": time_limit}
    if max_iterations is not None:
        overrides["max_iterations"] = max_iterations
    return plan(problem, PlannerOptions.variant("full", **overrides))


def _strategy(problem: Problem, time_limit: float = 120.0, max_iterations: int | None = None,
              shorten: bool = True, **_ignored) -> Plan:
    from ..strategy import StrategyOptions, plan

    options = StrategyOptions(time_limit=time_limit, shorten=shorten)
    if max_iterations is not None:
        options = replace(options, game_iterations=max_iterations)
    return plan(problem, options)


def _rrtconnect(problem: Problem, time_limit: float = 120.0, **settings) -> Plan:
    from .ompl_rrt import rrt_connect

    for strategy_only in ("rrtstar_time", "max_iterations", "shorten"):
        settings.pop(strategy_only, None)
    return rrt_connect(problem, time_limit=time_limit, **settings)


def _rrtstar(problem: Problem, time_limit: float = 120.0, rrtstar_time: float = 5.0,
             **settings) -> Plan:
    from .ompl_rrt import rrt_star

    settings.pop("max_iterations", None)
    settings.pop("shorten", None)
    return rrt_star(problem, time_limit=time_limit, rrtstar_time=rrtstar_time, **settings)


def _chomp(problem: Problem, time_limit: float = 120.0, **_ignored) -> Plan:
    from .chomp import centralized_chomp

    return centralized_chomp(problem, time_limit=time_limit)


def _br_chomp(problem: Problem, time_limit: float = 120.0, **_ignored) -> Plan:
    from .chomp import best_response_chomp

    return best_response_chomp(problem, time_limit=time_limit)


@dataclass(frozen=True)
class PlannerInfo:
    name: str
    label: str  # as in the paper's Table I
    fn: PlannerFn


PLANNERS: dict[str, PlannerInfo] = {p.name: p for p in (
    PlannerInfo("strategy", "ILQ-Arm strategy (game, RRT warm start, RRT path)", _strategy),
    PlannerInfo("ilq", "ILQ-Arm", _ilq),
    PlannerInfo("rrtconnect", "Centralized RRT-Connect", _rrtconnect),
    PlannerInfo("rrtstar", "Centralized RRT*", _rrtstar),
    PlannerInfo("chomp", "Centralized CHOMP", _chomp),
    PlannerInfo("br-chomp", "Best Response CHOMP", _br_chomp),
)}


def planner_names() -> tuple[str, ...]:
    return tuple(PLANNERS)


def get_planner(name: str) -> PlannerFn:
    """The planner called ``name``: ``fn(problem, time_limit=..., **settings) -> Plan``."""
    try:
        return PLANNERS[name].fn
    except KeyError:
        raise ValueError(f"unknown planner {name!r} (known: {', '.join(PLANNERS)})") from None


def label(name: str) -> str:
    return PLANNERS[name].label if name in PLANNERS else name


def judge(problem: Problem, plan: Plan, time_limit: float | None = None,
          consistency_tolerance: float = 1e-6) -> Plan:
    """Re-validate a plan from scratch, the same way for every planner; returns the plan with
    ``success`` and ``validation`` replaced by the verdict.

    Checks: the knots follow the constant-acceleration dynamics (so the validator's
    interpolation is the motion), the plan starts at the problem's start at rest, the shared
    ``CellValidator`` (collisions at >= 10 sub-steps per knot with motion bounds, limits, goal,
    rest), and the planning time against ``time_limit``.
    """
    start, _ = start_goal(problem)
    issues = []
    report = make_validator(problem).validate(plan.q, plan.qd, plan.qdd)
    issues += report.issues
    err = consistency_error(plan.q, plan.qd, plan.qdd, plan.dt)
    consistent = bool(abs(plan.dt - problem.dt) < 1e-12 and err <= consistency_tolerance)
    if not consistent:
        issues.append(f"knots do not follow constant accelerations (error {err:.2e}, dt {plan.dt})")
    start_ok = bool(np.max(np.abs(plan.q[0] - start)) <= 1e-6 and np.max(np.abs(plan.qd[0])) <= 1e-9)
    if not start_ok:
        issues.append("plan does not start at the problem's start, at rest")
    in_time = time_limit is None or plan.planning_time_s <= time_limit
    if not in_time:
        issues.append(f"planning time {plan.planning_time_s:.2f} s over the limit {time_limit:g} s")
    previous = plan.validation or {}
    validation = report.to_dict()
    validation["issues"] = issues
    validation["consistent"] = consistent
    validation["starts_at_start"] = start_ok
    validation["planner_verdict"] = bool(plan.success)
    for key in ("planner", "strategy"):  # what the planner recorded about how it got there
        if key in previous:
            validation[key] = previous[key]
    plan.validation = validation
    plan.success = bool(report.valid and consistent and start_ok and in_time)
    return plan


__all__ = ["PLANNERS", "PlannerInfo", "get_planner", "judge", "label", "planner_names"]
