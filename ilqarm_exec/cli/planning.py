"""What the commands that plan share (``plan``, ``run``, ``bench``, ``scenarios``): the names
the arguments accept, the planner's arguments and the planner they select, loading a problem."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import non_negative_float, positive_float, positive_int

# The names the arguments accept, kept here so that building the parser (``ilqarm --help``, and
# the subcommands that do not plan) does not import the planner (pinocchio, coal). They mirror
# planner.scenarios.SCENARIOS and planner.bench.VARIANTS (a test checks they agree).
SCENARIO_NAMES = ("ring2", "ring3", "ring4", "ring2_obs", "cell", "cell_obs")
# planner.scenarios.SCALING_SCENARIOS: accepted by name, not in 'all' (the paper's six)
LARGER_SCENARIO_NAMES = ("ring6", "ring8")
VARIANT_NAMES = ("full", "no_self_collision", "pseudo_huber", "running_goal")
# planner.baselines.PLANNERS
PLANNER_NAMES = ("strategy", "ilq", "rrtconnect", "rrtstar", "chomp", "br-chomp")
# What ``plan`` / ``run`` plan with: the strategy (default; planner.strategy) or the pure ILQ game.
PLAN_ROUTES = ("strategy", "ilq")


def planner_options(args):
    from planner.solver import PlannerOptions

    overrides = {}
    if getattr(args, "max_iterations", None) is not None:
        overrides["max_iterations"] = args.max_iterations
    if getattr(args, "time_limit", None) is not None:
        overrides["time_limit"] = args.time_limit
    return PlannerOptions.variant(args.variant, **overrides), overrides


def planner_for(args):
    """(plan function ``fn(problem, options, on_iteration)``, options) for ``plan`` / ``run``:
    the strategy (``--planner strategy``, default) around the game configured by ``--variant``
    (``--max-iterations``: the first stage's budget; ``--time-limit``: all stages), or the pure
    ILQ game (``--planner ilq``)."""
    from dataclasses import replace

    game, overrides = planner_options(args)
    if getattr(args, "planner", "strategy") == "ilq":
        from planner.solver import plan

        return plan, game
    from planner.strategy import StrategyOptions, plan

    options = StrategyOptions(game=game)  # the stages set the game's budgets
    if "max_iterations" in overrides:
        options = replace(options, game_iterations=overrides["max_iterations"])
    if "time_limit" in overrides:
        options = replace(options, time_limit=overrides["time_limit"])
    if getattr(args, "no_shorten", False):
        options = replace(options, shorten=False)
    return plan, options


def add_shorten_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-shorten", action="store_true",
                   help="keep the game's plan as it converged (default: the strategy shrinks its "
                        "detours toward the straight line as far as the validator allows)")


def add_clearance_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clearance", type=non_negative_float, default=None, metavar="M",
                   help="how close (m) capsules may come: the cost, the validator and the "
                        "start/goal check (default: the problem file's, else 0.01)")


def add_planner_arguments(p: argparse.ArgumentParser, variant: bool) -> None:
    add_clearance_argument(p)
    p.add_argument("--max-iterations", type=positive_int, default=None,
                   help="iteration limit (default: the planner's, 200)")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="SECONDS",
                   help="planning time limit per problem (default: the planner's, 120 s)")
    if variant:
        p.add_argument("--variant", choices=VARIANT_NAMES, default="full",
                       help="planner configuration (the paper's ablations; default: full)")
        p.add_argument("--planner", choices=PLAN_ROUTES, default="strategy",
                       help="strategy (default): the ILQ game, then a game warm-started from an "
                            "RRT-Connect path, then that path; ilq: the ILQ game alone")
        add_shorten_argument(p)


def load_problem_for_cli(path: Path, clearance: float | None):
    """``load_problem`` with the command line's clearance; prints the start/goal warnings.
    ProblemError propagates."""
    from planner.problem import load_problem

    problem = load_problem(path, clearance=clearance)
    for warning in problem.warnings:
        print(f"warning: {path}: {warning}", file=sys.stderr, flush=True)
    return problem
