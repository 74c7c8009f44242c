"""Replanning while moving on the real thing (issue 16): a PyBullet cell (adapter node
subprocess) over real Zenoh on 127.0.0.1, the executor in this process, the re-solve in a
worker process. A changed goal is spliced in without a stop; an obstacle dropped onto the
running plan's way ahead stops every arm; a splice offered too late is refused."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading

import numpy as np
import pytest

from ilqarm_exec.execution.executor import Executor, ExecutorConfig
from ilqarm_exec.execution.replanning import Replanner
from ilqarm_exec.execution.solve_worker import SolveWorker
from ilqarm_exec.execution.splicing import prepare_splice
from planner.collision import CellCollision
from planner.replan import ReplanOptions, replan
from tests.support import end_process, wait_for
from tests.test_speed_scaling import ENV, Observer, execute_with

NEW_GOAL_A1 = [3.6, -1.7, 1.7, -1.571, -1.571, 0.3]


@pytest.fixture(scope="module")
def worker():
    w = SolveWorker()
    w.wait_ready()
    yield w
    w.close()


def run_with_updates(link, problem, plan, updates, worker):
    """Execute ``plan``; ``updates``: (seconds after the first command, update dict) submitted
    to a Replanner meanwhile. Returns (result, outcomes, observer)."""
    observer = Observer()
    executor = Executor(link, problem.robot.limits, ExecutorConfig(), observer=observer)
    replanner = Replanner(executor, problem, problem.robot.limits, 500.0, worker=worker)
    outcomes = []
    actions = [(at, lambda update=update: outcomes.append(replanner.submit(update))) for at, update in updates]
    result = execute_with(link, plan, actions, observer, executor=executor)
    return result, outcomes, observer


def test_a_changed_goal_is_spliced_in_without_a_stop(sim_cell, cross_and_plan, worker):
    problem, plan = cross_and_plan
    result, outcomes, observer = run_with_updates(sim_cell[1], problem, plan,
                                                  [(1.5, {"goals": {"a1": NEW_GOAL_A1}})], worker)
    (outcome,) = outcomes
    assert outcome.verdict == "spliced", outcome.detail
    assert result.succeeded, result.reason
    assert result.splices == 1 and result.splices_refused == 0
    kinds = [e.kind for e in result.events]
    assert kinds.index("update") < kinds.index("splice") < kinds.index("resolve") < kinds.index("finish")
    assert "abort" not in kinds and "cancel" not in kinds
    q_end = np.array(observer.states["a1"][-1][1])
    assert np.max(np.abs(q_end - NEW_GOAL_A1)) <= 0.01  # a1 at the new goal
    q0_end = np.array(observer.states["a0"][-1][1])
    assert np.max(np.abs(q0_end - problem.arms[0].goal)) <= 0.01  # a0 at its own
    # no jump anywhere in the stream: command steps per tick within the limits (velocity limit
    # x period, plus the tick the clock may have skipped)
    q_cmd = np.array([q for _, phase, q in observer.commands if phase in ("plan", "approach")])
    steps = np.abs(np.diff(q_cmd, axis=0)).max(axis=0)
    assert np.all(steps <= 2 * problem.robot.limits.velocity * 0.002 + 1e-9)
    assert max(result.max_tracking_error) < 0.05
    # the splice went in ahead of the executor: its knot after where the clock was
    splice = next(e for e in result.events if e.kind == "splice")
    assert f"knot {outcome.knot}" in splice.detail


def test_an_obstacle_dropped_on_the_way_ahead_stops_every_arm(sim_cell, cross_and_plan, worker):
    problem, plan = cross_and_plan
    # a sphere on a1's wrist 0.3 s after the update: no splice can take over before it
    frames = CellCollision(problem).frames(plan.q).poses
    at_s = 1.5
    k = int((at_s + 0.3) / plan.dt)
    centre = frames[k, 1, 5, :3, 3].tolist()
    update = {"obstacles": [{"id": "intruder", "type": "sphere", "center": centre, "radius": 0.06}]}
    result, outcomes, _ = run_with_updates(sim_cell[1], problem, plan, [(at_s, update)], worker)
    (outcome,) = outcomes
    assert outcome.verdict == "stopped", outcome.detail
    assert result.outcome == "aborted" and "world update" in result.reason
    assert "unsafe" in result.reason or "touch" in result.reason


def test_a_moving_sphere_seen_seconds_ahead_is_gone_around_at_once(sim_cell, cross_and_plan, worker):
    """A sphere whose predicted path crosses a1's way 2.5 s ahead -- far beyond the window in
    which a moving obstacle holds or stops the arms -- is re-solved on the update that shows it,
    while the game still has room: spliced at once, every arm reaches its goal without a stop,
    and the commanded motion keeps the clearance from where the sphere really is."""
    from planner.replan import ahead_report

    problem, plan = cross_and_plan
    k, at_s, radius = 30, 0.5, 0.06
    cell = CellCollision(problem)
    wrist = cell.frames(plan.q[k][None]).poses[0][1, 5, :3, 3]
    v = np.array([0.0, 0.1, 0.0])
    centre = wrist - v * (k * plan.dt - at_s)  # at a1's wrist when a1 gets there
    sphere = {"id": "ball", "type": "sphere", "center": centre.tolist(), "radius": radius, "velocity": v.tolist()}

    def send(replanner, outcomes):
        outcomes.append(replanner.submit({"obstacles": [sphere]}))

    observer = Observer()
    executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig(), observer=observer)
    replanner = Replanner(executor, problem, problem.robot.limits, 500.0, worker=worker)
    outcomes = []
    result = execute_with(sim_cell[1], plan, [(at_s, lambda: send(replanner, outcomes))], observer,
                          executor=executor)
    (outcome,) = outcomes
    assert outcome.verdict == "spliced", outcome.detail
    assert result.succeeded, result.reason
    assert "abort" not in [e.kind for e in result.events] and "cancel" not in [e.kind for e in result.events]
    # the running plan would have met it; the commanded motion keeps the clearance from it
    ball = replanner.world.obstacles[-1]
    assert ahead_report(plan, replanner.world, at_s, int(at_s / plan.dt), plan.steps).collision_free is False
    t = np.array([c[0] for c in observer.commands]) * 1e-9
    q = np.array([c[2] for c in observer.commands])
    centres = ball.center[None] + ball.velocity[None] * (t - replanner.world_t)[:, None]
    assert cell.sphere_distances(q, centres, radius).min() >= problem.clearance - 2e-3
    for i, arm in enumerate(plan.arm_names):
        assert np.max(np.abs(np.array(observer.states[arm][-1][1]) - problem.arms[i].goal)) <= 0.01


def test_going_on_or_holding_whichever_keeps_the_arms_farther_from_a_moving_sphere(sim_cell, cross_and_plan,
                                                                                    worker):
    """A moving sphere that makes the running plan unsafe: holding stands the arms where the
    clock ramps them down, and the sphere does not stop for them. One coming after a1's flange
    from behind, faster than it moves: going on keeps a1 ahead of it, holding lets it run in
    (the replanner says going on is safer, with both distances). One falling through a1's way
    1.2 s ahead when a1 gets there: holding short of it is safer (None: hold or stop as before)."""
    from planner.problem import Obstacle
    from planner.replan import ahead_report

    problem, plan = cross_and_plan
    executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig())
    k_now = 20
    plan_time = k_now * plan.dt
    flange = CellCollision(problem).frames(plan.q).poses[:, 1, 6, :3, 3]
    way = (flange[k_now + 1] - flange[k_now]) / np.linalg.norm(flange[k_now + 1] - flange[k_now])
    chasing = Obstacle("sphere", flange[k_now] - 0.13 * way, radius=0.03, id="s", velocity=0.2 * way)
    fall = np.array([0.0, 0.0, -0.3])
    crossing = Obstacle("sphere", flange[k_now + 12] - fall * 1.2, radius=0.03, id="s", velocity=fall)
    for sphere, safer_to_go_on in ((chasing, True), (crossing, False)):
        world = dataclasses.replace(problem, obstacles=(sphere,))
        replanner = Replanner(executor, world, problem.robot.limits, 500.0, worker=worker)
        try:
            replanner._plan_time = plan_time
            report = ahead_report(plan, world, plan_time, k_now, k_now + 13)
            said = replanner._going_on_is_safer(plan, world, k_now, k_now + 13, report)
        finally:
            replanner.close()
        assert (said is not None) == safer_to_go_on, said
        if safer_to_go_on:
            assert "mm from it going on" in said and "mm holding" in said
        else:
            assert not report.collision_free  # (unsafe going on: what makes holding the answer)


def test_a_bad_update_changes_nothing(sim_cell, cross_and_plan, worker):
    problem, plan = cross_and_plan
    result, outcomes, _ = run_with_updates(sim_cell[1], problem, plan,
                                           [(0.5, {"goals": {"a9": [0] * 6}}),
                                            (0.7, {"remove": ["nothing-here"]})], worker)
    assert [o.verdict for o in outcomes] == ["refused", "refused"]
    assert "update.goals.a9" in outcomes[0].detail and "nothing-here" in outcomes[1].detail
    assert result.succeeded and result.splices == 0


def test_a_splice_offered_too_late_is_refused_and_the_plan_runs_on(sim_cell, cross_and_plan):
    problem, plan = cross_and_plan
    world = dataclasses.replace(problem, arms=(problem.arms[0], dataclasses.replace(
        problem.arms[1], goal=np.array(NEW_GOAL_A1))))
    knot = 8  # 0.7 s: long gone when it is offered at 1.5 s
    spliced = replan(plan, world, knot)
    assert spliced.success
    prepared = prepare_splice(spliced.plan, knot, problem.robot.limits, 500.0, "test")
    observer = Observer()
    executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig(), observer=observer)
    result = execute_with(sim_cell[1], plan, [(1.5, lambda: executor.offer_splice(prepared))], observer,
                          executor=executor)
    assert prepared.taken.is_set() and prepared.verdict.startswith("too late")
    assert result.succeeded and result.splices == 0 and result.splices_refused == 1
    q_end = np.array(observer.states["a1"][-1][1])
    assert np.max(np.abs(q_end - problem.arms[1].goal)) <= 0.01  # the old goal


def test_ilqarm_run_replan_takes_updates_over_zenoh(tmp_path):
    """`ilqarm run --replan` (a subprocess with its embedded cell) answers `update` on its
    session: a goal change from a client is spliced in; `ilqarm remote update FILE` works too."""
    import json
    import os
    import re

    from ilqarm_exec.remote.client import RemoteClient

    env = dict(ENV, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "ilqarm_exec", "run", "--replan", "--log-dir",
                             str(tmp_path)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, stdin=subprocess.DEVNULL)
    lines: list[str] = []

    def read():
        for line in iter(proc.stdout.readline, ""):
            lines.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        wait_for(lambda: any("executing" in line for line in lines), 120, "the run to start executing")
        endpoint = re.search(r"--connect (\S+)", "".join(lines)).group(1)
        with RemoteClient("sim", endpoint, connect_timeout=5.0, wait_for="update") as client:
            outcome = client.update({"goals": {"a1": NEW_GOAL_A1}}, timeout=10)
        assert outcome["verdict"] == "spliced", outcome
        far = tmp_path / "far.json"
        far.write_text(json.dumps({"obstacles": [{"id": "far", "type": "sphere", "center": [0, 3, 1],
                                                  "radius": 0.1}]}))
        cli = subprocess.run([sys.executable, "-m", "ilqarm_exec", "remote", "--cell", "sim", "--connect",
                              endpoint, "update", str(far)], env=env, capture_output=True, text=True,
                             timeout=60)
        assert proc.wait(timeout=60) == 0, "".join(lines)
    finally:
        end_process(proc)
    reader.join(5)
    out = "".join(lines)
    assert "update: spliced: at knot" in out and "re-solved plans spliced in: 1 " in out, out
    # the far obstacle: nothing to re-solve (the running plan clears it), or the run had ended
    # the CLI's update reached the run while it moved (a verdict, exit 0) or after it ended
    # (no queryable answered: exit 6); both say so in one line
    assert (cli.returncode == 0 and cli.stdout.startswith("kept: the running plan clears")) or (
        cli.returncode == 6 and "no reply" in cli.stderr), (cli.returncode, cli.stdout, cli.stderr)
    summary = json.loads(next(tmp_path.glob("*/summary.json")).read_text())
    assert "splice" in [e["kind"] for e in summary["events"]]
    assert os.path.exists(next(tmp_path.glob("*/run.mcap")))


def _goal_update_while_moving(sim_cell, problem, plan, faults: dict, options: ReplanOptions):
    """Execute ``plan`` on the simulated cell with a Replanner whose real worker has ``faults``;
    a1's goal changed at 0.5 s. Returns (the update's outcome, the result, the observer, the
    replanner)."""
    worker = SolveWorker(faults=faults)
    worker.wait_ready()
    try:
        observer = Observer()
        executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig(), observer=observer)
        replanner = Replanner(executor, problem, problem.robot.limits, 500.0, options, worker=worker)
        outcomes = []
        result = execute_with(sim_cell[1], plan, [(0.5, lambda: outcomes.append(
            replanner.submit({"goals": {"a1": NEW_GOAL_A1}})))], observer, executor=executor)
    finally:
        worker.close()
    (outcome,) = outcomes
    return outcome, result, observer, replanner


@pytest.mark.parametrize("faults, verdict, says", [
    ({"delay_s": 6.0}, "kept", "timed out"),  # later than the plan: the running plan goes on
    ({"error": "injected"}, "kept", "injected"),  # the worker fails: the running plan goes on
    ({"corrupt": True}, "kept", "violates the limits"),  # the executor's check refuses it
])
def test_a_late_failed_or_invalid_re_solve_leaves_the_running_plan(sim_cell, cross_and_plan, faults, verdict, says):
    """Faults injected into the real worker process: the motion goes on as planned, to the
    old goal, without a stop; the outcome says why nothing was spliced."""
    problem, plan = cross_and_plan
    with_timeout = dataclasses.replace(ReplanOptions(), planner=dataclasses.replace(
        ReplanOptions().planner, time_limit=0.5))  # the re-solve's reply timeout: 2 s
    outcome, result, observer, _ = _goal_update_while_moving(sim_cell, problem, plan, faults, with_timeout)
    assert outcome.verdict == verdict and says in outcome.detail, outcome
    assert result.succeeded and result.splices == 0, result.reason
    q_end = np.array(observer.states["a1"][-1][1])
    assert np.max(np.abs(q_end - problem.arms[1].goal)) <= 0.01  # the old goal


def test_a_late_splice_is_solved_once_more_from_a_later_knot(sim_cell, cross_and_plan):
    """The first re-solve of an execution is late (a delay injected into the real worker, for
    that solve only): the running plan goes on, the update is solved once more from the knot
    the measured time gives, and that plan is spliced in: the arms reach the new goal."""
    problem, plan = cross_and_plan
    outcome, result, observer, replanner = _goal_update_while_moving(
        sim_cell, problem, plan, {"delay_once_s": 0.4}, ReplanOptions())
    assert outcome.verdict == "spliced", outcome
    assert result.succeeded and result.splices == 1, result.reason
    events = [e.detail for e in result.events if e.kind == "resolve"]
    assert any(d.startswith("late: splice") and "once more" in d for d in events), events
    assert replanner.recent_s[0] >= 0.4  # the late one's time, measured: it chose the later knot
    q_end = np.array(observer.states["a1"][-1][1])
    assert np.max(np.abs(q_end - np.asarray(NEW_GOAL_A1))) <= 0.01  # the new goal


def test_a_failed_re_solve_stops_every_arm_when_the_running_plan_is_unsafe(sim_cell, cross_and_plan):
    """The worker fails, and the update put an obstacle on the running plan's way after the
    splice: nothing may take over, so every arm stops."""
    problem, plan = cross_and_plan
    worker = SolveWorker(faults={"error": "injected"})
    worker.wait_ready()
    frames = CellCollision(problem).frames(plan.q).poses
    centre = frames[int(3.0 / plan.dt), 1, 5, :3, 3].tolist()  # a1's wrist at 3 s
    update = {"obstacles": [{"id": "later", "type": "sphere", "center": centre, "radius": 0.06}]}
    try:
        result, outcomes, _ = run_with_updates(sim_cell[1], problem, plan, [(0.5, update)], worker)
    finally:
        worker.close()
    (outcome,) = outcomes
    assert outcome.verdict == "stopped" and "injected" in outcome.detail, outcome
    assert result.outcome == "aborted" and "world update" in result.reason


def test_a_hold_pauses_every_arm_on_the_plan_and_a_release_resumes(sim_cell, cross_and_plan):
    """Executor.hold (what the replanner does for a moving obstacle in the way): the plan
    clock ramps to 0, every arm stands on its path, and after release the plan goes on to the
    goal without a stop."""
    problem, plan = cross_and_plan
    observer = Observer()
    executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig(), observer=observer)
    result = execute_with(sim_cell[1], plan, [(1.5, lambda: executor.hold("test: obstacle ahead")),
                                          (2.5, executor.release)], observer, executor=executor)
    assert result.succeeded, result.reason
    kinds = [e.kind for e in result.events]
    assert kinds.index("hold") < kinds.index("release") < kinds.index("finish")
    assert "abort" not in kinds and "cancel" not in kinds
    assert result.paused_time_s >= 0.6 and plan.duration + 0.8 <= result.duration_s <= plan.duration + 1.6
    hold_t = next(e.t_ns for e in result.events if e.kind == "hold")
    release_t = next(e.t_ns for e in result.events if e.kind == "release")
    # standing still in the middle of the hold
    q_mid = [q for t, _, q in observer.commands if hold_t + 4e8 < t < release_t - 1e8]
    assert q_mid and np.max(np.abs(np.diff(np.array(q_mid), axis=0))) < 1e-6


def test_held_arms_move_off_from_their_standstill_on_a_fresh_plan(sim_cell, cross_and_plan, worker):
    """Held at a standstill off the plan's knots (what the replanner does for a moving obstacle
    in the way), the arms need not wait for their old way to clear: the game solved from where
    they stand, at rest, is taken in place of the hold, without a jump, and they reach the
    goals. Asked for while they still move, there is none (no standstill to start from)."""
    problem, plan = cross_and_plan
    observer = Observer()
    executor = Executor(sim_cell[1], problem.robot.limits, ExecutorConfig(), observer=observer)
    replanner = Replanner(executor, problem, problem.robot.limits, 500.0, worker=worker)
    outcomes = []
    result = execute_with(sim_cell[1], plan, [
        (0.8, lambda: outcomes.append(replanner.from_standstill("test: not held"))),
        (1.5, lambda: executor.hold("test: obstacle ahead")),
        (2.3, lambda: outcomes.append(replanner.from_standstill("test: the way ahead is blocked")))],
        observer, executor=executor)
    assert outcomes[0] is None  # moving: no standstill to start from
    outcome = outcomes[1]
    assert outcome is not None and outcome.verdict == "spliced", outcome
    assert "from the standstill" in outcome.detail
    assert result.succeeded, result.reason
    assert result.splices == 1 and result.splices_refused == 0
    kinds = [e.kind for e in result.events]
    assert kinds.index("hold") < kinds.index("splice") < kinds.index("release") < kinds.index("finish")
    assert "abort" not in kinds and "cancel" not in kinds
    splice_t = next(e.t_ns for e in result.events if e.kind == "splice")
    # standing before, moving within half a second after: no jump anywhere in the commands
    t = np.array([c[0] for c in observer.commands])
    q = np.array([c[2] for c in observer.commands])
    standing = q[(t > splice_t - 4e8) & (t < splice_t)]
    assert len(standing) and np.max(np.abs(standing - standing[0])) < 1e-9
    after = q[(t > splice_t) & (t < splice_t + 5e8)]
    assert np.max(np.abs(after - standing[0])) > 1e-3
    step = np.max(np.abs(np.diff(q, axis=0)), axis=(1, 2))
    v_max = float(np.max(problem.robot.limits.velocity))
    assert np.max(step) <= v_max * 2 * 0.002  # at most two ticks at the velocity limit
    for i, arm in enumerate(plan.arm_names):
        assert np.max(np.abs(np.array(observer.states[arm][-1][1]) - problem.arms[i].goal)) <= 0.01
