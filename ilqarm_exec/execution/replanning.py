"""Replanning while moving (issue 16): world updates -> a re-solve from the running plan -> a
splice the executor swaps in without a jump, or a synchronized stop when the update makes the
running plan unsafe.

One ``Replanner`` per execution, fed from any thread but the control loop (a Zenoh queryable,
a test). ``submit(update)``:

1. applies the update to its world (``planner.updates``; a bad one is refused, nothing changes).
   The planning world is that world now: obstacles with a velocity advanced to now and swept
   over the prediction window (``prediction_s``, 0.6 s: every place they can be in that time);
2. an update of obstacles alone that the rest of the running plan clears changes nothing;
3. reads where the executor is on the plan clock and picks the splice knot: the first one the
   executor will not have reached when the solve and the stream's preparation are done
   (``planner.replan.earliest_splice_knot`` with the expected time: the slowest of the last
   re-solves, a first guess before any);
4. checks what the arms will still do before that knot (``planner.replan.ahead_report``, moving
   obstacles followed moment by moment): not clear -> every arm holds on its path (a moving
   obstacle: ``Executor.hold``, the plan clock paused, released when the way is clear) or, when
   even the braking distance is not clear, stops (``Executor.cancel``) -- unless only a moving
   obstacle makes it unsafe and going on keeps the arms farther from it than standing would
   (``_going_on_is_safer``: it does not stop for them); then the plan goes on, re-solved. Held
   arms stand off their plan's knots, where no splice can start: each check then solves the
   game from where they stand, at rest (``planner.replan.standing_plan``, ``from_standstill``),
   and the executor takes that motion in place of the hold (``PreparedSplice.restart_s``);
   nothing else moves them on (``_while_held``);
5. re-solves in a worker process (``solve_worker.SolveWorker``: the planner's numba kernels
   hold the GIL for milliseconds at a time, which would delay the 500 Hz loop in this
   process), warm-started from the running plan;
6. a valid tail: the spliced plan is Ruckig-checked and its stream computed here
   (``splicing.prepare_splice``, short Ruckig calls that let the loop in; over the jerk limit:
   solved again with a longer tail while there is time) and offered to the loop, which swaps it
   in if still in time. A failed, late or invalid re-solve keeps the running plan, unless its
   remainder is unsafe in the new world: then every arm stops.

``start_online()`` adds the receding horizon for moving obstacles: every 0.1 s (``check``) the
next 0.6 s of the running plan (the prediction window; with static obstacles only, all of
it) is checked against the planning world of that moment, and the rest of it against where the
moving spheres are predicted to go (``_clear_ahead``; an update of obstacles is checked so too),
and re-solved (steps 3-6) when it is no longer clear; only what is not clear in the window
holds or stops the arms. Between updates the
obstacles are predicted at their last velocity; the window covers the time to the next check
and a stop. A re-solve follows moving spheres in time (the game's collision model places them
at each knot's time) and keeps clear of the volumes moving boxes and cylinders sweep over the
window; when none can take over, a moving obstacle in the way holds every arm on its path.

The outcome says which (``ReplanOutcome.verdict``) and what it cost; every step is an executor
event too (``update``, ``resolve``, ``splice`` / ``splice_refused``), so recordings show them.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.cell_models import CellModels
from planner.fields import ProblemError
from planner.plan import Plan
from planner.problem import Problem
from planner.replan import ReplanOptions, ahead_report, earliest_splice_knot, standing_plan
from planner.states import GOAL_DWELL_S
from planner.updates import WorldUpdate, advanced, apply_update, parse_update, swept

from .check import PlanRejected
from .executor import Executor
from .solve_worker import SolveWorker, WorkerError
from .splicing import PreparedSplice, prepare_splice

STRETCHES = (1.0, 1.25, 1.6)  # tail horizons tried while the executor refuses the tail's jerk
FIRST_SOLVE_GUESS_S = 0.25  # s: the expected solve + preparation time before any was measured
# (a re-solve takes 10-40 ms and its stream 30-35 ms on a quiet machine; with the control loop,
# the simulated cell and the recorder on the same two cores a first one was seen at 116 + ~40 ms,
# late for 0.15 s: the running plan went on, unspliced)
EXPECTED_MARGIN = 1.25  # the slowest recent re-solve times this is what the next one is expected to take
PREPARE_GUESS_S = 0.05  # s: a tail's stream takes about this long to prepare after its solve
MIN_SOLVE_S = 0.05  # s: a re-solve gets at least this long
SPLICE_WAIT_S = 1.0  # s: how long to wait for the loop to take an offered splice
PREDICTION_S = 0.6  # s: moving obstacles are kept clear of where they can be within this
# m: the window is judged with this much more clearance from moving obstacles, so that one coming
# closer is acted on (re-solve, hold) while the plan just ahead is still clear
WINDOW_MARGIN = 0.04
FAR_SUBSTEPS = 2  # moments per step the rest of the plan is looked at (a trigger for re-solves, not a verdict)
FAR_PATH_TOLERANCE = 0.002  # m (m/s): a sphere this close to the path last found clear is on that path
ONLINE_PERIOD_S = 0.1  # s between two online checks (10 Hz)
HOLD_KNOTS = 3  # the plan the arms still cover while a hold ramps the clock down (0.3 s at dt 0.1)
MAX_HOLD_S = 30.0  # s: a hold longer than this becomes the synchronized stop
STANDSTILL_SOLVE_S = 0.5  # s: a motion from a standstill is looked for this long at a time
HOLD_LOOK_S = 2.0  # s: held arms stand this long at least (a moving obstacle is weighed against that)
STANDSTILL_KNOT = 2  # a motion from a standstill: its tail starts at this knot of a standing plan
START_WAIT_S = 2.0  # s: an update that comes while the motion is being started waits this long
WORKER_WAIT_S = 30.0  # s: an update that comes while the re-solve worker loads its kernels waits this long


@dataclass
class ReplanOutcome:
    """What one update led to."""

    verdict: str  # spliced | kept (running plan continues) | stopped | refused (bad update) | late
    detail: str
    knot: int | None = None
    solve_time_s: float = 0.0
    prepare_time_s: float = 0.0
    iterations: int = 0
    resolve: dict[str, Any] = field(default_factory=dict)
    bad_field: str = ""  # refused: the field of the update at fault

    def to_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "detail": self.detail, "knot": self.knot,
                "solve_time_s": round(self.solve_time_s, 6), "prepare_time_s": round(self.prepare_time_s, 6),
                "iterations": self.iterations, "resolve": self.resolve}


def _plan_moving(progress) -> bool:
    """Whether the executor's ``progress()`` is a plan in motion (what a re-solve can splice into)."""
    return bool(progress[0]) and progress[3] is not None and progress[1] == "plan"


class Replanner:
    """World updates for one execution on ``executor`` (module doc)."""

    def __init__(self, executor: Executor, world: Problem, limits, rate_hz: float,
                 options: ReplanOptions | None = None, worker: SolveWorker | None = None,
                 prediction_s: float = PREDICTION_S):
        self.executor, self.limits, self.rate_hz = executor, limits, rate_hz
        self.options = options or ReplanOptions()
        self.worker = worker or SolveWorker()
        self._own_worker = worker is None
        self._lock = threading.Lock()  # one update at a time
        self.recent_s: list[float] = []  # solve + preparation times of the last re-solves
        self.outcomes: list[ReplanOutcome] = []
        self.prediction_s = prediction_s
        self.models = CellModels()  # the checks' collision models, kept (they run 10 times a second)
        self._set_world(world)
        try:
            self.worker.prepare(world)  # its re-solves' models, built before the first update
        except WorkerError:
            pass  # (a worker that ended shows at the first re-solve, which then keeps the plan)
        self._online: threading.Thread | None = None
        self._closed = threading.Event()
        self.checks = 0  # online checks made
        self._plan_time = 0.0  # of the step being acted on
        self._held_since: float | None = None  # monotonic time the arms were held (moving obstacle)
        self._standstill_failure = ""  # why the last motion from a standstill was not found
        self._far_clear: tuple | None = None  # (plan, monotonic time, sphere paths) last found clear far ahead

    def _moving(self) -> bool:
        """Some obstacle of the world moves (then the checks follow it in time)."""
        return any(o.moves for o in self.world.obstacles)

    def _set_world(self, world: Problem) -> None:
        self.world, self.world_t = world, time.monotonic()  # obstacle positions as of world_t

    def world_now(self) -> Problem:
        """The world now: moving obstacles advanced to now at their velocities (the checks of
        the running plan follow them on from there, moment by moment)."""
        return advanced(self.world, time.monotonic() - self.world_t)

    def close(self) -> None:
        self._closed.set()
        if self._online is not None:
            self._online.join(2.0)
        if self._own_worker:
            self.worker.close()

    def start_online(self, period_s: float = ONLINE_PERIOD_S) -> None:
        """Check the running plan against the predicted world every ``period_s`` (moving
        obstacles), re-solving when it is no longer clear (``check``)."""
        def loop():
            while not self._closed.wait(period_s):
                streaming, phase, _, _ = self.executor.progress()
                moving = self._moving()
                if streaming and phase == "plan" and (moving or self._held_since is not None):
                    try:
                        self.check()  # (static obstacles: every update was checked when it came)
                    except Exception as exc:  # noqa: BLE001 - told, and the checks go on
                        self._event("resolve", f"online check failed: {type(exc).__name__}: {exc}")
        self._online = threading.Thread(target=loop, name="ilqarm-replan-online", daemon=True)
        self._online.start()

    def check(self) -> ReplanOutcome | None:
        """One online step: the rest of the running plan against the predicted world; a
        re-solve (or a stop) when it is not clear. None when it is clear or nothing moves."""
        with self._lock:
            self.checks += 1
            progress = self.executor.progress()
            if not _plan_moving(progress):
                return None
            world = self.world_now()
            running, plan_time = progress[3], progress[2]
            now_knot = min(int(plan_time / running.dt), running.steps - 1)
            if self._clear_ahead(running, world, plan_time, now_knot).collision_free:
                if self._held_since is None:
                    return None
                outcome = self._release("the way ahead is clear again")
            else:
                outcome = self._act(world, progress, "predicted obstacles ahead", obstacles_only=False)
            repeated = outcome.verdict == "held" and self.outcomes and self.outcomes[-1].verdict == "held"
            if not repeated:  # (a hold is told once, not at every check while it lasts)
                self.outcomes.append(outcome)
                self._event("resolve", f"{outcome.verdict}: {outcome.detail}")
            return outcome

    def expected_s(self) -> float:
        """The time a re-solve and its stream are expected to take: the slowest of the last
        five, with ``EXPECTED_MARGIN`` (a splice late by milliseconds is lost)."""
        return EXPECTED_MARGIN * max(self.recent_s[-5:]) if self.recent_s else FIRST_SOLVE_GUESS_S

    def _event(self, kind: str, detail: str) -> None:
        self.executor.record_event(kind, detail)  # into the result and the recording

    def submit(self, data: dict | WorldUpdate) -> ReplanOutcome:
        """Apply an update (a decoded JSON object or a parsed ``WorldUpdate``) and act on it.
        Its obstacles are where they were when it arrived (it may wait for a re-solve)."""
        arrived = time.monotonic()
        if not self.worker.ready:
            # started with the motion: an early update waits for it (not holding the lock: the
            # online checks go on), so that the splice knot is chosen where the arms are then
            try:
                self.worker.wait_ready(WORKER_WAIT_S)
            except (TimeoutError, WorkerError):
                pass  # the re-solve reports it (and keeps the running plan, or stops if unsafe)
        with self._lock:
            outcome = self._submit(data, arrived)
            self.outcomes.append(outcome)
            self._event("resolve", f"{outcome.verdict}: {outcome.detail}")
            return outcome

    def _submit(self, data, arrived: float) -> ReplanOutcome:
        try:
            update = data if isinstance(data, WorldUpdate) else parse_update(data, self.world)
            # the others moved on until the update arrived; the update's own as of its arrival
            world = apply_update(advanced(self.world, arrived - self.world_t), update)
        except ProblemError as exc:
            return ReplanOutcome("refused", str(exc), bad_field=exc.field)
        self._event("update", update.describe())
        self.world, self.world_t = world, arrived  # the world changed, whatever becomes of the plan
        deadline = time.monotonic() + START_WAIT_S  # an update racing the motion's start waits for it
        while not (progress := self.executor.progress())[0] and time.monotonic() < deadline:
            time.sleep(0.01)
        if not _plan_moving(progress):
            return ReplanOutcome("kept", f"no motion in progress ({progress[1] or 'idle'}): world updated")
        what, obstacles_only = update.describe(), not update.goals and not update.remove
        outcome = self._act(self.world_now(), progress, what, obstacles_only)
        if outcome.verdict == "late":
            # Too late for the splice knot the expected time chose (the first re-solve of an
            # execution has only a guess; a loaded machine): once more, from the knot the
            # measured time gives, so that the update is not lost while the plan still runs.
            progress = self.executor.progress()
            if _plan_moving(progress):
                self._event("resolve", f"late: {outcome.detail}; once more from a later knot")
                outcome = self._act(self.world_now(), progress, what, obstacles_only)
        return outcome

    def _act(self, world: Problem, progress, what: str, obstacles_only: bool) -> ReplanOutcome:
        """Re-solve in ``world`` (as it is now; the tail keeps clear of the volumes its moving
        obstacles sweep over the prediction window) from where the executor is, and splice."""
        _, _, plan_time, running = progress
        self._plan_time = plan_time
        started = time.perf_counter()
        knot = earliest_splice_knot(running, plan_time, self.expected_s())
        now_knot = min(int(plan_time / running.dt), running.steps - 1)
        if knot is None:
            return self._unsafe_or_keep(running, world, now_knot, None,
                                        f"the plan ends within {self.expected_s():.2f} s: no time to splice")
        if obstacles_only:  # keep a plan that clears them
            ahead = self._clear_ahead(running, world, plan_time, now_knot)
            if ahead.collision_free:
                if self._held_since is not None:
                    return self._release("the way ahead is clear again")
                return ReplanOutcome("kept", f"the running plan clears the new obstacles "
                                             f"(minimum distance {ahead.min_distance:.3f} m)", None)
        if self._held_since is not None:
            return self._while_held(world, running, what)
        ahead = ahead_report(running, world, plan_time, now_knot, knot, models=self.models)
        if not ahead.collision_free:
            why = (f"the running plan is unsafe before any splice could take over: "
                   f"{'; '.join(ahead.issues) or 'collision'}")
            going_on = self._going_on_is_safer(running, world, now_knot, knot, ahead)
            if going_on is None:
                return self._stop(why, knot, running, world, now_knot)
            self._event("resolve", f"{why}; going on, re-solving: {going_on}")
        prepared, rejected = None, None
        for stretch in STRETCHES:  # a tail over the jerk limit is solved again, slower
            # no longer than there is time for before the splice knot: a later result is no use
            # (and meanwhile no check and no update is looked at: a slow machine must not blind
            # the replanner for seconds while an obstacle comes)
            left = (knot - 1) * running.dt - self.executor.progress()[2] - PREPARE_GUESS_S
            try:
                # the tail starts at the splice knot: moving spheres where they will be then (the
                # game follows them in time), moving boxes / cylinders swept over the window
                lead = max(0.0, knot * running.dt - plan_time)
                tail_world = swept(advanced(world, lead), self.prediction_s, kinds=("box", "cylinder"))
                splice = self._solve(running, tail_world, knot, stretch, max(MIN_SOLVE_S, left))
            except ProblemError as exc:
                if ".goal" in exc.field:  # a goal inside where an obstacle may be: not yet
                    return self._unsafe_or_keep(running, world, now_knot, knot, f"no re-solve: {exc}")
                return self._stop(f"the arms at the splice would touch: {exc}", knot, running, world, now_knot)
            except TimeoutError:
                return self._unsafe_or_keep(running, world, now_knot, knot, "the re-solve timed out")
            except WorkerError as exc:
                return self._unsafe_or_keep(running, world, now_knot, knot, f"no re-solve: {exc}")
            solve_s = time.perf_counter() - started
            info = splice.summary()
            if not splice.success:
                return self._unsafe_or_keep(running, world, now_knot, knot,
                                            f"the re-solve failed: {splice.tail.message}", solve_s, info)
            t_prep = time.perf_counter()
            try:
                streamed = self.executor.streamed()  # (prepare_splice checks it shares the knots)
                prepared = self._prepare(splice, knot, stretch, what,
                                         running=streamed[1:] if streamed is not None else None)
                break
            except PlanRejected as exc:
                rejected = exc
            except ValueError as exc:  # a stream Ruckig cannot compute (the final approach)
                return self._unsafe_or_keep(running, world, now_knot, knot,
                                            f"the spliced plan's stream could not be computed: {exc}",
                                            time.perf_counter() - started, info)
            if self.executor.progress()[2] + self.expected_s() > (knot - 1) * running.dt:
                break  # no time for another try before the splice knot
        if prepared is None:
            return self._unsafe_or_keep(running, world, now_knot, knot,
                                        f"the spliced plan violates the limits: {rejected.report.summary()}",
                                        solve_s, info)
        prepare_s = time.perf_counter() - t_prep
        if self._offer(prepared, started) != "spliced":
            return self._unsafe_or_keep(running, world, now_knot, knot, f"splice {prepared.verdict}",
                                        solve_s, info, verdict="late")
        return ReplanOutcome("spliced", f"at knot {knot}: {what}", knot, solve_s, prepare_s,
                             splice.iterations, info)

    def _while_held(self, world: Problem, running: Plan, what: str) -> ReplanOutcome:
        """Held (the plan clock ramping down or standing): a splice into the running plan would
        be solved for a clock that runs on from here, and the arms would get to it later, where
        the moving obstacle has gone on to. So the way on is a motion from the standstill once
        the arms stand (``_from_standstill``), or the release when the way clears; meanwhile
        the hold goes on, for at most ``MAX_HOLD_S`` (then the synchronized stop)."""
        held_s = time.monotonic() - self._held_since
        if held_s > MAX_HOLD_S:
            return self._stop(f"{what}: held {held_s:.1f} s, the way ahead still blocked", None)
        outcome = self._from_standstill(world, running, what)
        if outcome is not None:
            return outcome
        return ReplanOutcome("held", f"{what}; every arm holds on its path"
                                     f"{f' ({self._standstill_failure})' if self._standstill_failure else ''}")

    def from_standstill(self, what: str) -> ReplanOutcome | None:
        """``_from_standstill`` in the world as it is now, for whoever holds the arms (the online
        checks do it themselves when they held them)."""
        with self._lock:
            progress = self.executor.progress()
            if not _plan_moving(progress):
                return None
            outcome = self._from_standstill(self.world_now(), progress[3], what)
            if outcome is not None:
                self.outcomes.append(outcome)
                self._event("resolve", f"{outcome.verdict}: {outcome.detail}")
            return outcome

    def _from_standstill(self, world: Problem, running: Plan, what: str) -> ReplanOutcome | None:
        """Held at a standstill (``Executor.standstill``): the game solved from where the arms
        stand, at rest, in the world as it will be (a fresh motion to the goals, not a splice
        into the running plan, whose way ahead is what is blocked), taken by the loop in place
        of the hold. None when the arms are not standing yet or no such motion was found (the
        hold goes on, or the usual re-solve); what failed is told once."""
        standstill = self.executor.standstill()
        if standstill is None:
            return None
        plan_time, q = standstill
        started = time.perf_counter()
        now_knot = min(int(plan_time / running.dt), running.steps - 1)
        standing = standing_plan(running, q, STANDSTILL_KNOT + max(1, running.steps - now_knot))
        restart_s = (STANDSTILL_KNOT - 1) * running.dt - 2.0 / self.rate_hz  # still standing there
        # the tail starts at the standing plan's knot: a segment after the restart, which comes
        # when the solve and its stream are done
        lead = self.expected_s() + STANDSTILL_KNOT * running.dt - restart_s
        tail_world = swept(advanced(world, lead), self.prediction_s, kinds=("box", "cylinder"))
        failure = ""
        for stretch in STRETCHES:  # a tail over the jerk limit is solved again, slower
            try:  # briefly: the checks wait meanwhile, and the next one tries again in the world as it is then
                splice = self._solve(standing, tail_world, STANDSTILL_KNOT, stretch, STANDSTILL_SOLVE_S)
            except (ProblemError, TimeoutError, WorkerError) as exc:
                failure = f"{type(exc).__name__}: {exc}"
                break
            solve_s = time.perf_counter() - started
            if not splice.success:
                failure = f"the re-solve failed: {splice.tail.message}"
                break
            t_prep = time.perf_counter()
            try:
                prepared = self._prepare(splice, STANDSTILL_KNOT, stretch, what)
            except PlanRejected as exc:
                failure = f"the motion violates the limits: {exc.report.summary()}"
                continue
            except ValueError as exc:
                failure = f"the motion's stream could not be computed: {exc}"
                break
            prepared.restart_s = restart_s
            if self._offer(prepared, started) != "spliced":
                failure = f"not taken: {prepared.verdict}"
                break
            since = self._held_since
            self._held_since, self._standstill_failure = None, ""
            held = f"held {time.monotonic() - since:.2f} s" if since is not None else "held"
            return ReplanOutcome("spliced", f"from the standstill ({held}): {what}",
                                 STANDSTILL_KNOT, solve_s, time.perf_counter() - t_prep,
                                 splice.iterations, splice.summary())
        if failure != self._standstill_failure:  # (told once while it stays the same)
            self._standstill_failure = failure
            self._event("resolve", f"no motion from the standstill: {failure}")
        return None

    def _solve(self, running: Plan, tail_world: Problem, knot: int, stretch: float, limit_s: float):
        """The worker's re-solve from ``running`` at ``knot`` with the tail stretched by
        ``stretch``, in at most ``limit_s`` (or the options' own time limit, if shorter)."""
        planner = dataclasses.replace(self.options.planner, time_limit=min(self.options.planner.time_limit, limit_s))
        options = dataclasses.replace(self.options, stretch=stretch, planner=planner)
        return self.worker.solve(running, tail_world, knot, options, timeout=max(2.0, 4 * planner.time_limit))

    def _prepare(self, splice, knot: int, stretch: float, what: str, running=None) -> PreparedSplice:
        """``prepare_splice`` of a re-solve (PlanRejected / ValueError as there), its detail
        naming the update, the solve and the tail's stretch."""
        return prepare_splice(splice.plan, knot, self.limits, self.rate_hz,
                              f"{what}: {splice.iterations} iterations, "
                              f"{splice.solve_time_s * 1e3:.1f} ms ({splice.tail.route}"
                              f"{f', tail x{stretch:g}' if stretch > 1 else ''})", running=running)

    def _offer(self, prepared: PreparedSplice, started: float) -> str:
        """Hand a prepared splice to the loop (the time since ``started`` counts as a re-solve's)
        and wait for its verdict; a spliced plan goes to the observer."""
        self.recent_s.append(time.perf_counter() - started)
        self.executor.offer_splice(prepared)
        if not prepared.taken.wait(SPLICE_WAIT_S):
            prepared.settle("not taken")
        if prepared.verdict == "spliced":
            self.executor.record_spliced_plan(prepared.plan)
        return prepared.verdict

    def _window(self, running: Plan, world: Problem, plan_time: float, now_knot: int,
                margin: float = WINDOW_MARGIN):
        """The running plan from ``now_knot`` over the prediction window (or to its end with
        static obstacles only: they stay where they are) checked in ``world`` (the moving
        obstacles at ``margin`` more clearance: ``WINDOW_MARGIN`` to act early, 0 to judge
        whether the plan is unsafe). Later knots are checked again by the next checks, against
        where the obstacles can be then."""
        moving = self._moving()
        end = self._window_end(running, now_knot) if moving else running.steps
        standing = self.prediction_s if self._held_since is not None and moving else None
        report = ahead_report(running, world, plan_time, now_knot, end, margin, standing_s=standing,
                              models=self.models)
        if moving and end == running.steps and report.collision_free:  # then the arms stay there
            at_goal = ahead_report(running, world, plan_time, running.steps - 1, running.steps, margin,
                                   standing_s=GOAL_DWELL_S, models=self.models)
            if not at_goal.collision_free:
                return at_goal
        return report

    def _window_end(self, running: Plan, now_knot: int) -> int:
        """The knot the prediction window ends at (at most the plan's last)."""
        return min(running.steps, now_knot + max(1, math.ceil(self.prediction_s / running.dt)))

    def _clear_ahead(self, running: Plan, world: Problem, plan_time: float, now_knot: int):
        """``_window``, and then the rest of the running plan against where the moving spheres
        are predicted to go (at the clearance): a conflict seen seconds ahead is re-solved while
        the game still has room to go around, not when it has come into the window. (Only the
        window's verdict holds or stops arms: a far prediction is not yet a danger. Moving boxes
        and cylinders: the window only, a re-solve keeps clear of their sweep over it.)"""
        near = self._window(running, world, plan_time, now_knot)
        end = self._window_end(running, now_knot)
        spheres = tuple(o for o in world.obstacles if o.moves and o.type == "sphere")
        if not near.collision_free or not spheres or end >= running.steps:
            return near
        # The same plan against the same predicted paths, found clear before: clear (it looked
        # from an earlier moment on). Updates of a sphere on its predicted path come 10-30 times
        # a second, and the look costs milliseconds of this process's GIL, the control loop's.
        now = time.monotonic()
        paths = np.array([np.concatenate([o.center, o.velocity, [o.radius]]) for o in spheres])
        last = self._far_clear
        if last is not None and last[0] is running and last[2].shape == paths.shape:
            predicted = last[2].copy()
            predicted[:, :3] += predicted[:, 3:6] * (now - last[1])
            if np.max(np.abs(predicted - paths)) <= FAR_PATH_TOLERANCE:
                return near
        far = ahead_report(running, dataclasses.replace(world, obstacles=spheres, warnings=()), plan_time,
                           end, running.steps, substeps=FAR_SUBSTEPS, models=self.models, moving_only=True)
        self._far_clear = (running, now, paths) if far.collision_free else None
        return far

    def _going_on_is_safer(self, running: Plan, world: Problem, now_knot: int, end_knot: int,
                           ahead) -> str | None:
        """When only moving obstacles make the running plan unsafe up to ``end_knot``: whether
        going on along it keeps the arms farther from them than holding would (the arms stand
        where the clock ramps them down, and a moving obstacle does not stop for them: a plan
        solved around it and a few millimetres short of the clearance is safer than arms
        standing in its way). A description of both distances when going on is, else None."""
        if not self._moving() or any(not i.startswith("moving obstacle") for i in ahead.issues):
            return None
        moving = dataclasses.replace(world, obstacles=tuple(o for o in world.obstacles if o.moves), warnings=())
        go = ahead_report(running, moving, self._plan_time, now_knot, end_knot, models=self.models,
                          moving_only=True).min_distance
        last = min(running.steps, now_knot + HOLD_KNOTS)
        hold = min(ahead_report(running, moving, self._plan_time, k, k + 1, standing_s=HOLD_LOOK_S,
                                models=self.models, moving_only=True).min_distance
                   for k in range(now_knot, last))
        if go > 0.0 and go >= hold:
            return f"{go * 1e3:.1f} mm from it going on, {hold * 1e3:.1f} mm holding"
        return None

    def _stop(self, why: str, knot: int | None, running: Plan | None = None, world: Problem | None = None,
              now_knot: int = 0) -> ReplanOutcome:
        """Hold every arm on its path (the plan clock paused: resumable) when a moving obstacle is
        in the way and what the arms cover while the clock ramps down is clear, for at most
        ``MAX_HOLD_S`` (``_while_held``); else the synchronized stop (the execution ends)."""
        if self._moving() and running is not None and self._held_since is None:
            brake = ahead_report(running, world, self._plan_time, now_knot,
                                 min(running.steps, now_knot + HOLD_KNOTS), models=self.models)
            if brake.collision_free:
                self._held_since = time.monotonic()
                self.executor.hold(f"moving obstacle ahead: {why}")
                return ReplanOutcome("held", f"{why}; every arm holds on its path", knot)
        self.executor.cancel(f"world update: {why}")
        return ReplanOutcome("stopped", why, knot)

    def _release(self, why: str) -> ReplanOutcome:
        held = time.monotonic() - self._held_since
        self._held_since = None
        self.executor.release()
        return ReplanOutcome("released", f"{why}: held {held:.2f} s")

    def _unsafe_or_keep(self, running: Plan, world: Problem, now_knot: int, knot: int | None,
                        why: str, solve_s: float = 0.0, info: dict | None = None,
                        verdict: str = "kept") -> ReplanOutcome:
        """No splice: keep the running plan if what remains of it is clear in the new world,
        else stop every arm."""
        # unsafe is closer than the clearance: a plan that only comes within the margin goes on
        # (holding it would stand the arms where the obstacle is coming, off the way the plan avoids it by)
        rest = self._window(running, world, self._plan_time, now_knot, margin=0.0) \
            if now_knot < running.steps else None
        if rest is not None and not rest.collision_free:
            end = self._window_end(running, now_knot)
            going_on = self._going_on_is_safer(running, world, now_knot, end, rest)
            if going_on is not None:
                return ReplanOutcome(verdict, f"{why}; the running plan continues, closer than the clearance "
                                              f"to a moving obstacle: {going_on}", knot, solve_s, resolve=info or {})
            outcome = self._stop(f"{why}, and the running plan is unsafe in the new world: "
                                 f"{'; '.join(rest.issues) or 'collision'}", knot, running, world, now_knot)
            outcome.solve_time_s, outcome.resolve = solve_s, info or {}
            return outcome
        return ReplanOutcome(verdict, f"{why}; the running plan continues", knot, solve_s,
                             resolve=info or {})
