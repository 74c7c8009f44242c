"""The planning strategy (planner.strategy) and its sampling paths (planner.motion.sampling): an instance
the pure ILQ game cannot solve is solved through a warm start, the route is recorded in the Plan
and its JSON, every stage's plan is judged like any plan, the sampling fallback is a valid plan,
and sampling is repeatable per problem."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from planner.baselines import judge
from planner.motion.checker import MotionChecker, start_goal
from planner.motion.sampling import SamplingSettings, polyline_length, sample_path
from planner.plan import Plan
from planner.problem import load_problem
from planner.solver import PlannerOptions
from planner.solver import plan as game_plan
from planner.strategy import ROUTES, StrategyOptions, StrategyPlanner, plan

DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module")
def stuck():
    """A ring2_obs benchmark instance (seed 0, index 8) where the pure game fails: it ends in
    contact (straight, then retract)."""
    return load_problem(DATA / "ring2_obs_game_stuck.toml")


@pytest.fixture(scope="module")
def stuck_plan(stuck):
    return plan(stuck)


def test_pure_game_fails_where_the_strategy_succeeds(stuck, stuck_plan, tmp_path):
    pure = judge(stuck, game_plan(stuck, PlannerOptions()), time_limit=120.0)
    assert not pure.success and not pure.validation["collision_free"]
    judged = judge(stuck, stuck_plan, time_limit=120.0)
    assert judged.success, judged.validation["issues"]
    assert stuck_plan.route == "ilq:rrt-warm"
    stages = stuck_plan.validation["strategy"]["stages"]
    assert [s["route"] for s in stages] == ["ilq:straight", "ilq:retract", "ilq:rrt-warm"]
    assert [s["valid"] for s in stages] == [False, False, True]
    assert stuck_plan.iterations == sum(s["iterations"] for s in stages)
    # The route survives the plan's JSON.
    stuck_plan.save(tmp_path / "plan.json")
    loaded = Plan.load(tmp_path / "plan.json")
    assert loaded.route == "ilq:rrt-warm"
    assert loaded.validation["strategy"]["route"] == "ilq:rrt-warm"


def test_refined_plan_is_shorter_than_the_sampling_path(stuck, stuck_plan):
    (warm,) = [s for s in stuck_plan.validation["strategy"]["stages"] if s["route"] == "ilq:rrt-warm"]
    start, goal = start_goal(stuck)
    sl = float(np.sum(np.linalg.norm(goal - start, axis=-1)))
    assert stuck_plan.path_length() / sl < 1.15  # (a detour round an obstacle: 1.10 here)
    # the sampling path's stacked-space length vs the plan's (same metric)
    stacked = polyline_length(stuck_plan.q)
    assert stacked < warm["path"]["length"]


def test_easy_instance_ends_in_the_first_stage_like_the_pure_game():
    problem = load_problem(Path(__file__).resolve().parents[1] / "configs/problems/dual_ur5e_cross.toml")
    # the pure game's line search and no shortening: the pure game's iterates exactly
    result = plan(problem, StrategyOptions(shorten=False, adaptive_step=False))
    pure = game_plan(problem)
    assert result.success and result.route == pure.route == "ilq:straight"
    np.testing.assert_array_equal(result.q, pure.q)  # the same iterates, the same plan
    assert [s["route"] for s in result.validation["strategy"]["stages"]] == ["ilq:straight"]
    # by default that plan is then shortened (planner.shorten): the same start, a shorter path
    short = plan(problem)
    assert short.success and min(short.validation["shortened"]["beta"]) < 1.0
    np.testing.assert_array_equal(short.q[0], pure.q[0])
    assert short.path_length() < pure.path_length()


def test_sampling_fallback_is_a_valid_plan(stuck):
    """Without refinement iterations the strategy returns the sampling path itself."""
    options = StrategyOptions(game_iterations=1, warm_iterations=0)
    result = plan(stuck, options)
    assert result.route in ("rrt-smoothed", "rrt-polyline")
    assert result.route in ROUTES
    judged = judge(stuck, result, time_limit=120.0)
    assert judged.success, judged.validation["issues"]
    lim = stuck.robot.limits
    assert np.all(np.abs(result.qd) <= lim.velocity) and np.all(np.abs(result.qdd) <= lim.acceleration)


def test_sampling_is_repeatable_per_problem_and_clear(stuck):
    checker = MotionChecker(stuck)
    a = sample_path(stuck, checker)
    other = sample_path(stuck, checker, salt=1)  # draws from the generator in between
    b = sample_path(stuck, MotionChecker(stuck))
    assert a is not None and other is not None and b is not None
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert a.seed != other.seed
    start, goal = start_goal(stuck)
    np.testing.assert_array_equal(a.waypoints[0], start)
    np.testing.assert_array_equal(a.waypoints[-1], goal)
    assert checker.path_clear(a.waypoints)
    assert a.length <= a.raw_length + 1e-9  # shortcutting never lengthens the path


def test_no_sampling_path_leaves_the_best_game_plan_unsolved():
    """When nothing validates, the plan says so: unsuccessful, with every stage recorded. On a
    problem with no valid motion at all (tests/data/penned.toml), so that no sampling try can
    succeed however fast the tries are."""
    stuck = load_problem(DATA / "penned.toml")
    options = StrategyOptions(game_iterations=1, time_limit=4.0,
                              sampling=replace(SamplingSettings(), time_limit=1e-3))
    planner = StrategyPlanner(stuck, options)
    result = planner.plan()
    assert not result.success
    assert result.route in ("ilq:straight", "ilq:retract")
    stages = result.validation["strategy"]["stages"]
    routes = [s["route"] for s in stages]
    assert routes[:2] == ["ilq:straight", "ilq:retract"] and routes[2] == "rrt"
    # sampling is retried with new seeds until the time limit, alternating the sampling region
    tries = [s["message"] for s in stages if s["route"] == "rrt"]
    assert len(tries) >= 4
    assert "around start and goal" in tries[0] and "whole joint range" in tries[1]
    assert "around start and goal" in tries[2]
    margin = stuck.clearance + options.sampling.margin  # the sampler's margin: beyond the clearance
    assert all(f"edge margin {margin * 100:.2f} cm" in t for t in tries)
    assert 4.0 <= result.planning_time_s < 10.0  # it stops at the limit (one last try may overrun)
