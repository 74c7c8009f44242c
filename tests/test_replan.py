"""Re-solving the game from a running plan and splicing it in (planner/replan.py, issue 16)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ilqarm_exec.execution.check import check_plan
from ilqarm_exec.execution.interpolate import PlanInterpolator
from planner.dynamics import rollout_open_loop, split_state
from planner.fields import ProblemError
from planner.problem import Obstacle, load_problem, parse_problem
from planner.replan import (
    SEGMENTS_AHEAD,
    earliest_splice_knot,
    prefix_report,
    replan,
    tail_problem,
    warm_controls,
)
from planner.solver import ILQGameSolver, initial_controls, state_change_controls
from planner.strategy import plan

CROSS = Path(__file__).resolve().parents[1] / "configs" / "problems" / "dual_ur5e_cross.toml"


@pytest.fixture(scope="module")
def cross():
    return load_problem(CROSS)


@pytest.fixture(scope="module")
def running(cross):
    result = plan(cross)
    assert result.success and check_plan(result).ok
    return result


def with_goal(problem, arm: int, goal):
    arms = list(problem.arms)
    arms[arm] = dataclasses.replace(arms[arm], goal=np.asarray(goal, float))
    return dataclasses.replace(problem, arms=tuple(arms))


def test_state_change_controls_move_the_end_state_exactly():
    rng = np.random.default_rng(1)
    dq, dv = rng.normal(size=(2, 6)), rng.normal(size=(2, 6))
    U = state_change_controls(dq, dv, 30, 0.1).reshape(30, -1)
    q, qd = split_state(rollout_open_loop(np.zeros(24), U, 0.1, 2), 2)
    assert np.allclose(q[-1], dq, atol=1e-12) and np.allclose(qd[-1], dv, atol=1e-12)
    assert np.allclose(q[0], 0) and np.allclose(qd[0], 0)


def test_a_moving_start_is_stopped_by_every_initialization(cross):
    v0 = np.array([[0.3, -0.2, 0.1, 0.0, 0.2, -0.1], [0.0, 0.1, -0.3, 0.2, 0.0, 0.1]])
    arms = tuple(dataclasses.replace(a, start_velocity=v0[i]) for i, a in enumerate(cross.arms))
    moving = dataclasses.replace(cross, arms=arms)
    x0 = np.concatenate([np.concatenate([a.start, a.start_qd]) for a in moving.arms])
    for name in ("straight", "retract", "rest"):
        q, qd = split_state(rollout_open_loop(x0, initial_controls(moving, name), cross.dt, 2), 2)
        assert np.allclose(qd[0], v0)
        assert np.allclose(qd[-1], 0, atol=1e-10)
        end = np.array([a.goal for a in cross.arms]) if name != "rest" else np.array([a.start for a in cross.arms])
        assert np.allclose(q[-1], end, atol=1e-10), name


def test_start_velocity_in_a_problem_file_round_trips_and_is_checked(cross):
    data = cross.to_dict()
    data["arms"][0]["start_velocity"] = [0.1, 0, 0, 0, 0, -0.2]
    problem = parse_problem(data)
    assert np.allclose(problem.arms[0].start_qd, [0.1, 0, 0, 0, 0, -0.2])
    assert problem.arms[1].start_velocity is None and not np.any(problem.arms[1].start_qd)
    again = parse_problem(problem.to_dict())
    assert np.allclose(again.arms[0].start_velocity, problem.arms[0].start_velocity)
    assert "start_velocity = [0.1," in problem.to_toml()
    data["arms"][0]["start_velocity"] = [9.0, 0, 0, 0, 0, 0]
    with pytest.raises(ProblemError, match=r"arms\[0\]\.start_velocity\[0\]"):
        parse_problem(data)
    data["arms"][0]["start_velocity"] = [0.0] * 5
    with pytest.raises(ProblemError, match=r"arms\[0\]\.start_velocity"):
        parse_problem(data)


def test_the_game_plans_from_a_moving_start(running, cross):
    knot = 15
    tail = tail_problem(running, cross, knot)
    result = ILQGameSolver(tail).solve()
    assert result.success, result.message
    assert np.allclose(result.q[0], running.q[knot]) and np.allclose(result.qd[0], running.qd[knot])
    assert np.any(np.abs(result.qd[0]) > 0.05)  # it really was moving


def test_unchanged_world_the_warm_start_is_the_running_plan(running, cross):
    knot = 20
    tail = tail_problem(running, cross, knot)
    assert tail.steps == running.steps - knot
    U = warm_controls(running, tail, knot)
    x0 = np.concatenate([np.concatenate([a.start, a.start_qd]) for a in tail.arms])
    q, qd = split_state(rollout_open_loop(x0, U, cross.dt, 2), 2)
    goal = np.array([a.goal for a in cross.arms])
    assert np.allclose(q[-1], goal, atol=1e-9) and np.allclose(qd[-1], 0, atol=1e-9)  # exactly there
    # the running plan ended within the goal tolerance: bent by a little only
    assert np.max(np.abs(U.reshape(tail.steps, 2, 6) - running.qdd[knot:])) < 0.1
    splice = replan(running, cross, knot)
    assert splice.success and splice.warm and splice.iterations == 1
    assert np.max(np.abs(splice.plan.q - running.q)) < 0.1  # the converged plan moves little


def test_a_changed_goal_is_reached_and_the_stream_before_the_splice_is_unchanged(running, cross):
    knot = 20
    goal = cross.arms[1].goal + np.array([0.3, -0.2, 0.2, 0.0, 0.3, 0.0])
    world = with_goal(cross, 1, goal)
    splice = replan(running, world, knot)
    assert splice.success, splice.tail.message
    spliced = splice.plan
    assert spliced.steps == knot + splice.tail.steps
    assert np.allclose(spliced.q[-1, 1], goal, atol=0.05) and np.allclose(spliced.qd[-1], 0, atol=0.01)
    # knots and controls before the splice are the running plan's, bit for bit
    assert np.array_equal(spliced.q[:knot + 1], running.q[:knot + 1])
    assert np.array_equal(spliced.qd[:knot + 1], running.qd[:knot + 1])
    assert np.array_equal(spliced.qdd[:knot], running.qdd[:knot])
    # the executor's stream: Ruckig-checked, and identical to the running plan's until the
    # segment that ends at knot - 1 (what may be executing when the swap happens)
    old, new = PlanInterpolator(running), PlanInterpolator(spliced)
    for t in np.arange(0.0, (knot - 1) * cross.dt + 1e-9, old.period):
        for a, b in zip(old.sample(t), new.sample(t)):
            assert np.array_equal(a, b), t
    # and continuous across the splice (position, velocity, acceleration) at the control rate
    samples = np.array([np.concatenate(new.sample(t)) for t in
                        np.arange((knot - 2) * cross.dt, (knot + 2) * cross.dt, new.period)])
    jumps = np.abs(np.diff(samples, axis=0)).max(axis=0).reshape(3, 2, 6)
    limits = new.limits[0]
    assert np.all(jumps[0] <= limits.velocity * new.period * 1.01)
    assert np.all(jumps[1] <= limits.acceleration * new.period * 1.01)
    assert np.all(jumps[2] <= limits.jerk * new.period * 1.01)


def test_the_cold_solve_of_the_same_tail_also_plans(running, cross):
    world = with_goal(cross, 0, cross.arms[0].goal + 0.2)
    cold = replan(running, world, 12, warm=False)
    assert cold.success and not cold.warm
    assert cold.tail.route.startswith("ilq:")


def test_a_goal_far_away_gets_a_longer_tail(running, cross):
    knot = running.steps - 3
    goal = np.array(cross.arms[0].start)  # back to where a0 came from: ~4.5 s of motion
    splice = replan(running, with_goal(cross, 0, goal), knot)
    assert splice.tail.steps > running.steps - knot
    assert splice.success, splice.tail.message


def _sphere_on_the_path(running, problem, knot):
    """A sphere where some arm's wrist will be after the splice, clear of the splice state,
    of the goals and of what the arms do before the splice."""
    from planner.collision import CellCollision
    frames = CellCollision(problem).frames(running.q).poses
    for later in range(knot + 5, running.steps - 5):
        for arm in range(problem.n_arms):
            for link in (6, 5, 4):
                sphere = Obstacle("sphere", frames[later, arm, link, :3, 3].copy(), radius=0.04)
                world = dataclasses.replace(problem, obstacles=problem.obstacles + (sphere,))
                cell = CellCollision(world)
                ends = np.array([running.q[knot], [a.goal for a in problem.arms]])
                env = cell.evaluate(ends, gradients=False).env.d  # (2, N, capsules x others)
                mine = np.arange(env.shape[-1]) % len(cell.env_others) == cell.env_others.index(
                    ("obstacle", len(world.obstacles) - 1))
                if env[..., mine].min() < 0.1:  # not right at the splice state or at a goal
                    continue
                if prefix_report(running, world, 0, knot + 1).collision_free:
                    return world
    pytest.fail("no sphere on the path clear of the splice")


def test_an_obstacle_on_the_path_is_avoided(running, cross):
    from planner.scenarios import generate_instance
    problem = generate_instance("ring2", 1, 0)
    running = plan(problem)
    knot = 12
    world = _sphere_on_the_path(running, problem, knot)
    assert not prefix_report(running, world, 0, running.steps).collision_free  # the plan would hit it
    splice = replan(running, world, knot)
    assert splice.success, splice.tail.message
    validator = ILQGameSolver(tail_problem(running, world, knot)).validator
    assert validator.validate(splice.tail.q, splice.tail.qd, splice.tail.qdd).valid
    assert prefix_report(splice.plan, world, 0, splice.plan.steps).collision_free


def test_a_splice_state_that_touches_the_new_world_is_refused(running, cross):
    knot = 10
    from planner.collision import CellCollision
    poses = CellCollision(cross).frames(running.q[knot][None]).poses[0]
    sphere = Obstacle("sphere", poses[0, 4, :3, 3].copy(), radius=0.05)
    world = dataclasses.replace(cross, obstacles=(sphere,))
    with pytest.raises(ProblemError, match="in collision"):
        replan(running, world, knot)


def test_bad_updates_are_refused(running, cross):
    renamed = dataclasses.replace(cross, arms=(dataclasses.replace(cross.arms[0], name="x"),) + cross.arms[1:])
    with pytest.raises(ProblemError, match="arms"):
        replan(running, renamed, 10)
    with pytest.raises(ProblemError, match="dt"):
        replan(running, dataclasses.replace(cross, dt=0.05), 10)
    with pytest.raises(ValueError, match="splice knot"):
        replan(running, cross, running.steps + 1)


def test_earliest_splice_knot_leaves_the_executing_segment_alone(running):
    dt = running.dt
    assert earliest_splice_knot(running, 0.0, 0.0) == SEGMENTS_AHEAD
    assert earliest_splice_knot(running, 1.0, 0.05) == 10 + SEGMENTS_AHEAD
    assert earliest_splice_knot(running, 1.0 - 1e-12, 0.0) == 10 + SEGMENTS_AHEAD  # at a knot
    assert earliest_splice_knot(running, 0.95, 0.1) == 10 + SEGMENTS_AHEAD
    assert earliest_splice_knot(running, running.duration - dt, 0.0) is None
    with pytest.raises(ValueError):
        earliest_splice_knot(running, -1.0, 0.0)


def test_a_moving_start_never_becomes_a_sampling_path_plan(running, cross):
    """The strategy's stage 3 (the sampling path itself) starts at rest: never for a moving start."""
    from planner.strategy import StrategyOptions
    tail = tail_problem(running, cross, 15)
    result = plan(tail, StrategyOptions(time_limit=5.0))
    assert result.success
    assert not result.route.startswith("rrt")
    assert np.allclose(result.qd[0], running.qd[15])


def test_ahead_report_follows_a_moving_obstacle_in_time(running, cross):
    """A sphere rising through a1's wrist exactly when a1 gets there is a contact; the same
    sphere 2.5 s early (long gone by then) is not; standing still there, it is."""
    from planner.collision import CellCollision
    from planner.replan import ahead_report

    k = 30
    wrist = CellCollision(cross).frames(running.q[k][None]).poses[0][1, 5, :3, 3]
    v = np.array([0.0, 0.0, 0.3])
    plan_time = 1.0  # now; the wrist is there at k dt = 3.0 s, 2 s from now
    on_time = Obstacle("sphere", wrist - v * (k * cross.dt - plan_time), radius=0.03, id="ball", velocity=v)
    early = dataclasses.replace(on_time, center=on_time.center + v * 2.5)
    for sphere, clear in ((on_time, False), (early, True)):
        world = dataclasses.replace(cross, obstacles=(sphere,))
        report = ahead_report(running, world, plan_time, 10, running.steps)
        assert report.collision_free == clear, report.issues
        if not clear:
            assert "moving obstacle ball" in report.issues[0]
            when = float(report.issues[0].split("plan time ")[1].split(" s")[0])
            assert 2.5 <= when <= 3.0  # the first moment it comes within the clearance
    # standing at knot 30 from when the arms get there (3.0 s): the on-time sphere rises
    # through them; the early one has long gone by then
    world = dataclasses.replace(cross, obstacles=(on_time,))
    assert not ahead_report(running, world, plan_time, k, k + 1, standing_s=1.0).collision_free
    world = dataclasses.replace(cross, obstacles=(early,))
    assert ahead_report(running, world, plan_time, k, k + 1, standing_s=1.0).collision_free
    # static obstacles are checked as prefix_report does
    static = dataclasses.replace(cross, obstacles=(dataclasses.replace(on_time, velocity=None),))
    assert ahead_report(running, static, 0.0, 0, running.steps).collision_free == \
        prefix_report(running, static, 0, running.steps).collision_free


def test_ahead_reports_margin_is_for_moving_obstacles_alone(running, cross):
    """The margin a look ahead adds is for what moves: the arms' own distances and a static
    obstacle's were checked at the clearance and stay where they were (clear at a margin larger
    than the plan keeps from them); a moving sphere 2 cm beyond the clearance is clear without
    the margin and not with 4 cm of it. ``moving_only`` looks at the moving obstacles alone."""
    from planner.collision import CellCollision
    from planner.replan import ahead_report

    k = running.steps - 1  # the arms (almost) at rest at their goals: one place at both moments
    wrist = CellCollision(cross).frames(running.q[k][None]).poses[0][0, 5, :3, 3]
    centre = wrist + np.array([0.0, 0.0, 0.25])
    bare = CellCollision(dataclasses.replace(cross, obstacles=()))
    here = Obstacle("sphere", centre + np.array([0.0, 0.0, 0.2]), radius=0.05)  # static
    static_world = dataclasses.replace(cross, obstacles=(here,))
    static = ahead_report(running, static_world, 0.0, 0, running.steps)
    assert static.collision_free
    margin = static.min_distance + 0.05  # more than the plan keeps from anything static
    assert ahead_report(running, static_world, 0.0, 0, running.steps, margin).collision_free

    v = np.array([1e-4, 0.0, 0.0])  # moving (barely: the same distance at both checked moments)
    radius = float(bare.sphere_distances(running.q[k:k + 2], np.stack([centre, centre]), 0.0).min()) \
        - cross.clearance - 0.02
    ball = Obstacle("sphere", centre - v * k * cross.dt, radius=radius, id="b", velocity=v)
    world = dataclasses.replace(cross, obstacles=(ball, here))
    assert ahead_report(running, world, 0.0, k, k + 1, substeps=1).collision_free
    near = ahead_report(running, world, 0.0, k, k + 1, 0.04, substeps=1)
    assert not near.collision_free and near.issues[0].startswith("moving obstacle b ")
    alone = ahead_report(running, world, 0.0, k, k + 1, 0.04, substeps=1, moving_only=True)
    assert not alone.collision_free and alone.issues == near.issues
    assert ahead_report(running, static_world, 0.0, 0, running.steps, moving_only=True).issues == []


def test_ahead_report_looks_from_where_the_arms_are_not_where_they_were(running, cross):
    """Checked at plan time late in a step, the moments of that step the arms have already
    passed are not checked against where a moving obstacle is now: a sphere where a1's wrist was
    at the step's knot (a1 swinging its shoulder pan at 5 rad/s through that step, long gone)
    is no issue; looked at from that knot's time it is."""
    from planner.collision import CellCollision
    from planner.replan import ahead_report

    k, w = 20, 5.0
    q, qd, qdd = running.q.copy(), running.qd.copy(), running.qdd.copy()
    qd[k, 1], qdd[k, 1] = 0.0, 0.0
    qd[k, 1, 0] = w  # a1 at constant speed through step k
    q[k + 1, 1] = q[k, 1] + qd[k, 1] * cross.dt
    swinging = dataclasses.replace(running, q=q, qd=qd, qdd=qdd)
    wrist = CellCollision(cross).frames(q[k][None]).poses[0][1, 6, :3, 3]  # (its flange)
    tau = 0.95 * cross.dt
    q_now = q[k] + qd[k] * tau
    ball = Obstacle("sphere", wrist, radius=0.005, id="b", velocity=np.array([0.0, 0.0, 1e-4]))
    bare = CellCollision(dataclasses.replace(cross, obstacles=()))
    assert bare.sphere_distances(q_now[None], wrist[None], 0.005)[0] > 2 * cross.clearance  # a1 has left it
    world = dataclasses.replace(cross, obstacles=(ball,))
    assert ahead_report(swinging, world, (k + 0.95) * cross.dt, k, k + 1, moving_only=True).collision_free
    assert not ahead_report(swinging, world, k * cross.dt, k, k + 1, moving_only=True).collision_free


def test_a_tail_waits_for_a_moving_sphere_passing_through_a_goal(running, cross):
    """A sphere that crosses a1's goal just when the tail would end there: the tail's horizon
    grows until the goal stays clear for the dwell after it (rather than no re-solve: the goal
    "in collision"), and the game solves it, clear of the sphere moment by moment. A sphere that
    stays on the goal is still refused, naming it."""
    from planner.collision import CellCollision
    from planner.replan import ReplanOptions, ahead_report, tail_steps

    knot = 20
    T = tail_steps(running, cross, knot, ReplanOptions()) * cross.dt
    goals = np.array([a.goal for a in cross.arms])
    wrist = CellCollision(cross).frames(goals[None]).poses[0][1, 5, :3, 3]
    v = np.array([0.0, 0.2, 0.0])
    ball = Obstacle("sphere", wrist - v * T, radius=0.05, id="ball", velocity=v)  # on the goal at T
    world = dataclasses.replace(cross, obstacles=(ball,))
    tail = tail_problem(running, world, knot)
    assert tail.horizon >= T + 0.2  # (the sphere needs its radius and the wrist's over 0.2 m/s to pass)
    assert tail.horizon <= T + 3.0
    result = replan(running, world, knot)
    assert result.success, result.tail.message
    report = ahead_report(result.tail, world, 0.0, 0, result.tail.steps)
    assert report.collision_free, report.issues
    staying = dataclasses.replace(ball, center=wrist, velocity=np.array([1e-4, 0.0, 0.0]))
    with pytest.raises(ProblemError, match=r"arms\[1\]\.goal"):
        tail_problem(running, dataclasses.replace(cross, obstacles=(staying,)), knot)


def test_a_moving_sphere_is_where_it_is_at_each_configurations_time(cross, running):
    """CellCollision: a sphere with a velocity at time t measures like a static sphere at
    centre + velocity t, distances and gradients (finite differences)."""
    from planner.collision import CellCollision

    q = running.q[20]
    wrist = CellCollision(cross).frames(q[None]).poses[0][1, 5, :3, 3]
    v, t = np.array([0.1, 0.2, -0.1]), 1.5
    at_t = wrist + np.array([0.09, 0.0, 0.0])
    moving = CellCollision(dataclasses.replace(cross, obstacles=(
        Obstacle("sphere", at_t - v * t, radius=0.03, id="b", velocity=v),)))
    static = CellCollision(dataclasses.replace(cross, obstacles=(Obstacle("sphere", at_t, radius=0.03),)))
    dm = moving.evaluate(q[None], active_below=0.2, times=np.array([t])).env
    ds = static.evaluate(q[None], active_below=0.2).env
    assert np.isclose(dm.d.min(), ds.d.min()) and dm.d.min() < 0.05
    dm.densify()
    i = np.unravel_index(np.argmin(dm.d), dm.d.shape)
    assert moving.env_others[i[2] % len(moving.env_others)] == ("moving", 0)
    for j in range(6):  # the gradient by finite differences
        qp = q.copy()
        qp[i[1], j] += 1e-6
        fd = (moving.evaluate(qp[None], gradients=False, times=np.array([t])).env.d[i] - dm.d[i]) / 1e-6
        assert abs(fd - dm.grad[i][j]) < 1e-4
    # at t = 0 the sphere is elsewhere
    assert moving.evaluate(q[None], gradients=False, times=np.array([0.0])).env.d.min() > dm.d.min() + 0.05


def test_the_game_plans_around_a_moving_sphere_in_time(cross, running):
    """A sphere crossing a0's wrist path when a0 is there: the running plan would meet it; the
    game's plan does not (checked moment by moment, independently), though it passes where the
    sphere crosses (it is not a static obstacle there)."""
    from planner.collision import CellCollision
    from planner.replan import ahead_report

    k = 25
    wrist = CellCollision(cross).frames(running.q[k][None]).poses[0][0, 5, :3, 3]
    v = np.array([0.0, 0.25, 0.0])
    sphere = Obstacle("sphere", wrist - v * k * cross.dt, radius=0.06, id="ball", velocity=v)
    world = dataclasses.replace(cross, obstacles=(sphere,))
    assert not ahead_report(running, world, 0.0, 0, running.steps).collision_free
    result = plan(world)
    assert result.success, result.message
    report = ahead_report(result, world, 0.0, 0, result.steps)
    assert report.collision_free and report.min_distance >= cross.clearance - 1e-9
    # the same sphere standing still where it crosses would be hit by that plan
    frozen = dataclasses.replace(cross, obstacles=(Obstacle("sphere", wrist, radius=0.06),))
    assert not prefix_report(result, frozen, 0, result.steps).collision_free


def _distances(cell, q, times):
    d = cell.evaluate(q, active_below=0.1, times=times)
    return [(g.d, g.active_grad) for g in (d.self_, d.inter, d.env)]


def test_kept_models_measure_like_new_ones(cross, running):
    """CellModels: the same cell gives the kept model; one whose moving sphere moved gets it
    moved, measuring exactly what a model built for that world measures (distances and
    gradients, at several times); any other change builds a new model."""
    from planner.cell_models import CellModels
    from planner.collision import CellCollision

    box = Obstacle("box", np.array([0.4, 0.0, 0.3]), size=np.array([0.1, 0.1, 0.1]), id="box")
    ball = Obstacle("sphere", np.array([0.4, -0.4, 0.5]), radius=0.05, id="ball", velocity=np.array([0.0, 0.2, 0.0]))
    world = dataclasses.replace(cross, obstacles=(box, ball))
    models = CellModels()
    first = models.get(world)
    assert models.get(dataclasses.replace(world)) is first and (models.built, models.reused) == (1, 1)
    moved = dataclasses.replace(ball, center=np.array([0.4, -0.2, 0.45]), velocity=np.array([0.05, 0.25, 0.0]),
                                radius=0.07)
    world2 = dataclasses.replace(world, obstacles=(box, moved))
    cell2 = models.get(world2)
    assert models.moved == 1 and cell2 is not first
    q, times = running.q[::5], np.arange(len(running.q[::5])) * 0.5
    for (d_kept, g_kept), (d_new, g_new) in zip(_distances(cell2, q, times),
                                                 _distances(CellCollision(world2), q, times)):
        assert np.array_equal(d_kept, d_new) and np.array_equal(g_kept, g_new)
    assert cell2.env_names == CellCollision(world2).env_names
    # the model it was moved from still measures its own world
    for (d_a, _), (d_b, _) in zip(_distances(first, q, times), _distances(CellCollision(world), q, times)):
        assert np.array_equal(d_a, d_b)
    # a moved box, another clearance, a sphere that stopped: new models
    shifted = dataclasses.replace(box, center=np.array([0.5, 0.0, 0.3]))
    for other in (dataclasses.replace(world, obstacles=(shifted, ball)),
                  dataclasses.replace(world, clearance=0.02),
                  dataclasses.replace(world, obstacles=(box, dataclasses.replace(ball, velocity=None)))):
        built = models.built
        assert models.get(other) is not first and models.built == built + 1


def test_a_session_replans_like_a_fresh_solve_and_keeps_its_models(running, cross):
    """ReplanSession: the same splices as the module's replan (bit for bit), the models of
    the worlds it has seen kept (a goal change builds none)."""
    from planner.replan import ReplanSession

    session = ReplanSession()
    for knot, step in ((15, 0.2), (22, -0.3)):
        world = with_goal(cross, 0, cross.arms[0].goal + step)
        kept, fresh = session.replan(running, world, knot), replan(running, world, knot)
        assert kept.success and fresh.success
        assert np.array_equal(kept.plan.q, fresh.plan.q) and np.array_equal(kept.plan.qdd, fresh.plan.qdd)
    assert session.models.built == 1 and session.models.reused == 1


def test_a_splice_stream_reuses_the_running_streams_segments_bit_for_bit(running, cross):
    """prepare_splice with the running plan's interpolator and table: the segments and
    commands before the splice's are taken from them, and the whole table is the one computed
    from scratch, row for row; an interpolator of another plan is not reused."""
    from ilqarm_exec.execution.commands import CommandTable
    from ilqarm_exec.execution.splicing import prepare_splice

    knot = 18
    world = with_goal(cross, 0, cross.arms[0].goal + 0.2)
    spliced = replan(running, world, knot).plan
    limits = cross.robot.limits
    interp = PlanInterpolator(running, limits, 500.0)
    table = CommandTable(interp, running.q[-1], limits, running.arm_names)
    fresh = prepare_splice(spliced, knot, limits, 500.0)
    reused = prepare_splice(spliced, knot, limits, 500.0, running=(interp, table))
    assert reused.interp.reused_segments == knot - 1 and fresh.interp.reused_segments == 0
    assert reused.table.reused_rows == round((knot - 1) * cross.dt * 500) and fresh.table.reused_rows == 0
    assert np.array_equal(reused.table.rows, fresh.table.rows)
    assert np.array_equal(reused.interp.segment_jerk, fresh.interp.segment_jerk)
    # another plan's stream (the splice itself, spliced elsewhere) is not taken
    other = replan(spliced, with_goal(cross, 1, cross.arms[1].goal - 0.2), knot + 6).plan
    third = prepare_splice(other, knot + 6, limits, 500.0, running=(interp, table))
    assert third.interp.reused_segments == 0 and third.table.reused_rows == 0
    assert np.array_equal(third.table.rows, prepare_splice(other, knot + 6, limits, 500.0).table.rows)
