"""Shortening a valid plan toward the straight line (planner.shorten) and the strategy's use of it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ilqarm_exec.execution.check import check_plan
from planner.collision import CellCollision
from planner.problem import load_problem, parse_obstacle
from planner.scenarios import generate
from planner.shorten import shorten, shrunk
from planner.strategy import StrategyOptions, plan
from planner.validate import CellValidator

DATA = Path(__file__).resolve().parent / "data"


def _goal(problem) -> np.ndarray:
    return np.array([a.goal for a in problem.arms])


@pytest.fixture(scope="module")
def detour():
    """A full-range ring2 instance (ring2-0000 of seed 0 as the capsule-sampling generator
    drew it, kept as a file: the tests below rely on how the game goes on it): the straight
    line collides, the game's plan detours; planned with and without shortening."""
    problem = load_problem(DATA / "ring2_full_detour.toml")
    wide = plan(problem, StrategyOptions(shorten=False, adaptive_step=False))
    short = plan(problem, StrategyOptions(shorten_step=None, adaptive_step=False))  # at convergence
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

    def refuse(q, qd, qdd, early=False):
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

    def a_little(q, qd, qdd, early=False):
        motion = shrunk((q, qd, qdd), _goal(problem), 0.9)
        report = solver.validator.validate(*motion)
        return (motion, report, {"shortened": {"beta": [0.9] * problem.n_arms}}) if report.valid else None

    solver = ILQGameSolver(problem)
    solver.refine = a_little
    shrunk_plan = solver.solve()
    assert shrunk_plan.success and shrunk_plan.validation["shortened"]["beta"] == [0.9] * problem.n_arms
    np.testing.assert_allclose(shrunk_plan.q, slight[0], atol=1e-12)  # the refinement, not the game's plan
    assert shrunk_plan.path_length() < pure.path_length()


def test_the_strategy_shortens_before_the_game_converges(detour):
    """By default a knot-feasible iterate whose step is below ``shorten_step`` is shortened and
    validated before the game converges: fewer iterations, a valid plan that says so, still
    shorter than the game's converged plan."""
    problem, wide, _ = detour
    early = plan(problem, StrategyOptions(adaptive_step=False))
    assert early.success and early.validation["valid"]
    assert not early.converged and "refined before convergence" in early.message
    assert early.iterations < wide.iterations
    assert min(early.validation["shortened"]["beta"]) < 1.0
    assert early.path_length() < wide.path_length() - 0.1
    report = CellValidator(problem, CellCollision(problem)).validate(early.q, early.qd, early.qdd)
    assert report.valid, report.issues
    assert not check_plan(early).violations


def test_an_iterate_with_nothing_to_shorten_is_taken_as_it_is_when_valid(detour):
    """The strategy's refinement of a trajectory already on its straight lines: the trajectory
    itself with its validation when valid, None (nothing valid) when not."""
    from planner.strategy import StrategyPlanner

    problem, wide, _ = detour
    planner = StrategyPlanner(problem)
    solver = planner._solver(problem.steps)
    goal = _goal(problem)
    on_chord = shrunk((wide.q, wide.qd, wide.qdd), goal, 0.0)  # the straight lines collide here
    assert solver.refine(*on_chord) is None
    done = solver.refine(wide.q, wide.qd, wide.qdd)  # the wide plan: shortened
    assert done is not None and done[1].valid and "shortened" in done[2]
    far = CellValidator(problem, CellCollision(problem), clearance=0.0)
    tail = (wide.q[-3:], np.zeros_like(wide.qd[-3:]), np.zeros_like(wide.qdd[-2:]))
    tail = (np.repeat(wide.q[-1:], 3, axis=0), tail[1], tail[2])  # at rest at the goal: no path at all
    solver.validator = far
    motion, report, notes = solver.refine(*tail)
    assert report.valid and notes == {} and motion[0] is tail[0]


def test_the_solver_hands_one_iterate_to_the_refinement_before_it_converges(detour):
    """With ``PlannerOptions.refine_step`` the first knot-feasible iterate whose step is below it
    goes to the refinement (``early`` True): declined, the game goes on to its own converged
    plan; accepted, the solve ends there with a valid plan that says it did not converge."""
    from planner.solver import ILQGameSolver, PlannerOptions
    from planner.solver import plan as game_plan

    problem = detour[0]
    pure = game_plan(problem)
    seen = []

    def decline_early(q, qd, qdd, early=False):
        seen.append(early)
        return None

    solver = ILQGameSolver(problem, PlannerOptions(refine_step=10.0))
    solver.refine = decline_early
    declined = solver.solve()
    assert declined.success and declined.converged
    np.testing.assert_array_equal(declined.q, pure.q)  # the game's own iterates and plan
    assert seen[0] is True and seen.count(True) == 1  # one early try per initialization

    def take_early(q, qd, qdd, early=False):
        report = solver.validator.validate(q, qd, qdd)
        return ((q, qd, qdd), report, {"early": early}) if early and report.valid else None

    solver = ILQGameSolver(problem, PlannerOptions(refine_step=10.0))
    solver.refine = take_early
    taken = solver.solve()
    assert taken.success and not taken.converged and "refined before convergence" in taken.message
    assert taken.validation["early"] is True and taken.iterations < pure.iterations
    assert CellValidator(problem, CellCollision(problem)).validate(taken.q, taken.qd, taken.qdd).valid


def test_the_adaptive_line_search_judges_convergence_on_the_full_step(detour):
    """``adaptive_step``: each line search starts at twice the step the last one kept (at most
    1), so a kept step never more than doubles; convergence is still judged on the full LQ step
    (here the first iterations keep the same steps either way, so both runs see the same full
    steps, although the adaptive one's third line search starts at a quarter)."""
    from planner.solver import PlannerOptions
    from planner.solver import plan as game_plan

    problem = detour[0]
    records = {False: [], True: []}
    for adaptive in (False, True):
        result = game_plan(problem, PlannerOptions(adaptive_step=adaptive), on_iteration=records[adaptive].append)
        assert result.success and result.converged
    kept = {a: [r.step_size for r in rs] for a, rs in records.items()}
    assert all(b <= 2 * a for a, b in zip(kept[True], kept[True][1:]))
    assert any(b > 2 * a for a, b in zip(kept[False], kept[False][1:]))  # (the reference jumps back to 1)
    assert kept[True][:2] == kept[False][:2] and kept[True][1] < 0.5
    for a, b in zip(records[True][:3], records[False][:3]):
        assert a.convergence == pytest.approx(b.convergence, rel=1e-9)


def test_shrinks_longer_than_wanted_are_not_validated_and_fallbacks_are_optional(detour):
    """``longest``: a shrink whose path is longer is not validated (None if every candidate is);
    ``fallbacks`` False: only the shortest shrink the knots allow is validated."""
    problem, wide, _ = detour
    goal = _goal(problem)
    motion = (wide.q, wide.qd, wide.qdd)

    def counting(refuse=False):
        """A validator that counts its validations (and with ``refuse`` says no to every one)."""
        validator = CellValidator(problem, CellCollision(problem))
        calls = []
        original = validator.validate

        def validate(*a):
            calls.append(1)
            report = original(*a)
            return replace(report, valid=False) if refuse else report
        validator.validate = validate
        return validator, calls

    straight = float(np.sum(np.linalg.norm(goal - wide.q[0], axis=-1)))
    validator, calls = counting()
    assert shorten(motion, goal, validator, longest=0.999 * straight) is None and not calls
    validator, calls = counting()
    free = shorten(motion, goal, validator)
    validator, calls = counting()
    bounded = shorten(motion, goal, validator, longest=10 * straight)
    assert free is not None and bounded is not None
    np.testing.assert_array_equal(free[0][0], bounded[0][0])
    # no shrink validates: with fallbacks the common factor and halfway back are tried too
    validator, calls = counting(refuse=True)
    assert shorten(motion, goal, validator) is None and len(calls) >= 2
    validator, calls = counting(refuse=True)
    assert shorten(motion, goal, validator, fallbacks=False) is None and len(calls) == 1


def test_an_early_iterate_no_shrink_improves_is_taken_as_it_is_when_short_enough(detour, monkeypatch):
    """Early, when no shrink passes the knots (``shorten`` finds none) the iterate itself ends
    the game if it is within ``shorten_step_excess`` of the straight lines and validates; a
    longer one is declined (the game iterates on)."""
    import planner.strategy as strategy_module
    from planner.plan import path_length
    from planner.strategy import StrategyPlanner

    problem, wide, short = detour
    goal = _goal(problem)
    straight = float(np.sum(np.linalg.norm(goal - short.q[0], axis=-1)))
    assert path_length(short.q) <= 1.05 * straight < path_length(wide.q)
    solver = StrategyPlanner(problem)._solver(problem.steps)
    monkeypatch.setattr(strategy_module, "shorten", lambda *args, **kwargs: None)
    motion, report, notes = solver.refine(short.q, short.qd, short.qdd, True)
    assert report.valid and notes == {} and motion[0] is short.q
    assert solver.refine(wide.q, wide.qd, wide.qdd, True) is None
    assert solver.refine(short.q, short.qd, short.qdd, False) is None  # at convergence: shortened or nothing


def _profile(T: int, dt: float, shape: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scalar double-integrator motion s(t), s'(t), s''(t) at T+1 knots from rest to rest:
    "ramp" 0 -> 1 (accelerate, then brake), "bump" 0 -> 1 -> 0."""
    signs = {"ramp": [1, -1], "bump": [1, -1, -1, 1]}[shape]
    acc = np.repeat(np.array(signs, float), T // len(signs))
    s, v = np.zeros(T + 1), np.zeros(T + 1)
    for t in range(T):
        v[t + 1] = v[t] + dt * acc[t]
        s[t + 1] = s[t] + dt * v[t] + 0.5 * dt * dt * acc[t]
    peak = s.max() if shape == "bump" else s[-1]
    return s / peak, v / peak, acc / peak


def _bump(T: int, dt: float, first: int, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_profile`` "bump" over steps first .. first + steps of T, at rest elsewhere."""
    out = [np.zeros(T + 1), np.zeros(T + 1), np.zeros(T)]
    s, v, acc = _profile(steps, dt, "bump")
    out[0][first:first + steps + 1], out[1][first:first + steps + 1], out[2][first:first + steps] = s, v, acc
    return out[0], out[1], out[2]


def test_a_knot_the_shrink_barely_moves_close_to_something_does_not_block_the_shrink():
    """One arm detours for nothing in the first half of its motion; in the second half it is on
    its chord but for a sideways bump of 1e-7 rad, and passes a sphere closer than the
    clearance plus the knots' margin (still clear of the clearance). Shrinking the detour moves
    the arm there by a few 1e-8 m toward the sphere: nothing, but a strict comparison with what
    the knot kept before refused every shrink (so did rounding: a full-range cell_obs plan went
    from 1.019 to 1.044 of its straight line on a rounding-level change of the game's
    iterate). Twelve sizes of the detour."""
    T = 40
    s, v, a = _profile(T, 0.1, "ramp")
    for problem in generate("cell", 8, seed=0):  # the first whose straight line is clear
        problem = replace(problem, horizon=T * problem.dt, arms=problem.arms[1:])  # a1 alone
        start, goal = np.array([a.start for a in problem.arms]), _goal(problem)
        chord = goal - start
        line = (start + s[:, None, None] * chord, v[:, None, None] * chord, a[:, None, None] * chord)
        if CellValidator(problem, CellCollision(problem)).validate(*line).valid:
            break
    dt = problem.dt
    assert dt == 0.1
    detour, tiny = _bump(T, dt, 0, T // 2), _bump(T, dt, T // 2, T // 2)
    side = np.zeros(6)
    side[0] = 1.0  # the base: sideways in the horizontal plane, away from the floor
    side -= chord[0] * (side @ chord[0]) / (chord[0] @ chord[0])
    side /= np.linalg.norm(side)
    cell = CellCollision(problem)
    knot = 3 * T // 4

    def motion_and_sphere(size: float, sign: float):
        q = start + s[:, None, None] * chord
        qd, qdd = v[:, None, None] * chord, a[:, None, None] * chord
        # a sphere beside the flange at knot 3T/4, 12 mm from the arm at its closest over
        # the motion (clearance 10 mm, the knots' margin 4 mm)
        _, w1, _ = cell.capsule_axes(q[knot][None])
        flange = w1[0, 0, len(problem.robot.capsules) - 1]
        out = flange - cell.bases[0, :3, 3]
        out[2] = 0.0
        out /= np.linalg.norm(out)
        for (x, xd, xdd), scale in ((detour, size), (tiny, sign * 1e-7)):
            q[:, 0] += scale * x[:, None] * side
            qd[:, 0] += scale * xd[:, None] * side
            qdd[:, 0] += scale * xdd[:, None] * side
        dense = q[:-1, None] + qd[:-1, None] * np.linspace(0, dt, 5)[:4, None, None]
        dense = np.concatenate([dense.reshape(-1, 1, 6), q[-1:]])
        centre = flange + out * 0.15
        for _ in range(4):  # slide it along ``out`` to 12 mm from the arm
            gap = cell.sphere_distances(dense, np.repeat(centre[None], len(dense), 0), 0.05).min()
            centre = centre - out * (gap - 0.012)
        return (q, qd, qdd), centre

    def near(q: np.ndarray, centre: np.ndarray) -> float:  # the arm to the sphere around knot 3T/4
        return float(cell.sphere_distances(q[knot - 2:knot + 3], np.repeat(centre[None], 5, 0), 0.05).min())

    for size in np.linspace(0.7, 1.2, 12):
        motion, centre = motion_and_sphere(size, 1.0)
        if near(shrunk(motion, goal, 0.0)[0], centre) > near(motion[0], centre):
            motion, centre = motion_and_sphere(size, -1.0)  # the tiny bump away from the sphere
        q, qd, qdd = motion
        assert near(shrunk(motion, goal, 0.0)[0], centre) < near(q, centre)
        sphere = {"type": "sphere", "center": centre.tolist(), "radius": 0.05}
        world = replace(problem, obstacles=(parse_obstacle(sphere, "obstacles[0]"),))
        validator = CellValidator(world, CellCollision(world))
        before = validator.validate(q, qd, qdd)
        assert before.valid and before.min_distance < world.clearance + 0.004
        result = shorten((q, qd, qdd), goal, validator)
        assert result is not None, f"a detour of {size:.2f} rad: no shrink"
        _, report, record = result
        assert report.valid and record.beta[0] < 1.0
        assert record.path_length_after < record.path_length_before - 0.1
