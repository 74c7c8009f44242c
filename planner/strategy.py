"""The planning strategy: the ILQ game first, a sampling-based path when the game gets stuck.

Stages, in one time budget (``StrategyOptions.time_limit``):

1. ``ilq:straight`` / ``ilq:retract`` -- the ILQ game from its default initializations
   (``PlannerOptions.initializations``) in turn, each with at most ``game_iterations``
   iterations, all within ``game_time_share`` of the time limit. Most instances end here.
   The game is the pure game's but for its line search (``adaptive_step``: each starts at
   twice the step the last one kept, fewer rejected trials) and where it may stop (below).
2. ``ilq:rrt-warm`` -- when the game has not reached a validated plan: a collision-free path
   from RRT-Connect over the stacked joint space (``planner.motion.sampling``, seeded per problem,
   shortcut), timed onto the problem's knots (one rest-to-rest profile along the path, fitted to
   constant accelerations: ``timing.retime_smooth``), and its controls are the game's initial
   strategy, refined for ``warm_iterations`` iterations. The game keeps the path's homotopy
   class (which side of each obstacle and of each other the arms pass) and shortens and smooths
   it. Sampling paths with different seeds (so possibly other homotopies) are tried in turn
   until one refines to a valid plan or the time limit is reached (``warm_starts``: a fixed
   number instead); every second one samples the whole joint range rather than a box around
   start and goal, for motions that must swing a joint the long way round.
3. ``rrt-smoothed`` / ``rrt-polyline`` -- when the refinement does not validate either: the
   sampling path itself, timed within the limits -- smoothly (``rrt-smoothed``) when that
   motion validates, else rest-to-rest along every segment (``rrt-polyline``, exactly the
   polyline the edge checks proved clear).

Shortening (``StrategyOptions.shorten``, on by default): every game of a problem that starts at
rest gets ``ILQGameSolver.refine`` = its converged trajectory shrunk toward every arm's straight
line as far as the validator allows (``planner.shorten``: one constant affine map per arm, so
the motion stays one double-integrator motion with the same start and goal), validated in the
trajectory's place; ``validation['shortened']`` says by how much. The game's detours are wider
than they need to be (its control cost hardly sees a broad one); a re-solve from a moving
start is not shortened (the map would change the start velocity), nor is a sampling path
itself (stage 3: already shortcut). The game need not converge first (``shorten_step``): the
first knot-feasible iterate whose step is below 1 rad is shortened and validated, and the game
ends there if that plan is within ``shorten_step_excess`` (5 %) of the straight lines (an
iterate within them that no shrink improves, if it validates as it is); else it iterates on
to convergence as before. Most games find a collision-free shape in two or three
iterations and spend the rest narrowing the detour, which the shortening does in one pass
(BENCHMARKS.md, "Planning time: shortening before convergence").

Horizon: a sampling path that does not fit in the problem's horizon within the velocity and
acceleration limits is timed at its own, longer duration (whole steps of the problem's dt) and
refined by a game over that longer horizon. Plans of any length at the problem's dt are accepted
by the validator, the benchmark's ``judge`` and the executor (a plan's duration is its number of
steps times dt), so this only makes such plans longer than ``problem.horizon``; the plan's
``validation['strategy']`` says so (``horizon_s``).

Every plan leaving ``plan()`` has been validated by the same ``CellValidator`` settings
(``PlannerOptions``: 1 cm clearance, limits, goal, rest); ``Plan.route`` names the stage that
produced it and ``validation['strategy']`` lists every stage that ran (route, iterations,
seconds, verdict). Nothing is random apart from the per-problem seeded sampling, so the same
problem and options give the same plan.

A moving start (``ArmSpec.start_velocity``, a re-solve from a running plan): the sampling
paths start at rest, so their controls get ``solver.drift_correction`` added before the game
refines them, and a sampling path is never the plan itself (stage 3 is skipped).

Hook into the solver: the stages reuse one ``ILQGameSolver`` per horizon and set its public
``options`` (``max_iterations``, ``time_limit``, ``initializations``, ``refine_step``,
``adaptive_step``) and ``refine`` before each ``solve``; the solver's defaults are the paper's
game.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property

import numpy as np

from .motion.checker import MotionChecker, Outcome, finish_plan
from .motion.sampling import SampledPath, SamplingSettings, sample_path
from .motion.timing import TimedPath, retime_smooth, retime_stop
from .plan import Plan, path_length
from .problem import Problem
from .shorten import shorten, worth_shortening
from .solver import ILQGameSolver, IterationRecord, PlannerOptions, drift_correction

ROUTES = ("ilq:straight", "ilq:retract", "ilq:rrt-warm", "rrt-smoothed", "rrt-polyline")


@dataclass(frozen=True)
class StrategyOptions:
    game: PlannerOptions = field(default_factory=PlannerOptions)  # weights, tolerances, validation
    game_iterations: int = 50  # stage 1, per default initialization
    game_time_share: float = 0.5  # stage 1 ends by this share of time_limit (room for sampling)
    warm_iterations: int = 60  # stage 2, per sampling path (0: no refinement, stage 3 directly)
    # Sampling paths tried (seeds 0, 1, ...); None: until the time limit. Every other one
    # samples the whole joint range instead of ``sampling.padding`` around start and goal.
    warm_starts: int | None = None
    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    time_limit: float = 120.0  # s, all stages together (set-up included)
    guide: bool = True  # grow the sampling trees along the game's failed trajectories first
    shorten: bool = True  # shrink a valid plan's detours toward the straight line (planner.shorten)
    # With ``shorten``: shorten (and validate) the first knot-feasible iterate of the game whose
    # step is below this (rad), before the game converges (``PlannerOptions.refine_step``), and
    # end the game there if the result is within ``shorten_step_excess`` of the straight lines;
    # None: converged iterates only.
    shorten_step: float | None = 1.0
    shorten_step_excess: float = 0.05
    adaptive_step: bool = True  # the game's line search starts near the last kept step (PlannerOptions)


@dataclass
class StageRecord:
    """What one stage did (``Plan.validation['strategy']['stages']``)."""

    route: str
    iterations: int
    seconds: float
    valid: bool
    message: str
    horizon_s: float
    path: dict | None = None  # the sampling path's summary (stages 2 and 3)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["seconds"] = round(self.seconds, 4)
        return out


class _IterationCounter:
    """Forwards solver iterations with numbers that keep counting across stages."""

    def __init__(self, callback: Callable[[IterationRecord], None] | None):
        self.callback, self.offset = callback, 0

    def __call__(self, record: IterationRecord) -> None:
        if self.callback is not None:
            self.callback(replace(record, iteration=record.iteration + self.offset))

    def advance(self, iterations: int) -> None:
        self.offset += iterations


class StrategyPlanner:
    """One problem's stages; ``plan()`` is the usual entry point."""

    def __init__(self, problem: Problem, options: StrategyOptions | None = None,
                 on_iteration: Callable[[IterationRecord], None] | None = None):
        self.problem = problem
        self.options = options or StrategyOptions()
        self.started = time.perf_counter()
        self.counter = _IterationCounter(on_iteration)
        self.stages: list[StageRecord] = []
        self._solvers: dict[int, ILQGameSolver] = {}
        self.solver = self._solver(problem.steps)

    @cached_property
    def checker(self) -> MotionChecker:
        """The sampling stages' collision checker (built when one runs: most plans need none)."""
        return MotionChecker(self.problem, self.solver.cell,
                             margin=self.problem.clearance + self.options.sampling.margin,
                             pieces=self.options.sampling.pieces)

    # -----------------------------------------------------------------------------------------
    def remaining(self) -> float:
        return self.options.time_limit - (time.perf_counter() - self.started)

    def _solver(self, steps: int) -> ILQGameSolver:
        """The game over ``steps`` knots of the problem's dt (one solver per horizon)."""
        if steps not in self._solvers:
            p = self.problem
            problem = p if steps == p.steps else replace(p, horizon=steps * p.dt)
            solver = ILQGameSolver(problem, self.options.game)
            at_rest = not any(np.any(a.start_qd) for a in p.arms)
            if self.options.shorten and at_rest:
                solver.refine = self._shortener(solver)
            self._solvers[steps] = solver
        return self._solvers[steps]

    def _shortener(self, solver: ILQGameSolver):
        """The solver's refinement: a converged trajectory shrunk toward the straight lines
        (``planner.shorten``), validated in its place."""
        goal = np.array([a.goal for a in self.problem.arms])

        start = np.array([a.start for a in self.problem.arms])
        straight = float(np.sum(np.linalg.norm(goal - start, axis=-1)))
        early_bound = straight * (1.0 + self.options.shorten_step_excess)

        def refine(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, early: bool = False):
            def as_is():  # the trajectory itself, if it validates
                report = solver.validator.validate(q, qd, qdd)
                return ((q, qd, qdd), report, {}) if report.valid else None

            # Early (the game not converged), only a path near its straight lines ends the game:
            # an iterate's detour may be wider than the converged one, more than a shrink undoes.
            if not worth_shortening(q, goal):
                return as_is()  # nothing to shorten
            done = shorten((q, qd, qdd), goal, solver.validator,
                           **({"longest": early_bound, "fallbacks": False} if early else {}))
            if done is None and early and path_length(q) <= early_bound:
                return as_is()  # no shrink the knots allow, but short enough as it is
            if done is None:
                return None
            motion, report, record = done
            return motion, report, {"shortened": record.to_dict()}
        return refine

    def _game(self, steps: int, iterations: int, initial: np.ndarray | str, route: str | None,
              path: SampledPath | None = None, seconds: float | None = None) -> Plan:
        """Run the game with a budget of ``iterations`` (and ``seconds``, at most what is left)
        from controls or a named initialization; ``route`` None: the initialization's."""
        solver = self._solver(steps)
        named = isinstance(initial, str)
        seconds = self.remaining() if seconds is None else min(seconds, self.remaining())
        solver.options = replace(self.options.game, max_iterations=iterations,
                                 time_limit=max(seconds, 0.0),
                                 initializations=(initial,) if named else (),
                                 refine_step=self.options.shorten_step,  # (unused without refine)
                                 adaptive_step=self.options.adaptive_step)
        t0 = time.perf_counter()
        result = solver.solve(self.counter, initial=None if named else initial)
        self.counter.advance(result.iterations)
        if route is not None:
            result.route = route
        self.stages.append(StageRecord(result.route, result.iterations, time.perf_counter() - t0,
                                       result.success, result.message, steps * self.problem.dt,
                                       path.summary() if path is not None else None))
        return result

    def _timed_path(self, path: SampledPath) -> tuple[str, TimedPath] | None:
        """The sampling path timed: ('rrt-smoothed', smooth) when the smooth motion validates,
        else ('rrt-polyline', rest-to-rest per segment), None if it cannot be timed."""
        try:
            smooth = retime_smooth(self.problem, path.waypoints)
        except ValueError:
            smooth = None
        if smooth is not None and self._solver(smooth.steps).validator.validate(
                smooth.q, smooth.qd, smooth.qdd).valid:
            return "rrt-smoothed", smooth
        try:
            return "rrt-polyline", retime_stop(self.problem, path.waypoints)
        except ValueError:
            return None

    def _sampled_plan(self, path: SampledPath) -> Plan | None:
        t0 = time.perf_counter()
        timed = self._timed_path(path)
        if timed is None:
            return None
        route, tp = timed
        plan = finish_plan(self.problem, route, Outcome(tp, converged=True,
                                                        message=f"{route}: {len(path.waypoints)} waypoints"),
                           self.started, self.options.time_limit,
                           self._solver(tp.steps).validator)
        self.stages.append(StageRecord(route, 0, time.perf_counter() - t0, plan.success,
                                       plan.message, tp.steps * self.problem.dt, path.summary()))
        return plan

    # -----------------------------------------------------------------------------------------
    def plan(self) -> Plan:
        o = self.options
        attempts = []
        stage_end = self.started + o.game_time_share * o.time_limit
        for name in o.game.initializations:
            attempts.append(self._game(self.problem.steps, o.game_iterations, name, None,
                                       seconds=stage_end - time.perf_counter()))
            if attempts[-1].success or time.perf_counter() >= stage_end:
                break
        first = max(attempts, key=lambda a: (a.success, _validation_rank(a)))
        start_qd = np.array([a.start_qd for a in self.problem.arms])
        moving = bool(np.any(start_qd))
        result, fallback = first, None
        salts = range(o.warm_starts) if o.warm_starts is not None else itertools.count()
        for salt in salts:
            # A valid plan ends the search: refined, or else the first valid sampling path.
            if result.success or (fallback is not None and fallback.success) or self.remaining() <= 0:
                break
            t0 = time.perf_counter()
            settings = replace(o.sampling, time_limit=min(o.sampling.time_limit, self.remaining()),
                               padding=o.sampling.padding if salt % 2 == 0 else None)
            path = sample_path(self.problem, self.checker, salt=salt, settings=settings,
                               guides=tuple(a.q for a in attempts) if o.guide else ())
            if path is None:
                where = ("the whole joint range" if settings.padding is None
                         else f"{settings.padding:.2f} rad around start and goal")
                self.stages.append(StageRecord("rrt", 0, time.perf_counter() - t0, False,
                                               f"no sampling path within {settings.time_limit:.1f} s"
                                               f" (samples from {where}, edge margin "
                                               f"{self.checker.margin * 100:.2f} cm)",
                                               self.problem.horizon))
                continue
            try:
                warm = retime_smooth(self.problem, path.waypoints)
            except ValueError:
                warm = None
            if warm is not None and o.warm_iterations > 0 and self.remaining() > 0:
                controls = warm.qdd.reshape(warm.steps, -1)
                if moving:
                    controls = controls + drift_correction(start_qd, warm.steps, self.problem.dt)
                refined = self._game(warm.steps, o.warm_iterations, controls, "ilq:rrt-warm", path)
                if refined.success:
                    result = refined
                    break
            if not moving and (fallback is None or not fallback.success):
                fallback = self._sampled_plan(path)
        if not result.success and fallback is not None and fallback.success:
            result = fallback
        return self._finish(result)

    def _finish(self, result: Plan) -> Plan:
        result.planning_time_s = time.perf_counter() - self.started
        result.iterations = sum(s.iterations for s in self.stages)
        result.success = bool(result.success and result.planning_time_s <= self.options.time_limit)
        validation = dict(result.validation or {})
        validation["strategy"] = {"route": result.route,
                                  "stages": [s.to_dict() for s in self.stages]}
        result.validation = validation
        if len(self.stages) > 1:
            trail = " -> ".join(f"{s.route} {'valid' if s.valid else 'failed'}" for s in self.stages)
            result.message = f"{result.message} [stages: {trail}]"
        return result


def _validation_rank(plan: Plan) -> tuple:
    """Which failed plan is closest to valid (the solver's own order between attempts)."""
    v = plan.validation or {}
    return (bool(v.get("collision_free")), float(v.get("min_distance", -np.inf)))


def plan(problem: Problem, options: StrategyOptions | None = None,
         on_iteration: Callable[[IterationRecord], None] | None = None) -> Plan:
    """Plan coordinated motion for every arm of ``problem`` with the strategy (module doc)."""
    return StrategyPlanner(problem, options, on_iteration).plan()
