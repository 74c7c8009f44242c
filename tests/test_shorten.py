"""Shortening a valid plan toward the straight line (planner.shorten) and the strategy's use of it."""

from __future__ import annotations

import numpy as np
import pytest

from ilqarm_exec.execution.check import check_plan
from planner.collision import CellCollision
from planner.scenarios import GeneratorSettings, generate
from planner.shorten import shorten, shrunk
from planner.strategy import StrategyOptions, plan
from planner.validate import CellValidator


def _goal(problem) -> np.ndarray:
    return np.array([a.goal for a in problem.arms])


@pytest.fixture(scope="module")
def detour():
    """A full-range ring2 instance (seed 0): the straight line collides, the game's plan
    detours; planned with and without shortening."""
    problem = generate("ring2", 1, seed=0, settings=GeneratorSettings(joint_range="full"))[0]
    wide = plan(problem, StrategyOptions(shorten=False))
    short = plan(problem)
    assert wide.success and short.success
    return problem, wide, short


def test_the_map_keeps_the_chord_and_scales_the_rest(detour):
    problem, wide, _ = detour
    start, goal = wide.q[0], _goal(problem)
    same = shrunk((wide.q, wide.qd, wide.qdd), goal, 1.0)
    for a, b in zip(same, (wide.q, wide.qd, wide.qdd)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    q0, qd0, qdd0 = shrunk((wide.q, wide.qd, wide.qdd), goal, 0.0)
    chord = goal - start
    u = chord / np.linalg.norm(chord, axis=-1, keepdims=True)
    # beta = 0: every knot on its arm's chord, at the plan's own progress along it
    along = np.einsum("tnj,nj->tn", wide.q - start, u)
    np.testing.assert_allclose(q0, start + along[..., None] * u, atol=1e-12)
    assert np.all(np.abs(qd0 - np.einsum("tn,nj->tnj", np.einsum("tnj,nj->tn", wide.qd, u), u)) < 1e-12)


def test_shortened_plan_is_valid_shorter_and_one_motion(detour):
    problem, wide, short = detour
    record = short.validation["shortened"]
    assert len(record["beta"]) == problem.n_arms
    assert all(0.0 <= b <= 1.0 for b in record["beta"]) and min(record["beta"]) < 1.0
    assert record["path_length_before"] == pytest.approx(wide.path_length(), abs=1e-3)
    assert short.path_length() == pytest.approx(record["path_length_after"], abs=1e-3)
    assert short.path_length() < wide.path_length() - 0.1  # rad: the detour really shrank
    assert float(np.sum(np.linalg.norm(_goal(problem) - wide.q[0], axis=-1))) <= short.path_length()
    # validated again on its own (a fresh validator), and the executor's Ruckig check passes
    report = CellValidator(problem, CellCollision(problem)).validate(short.q, short.qd, short.qdd)
    assert report.valid, report.issues
    assert short.validation["valid"] and short.validation["min_distance"] >= problem.clearance
    assert not check_plan(short).violations
    # the same start state, the goal no farther, and knots that are one double-integrator motion
    np.testing.assert_array_equal(short.q[0], wide.q[0])
    np.testing.assert_array_equal(short.qd[0], 0.0)
    goal = _goal(problem)
    assert np.max(np.abs(short.q[-1] - goal)) <= np.max(np.abs(wide.q[-1] - goal)) + 1e-12
    dt = short.dt
    np.testing.assert_allclose(short.q[1:], short.q[:-1] + short.qd[:-1] * dt + 0.5 * short.qdd * dt * dt,
                               atol=1e-9)
    np.testing.assert_allclose(short.qd[1:], short.qd[:-1] + short.qdd * dt, atol=1e-9)
    # the plan's costs are the shortened motion's (it pays less control effort than the wide one)
    assert len(short.costs) == problem.n_arms and short.costs != wide.costs


def test_a_straight_plan_and_a_moving_start_are_left_alone(detour):
    problem, wide, _ = detour
    validator = CellValidator(problem, CellCollision(problem))
    goal = _goal(problem)
    on_chord = shrunk((wide.q, wide.qd, wide.qdd), goal, 0.0)
    assert shorten(on_chord, goal, validator) is None  # nothing to gain
    moving = wide.qd.copy()
    moving[0, 0, 0] = 0.1
    with pytest.raises(ValueError, match="at rest"):
        shorten((wide.q, moving, wide.qdd), goal, validator)


def test_no_valid_shrink_keeps_the_plan(detour):
    """When no shrink keeps the clearance (here 1 m: nothing does) ``shorten`` says so (None)
    and changes nothing."""
    problem, wide, _ = detour
    tight = CellValidator(problem, CellCollision(problem), clearance=1.0)
    before = wide.q.copy()
    assert shorten((wide.q, wide.qd, wide.qdd), _goal(problem), tight) is None
    np.testing.assert_array_equal(wide.q, before)


def test_the_solver_validates_its_own_trajectory_when_the_refinement_fails(detour):
    """``ILQGameSolver.refine`` is tried first; once it fails, the trajectory validates itself
    and the refinement is only tried on valid ones: the plan is the game's own here."""
    from planner.solver import ILQGameSolver
    from planner.solver import plan as game_plan

    problem = detour[0]
    calls = []

    def refuse(q, qd, qdd):
        calls.append(q.copy())
        return None

    solver = ILQGameSolver(problem)
    solver.refine = refuse
    refused = solver.solve()
    pure = game_plan(problem)
    assert refused.success and "shortened" not in refused.validation
    np.testing.assert_array_equal(refused.q, pure.q)
    assert 1 <= len(calls) <= 2  # first at the first convergence, then once the plan is valid

    slight = shrunk((pure.q, pure.qd, pure.qdd), _goal(problem), 0.9)
    assert ILQGameSolver(problem).validator.validate(*slight).valid  # (on this instance)

    def a_little(q, qd, qdd):
        motion = shrunk((q, qd, qdd), _goal(problem), 0.9)
        report = solver.validator.validate(*motion)
        return (motion, report, {"shortened": {"beta": [0.9] * problem.n_arms}}) if report.valid else None

    solver = ILQGameSolver(problem)
    solver.refine = a_little
    shrunk_plan = solver.solve()
    assert shrunk_plan.success and shrunk_plan.validation["shortened"]["beta"] == [0.9] * problem.n_arms
    np.testing.assert_allclose(shrunk_plan.q, slight[0], atol=1e-12)  # the refinement, not the game's plan
    assert shrunk_plan.path_length() < pure.path_length()
