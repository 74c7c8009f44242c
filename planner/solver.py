"""ILQ-Arm: the iterative LQ game solver (paper Section III, Algorithm 1).

Each iteration: quadraticize every player's cost around the current trajectory (the
dynamics are already linear), solve the local LQ game for feedback Nash strategies
(``lq_game``), and roll the strategies out on the true system with the feed-forward scaled by
a step size eta, halved until the sum of the players' costs decreases. The solver stops when
the trajectory changes by less than the convergence threshold (largest joint change, rad) and
the result passes the independent validator; a converged trajectory that still collides gets
its collision weights raised (penalty continuation) a bounded number of times. It fails after
``max_iterations`` (200) or ``time_limit`` (120 s), as in the paper. Nothing here is random:
the same problem and options give the same plan.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .collision import CellCollision
from .costs import CostEvaluation, CostWeights, GameCost
from .dynamics import join_state, rest_to_rest_profile, rollout_open_loop, split_state, system_matrices
from .kernels import double_integrator_rollout
from .lq_game import LQGame, LQStrategy, solve_lq_game
from .plan import Plan
from .problem import Problem
from .robot import DOF
from .validate import CellValidator


@dataclass(frozen=True)
class PlannerOptions:
    weights: CostWeights = field(default_factory=CostWeights)
    max_iterations: int = 200
    time_limit: float = 120.0  # s
    convergence_threshold: float = 0.1  # rad: largest joint change between iterates
    initial_step: float = 1.0  # eta for the first line-search trial
    line_search_steps: int = 10  # halvings of eta before the step is given up
    # The first trial at twice the eta the last iteration kept (at most initial_step) instead of
    # initial_step: an iterate that needed short steps mostly needs them next (fewer rejected
    # trials, each a full cost evaluation). Convergence is judged on the full step either way.
    adaptive_step: bool = False
    # With a refinement (``ILQGameSolver.refine``): the first knot-feasible iterate whose step was
    # below this (rad) is handed to it before the game converges (once per initialization; it
    # validates what it returns and may decline). None: at convergence only.
    refine_step: float | None = None
    # Initial strategies tried in turn until one converges to a valid plan, all within the one
    # iteration and time budget: "straight" (rest-to-rest line to the goal), "retract" (via
    # each arm pointing straight up, halfway), "rest" (stay at the start).
    initializations: tuple[str, ...] = ("straight", "retract")
    collision_escalation: float = 10.0  # factor on collision weights when stuck in contact
    max_escalations: int = 3  # per initialization
    max_collision_substeps: int = 8  # finest collision sampling of the cost (per step)
    validation_substeps: int = 10
    goal_tolerance: float = 0.05  # rad, every joint
    rest_tolerance: float = 0.01  # rad/s, every joint at the end

    @classmethod
    def variant(cls, name: str, **overrides) -> PlannerOptions:
        """The paper's configurations: 'full', 'no_self_collision', 'pseudo_huber', 'running_goal'."""
        base = cls(**overrides)
        w = base.weights
        if name == "full":
            return base
        if name == "no_self_collision":
            return replace(base, weights=replace(w, self_collision=0.0))
        if name == "pseudo_huber":
            return replace(base, weights=replace(w, pseudo_huber_delta=1.0))
        if name == "running_goal":
            # The goal term paid at every knot instead of the last, with the same weight.
            return replace(base, weights=replace(w, running_goal=True))
        raise ValueError(f"unknown planner variant {name!r}")


@dataclass
class IterationRecord:
    """What the solver did in one iteration (passed to ``on_iteration``)."""

    iteration: int
    costs: np.ndarray  # (N,) every player's cost after the step
    step_size: float  # eta accepted (0 when no step decreased the cost)
    convergence: float  # largest joint change of the step (rad)
    q: np.ndarray  # (T+1, N, 6) the iterate
    qd: np.ndarray
    min_distance: float  # m, over all pairs at the knots
    elapsed_s: float
    collision_scale: float


def _rest_to_rest_controls(deltas: list[np.ndarray], steps: list[int], dt: float) -> np.ndarray:
    """Controls (sum(steps), N*6) for consecutive rest-to-rest legs moving by ``deltas``."""
    legs = []
    for delta, T in zip(deltas, steps):
        _, _, acc = rest_to_rest_profile(T, dt)
        legs.append((acc[:, None, None] * delta[None]).reshape(T, -1))
    return np.concatenate(legs)


def state_change_controls(delta_q: np.ndarray, delta_qd: np.ndarray, steps: int,
                          dt: float) -> np.ndarray:
    """Controls (steps, ...) that change the final state of the double integrator by
    ``delta_q`` (rad) and ``delta_qd`` (rad/s), each (..., 6), with the least effort of a
    linearly varying acceleration: added to any controls, they move where those end by exactly
    that (the dynamics are linear). Used to stop a moving start, and to bend a running plan
    towards a new goal."""
    tau = (np.arange(steps) + 0.5) / steps
    basis = np.stack([np.ones(steps), tau - 0.5])  # (2, T) acceleration shapes
    # Effect of a unit acceleration at step k on the final velocity and position.
    to_v = np.full(steps, dt)
    to_q = dt * dt * (steps - np.arange(steps) - 0.5)
    M = np.array([[basis[0] @ to_q, basis[1] @ to_q], [basis[0] @ to_v, basis[1] @ to_v]])
    rhs = np.stack([np.asarray(delta_q, float), np.asarray(delta_qd, float)])  # (2, ..., 6)
    coef = np.linalg.solve(M, rhs.reshape(2, -1)).reshape(rhs.shape)
    return np.tensordot(basis.T, coef, axes=1)  # (T, ..., 6)


def drift_correction(start_qd: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """Controls (steps, N*6) that bring a start moving at ``start_qd`` (N, 6) to rest where it
    would have been at rest, so that the rest-to-rest legs added to them keep their meaning."""
    return state_change_controls(-start_qd * steps * dt, -start_qd, steps, dt).reshape(steps, -1)


def initial_controls(problem: Problem, name: str) -> np.ndarray:
    """The controls of a named initial strategy (open loop, no feedback). A moving start
    (``ArmSpec.start_velocity``) is brought to rest over the horizon, on top of the strategy."""
    T, N = problem.steps, problem.n_arms
    start = np.array([a.start for a in problem.arms])
    goal = np.array([a.goal for a in problem.arms])
    start_qd = np.array([a.start_qd for a in problem.arms])
    drift = drift_correction(start_qd, T, problem.dt) if np.any(start_qd) else 0.0
    if name == "rest":
        return np.zeros((T, N * DOF)) + drift
    if name == "straight":
        return _rest_to_rest_controls([goal - start], [T], problem.dt) + drift
    if name == "retract":
        # Halfway, every arm points straight up (shoulder lift -pi/2, elbow 0), the pose that
        # keeps an arm farthest from its neighbours and from obstacles between the arms.
        via = (start + goal) / 2
        via[:, 1], via[:, 2] = -np.pi / 2, 0.0
        half = T // 2
        return _rest_to_rest_controls([via - start, goal - via], [half, T - half], problem.dt) + drift
    raise ValueError(f"unknown initialization {name!r}")


def _rollout(strategy: LQStrategy, X: np.ndarray, U: np.ndarray, eta: float,
             dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The feedback strategies with the feed-forward scaled by eta, on the true dynamics."""
    Xn, Un = np.empty_like(X), np.empty_like(U)
    double_integrator_rollout(dt, strategy.P, strategy.alpha, X, U, eta, Xn, Un)
    return Xn, Un


@dataclass
class _Budget:
    """Iterations and time shared by all initializations of one solve."""

    max_iterations: int
    deadline: float  # perf_counter time
    used: int = 0

    def exhausted(self) -> bool:
        return self.used >= self.max_iterations or time.perf_counter() > self.deadline


@dataclass
class _Attempt:
    X: np.ndarray
    U: np.ndarray
    ev: CostEvaluation
    report: object
    converged: bool
    message: str
    init: str = ""
    notes: dict = field(default_factory=dict)  # the refinement's, for the plan's validation

    def rank(self) -> tuple:
        r = self.report
        return (r.valid, r.collision_free, r.min_distance)


# A knot-feasible trajectory's (q, qd, qdd) and whether the game has not converged yet (early)
# -> a valid refinement of it: ((q, qd, qdd), its ValidationReport, notes for the plan's
# validation), or None: at convergence, validate the trajectory itself; early, iterate on (an
# early refinement also returns None when it is not good enough to end the game there).
Refine = Callable[[np.ndarray, np.ndarray, np.ndarray, bool], tuple | None]


class ILQGameSolver:
    """Solver state for one problem; ``plan()`` is the usual entry point."""

    def __init__(self, problem: Problem, options: PlannerOptions | None = None,
                 cell: CellCollision | None = None):
        self.problem = problem
        self.options = options or PlannerOptions()
        self.cell = cell or CellCollision(problem)  # (a kept one: ``planner.cell_models``)
        self.cost = GameCost(problem, self.cell, self.options.weights)
        self.A, self.B = system_matrices(problem.n_arms, problem.dt)
        self.validator = CellValidator(  # at the problem's clearance
            problem, self.cell, min_substeps=self.options.validation_substeps,
            goal_tolerance=self.options.goal_tolerance, rest_tolerance=self.options.rest_tolerance)
        # Tried on a converged, knot-feasible trajectory before it is validated: a valid
        # refinement of it ends the solve in its place (the strategy's shortening; None: the
        # paper's game, which validates the trajectory itself).
        self.refine: Refine | None = None

    def _local_game(self, ev: CostEvaluation) -> LQGame:
        """The LQ game around an evaluated trajectory: its cost quadratization and the dynamics."""
        game = ev.game
        game.A, game.B, game.double_integrator_dt = self.A, self.B, self.problem.dt
        return game

    def _knot_feasible(self, X: np.ndarray, ev: CostEvaluation) -> bool:
        o, lim = self.options, self.problem.robot.limits
        q, qd = split_state(X, self.problem.n_arms)
        goal = np.array([a.goal for a in self.problem.arms])
        return bool(self.validator.knots_clear(ev.distances, ev.samples)
                    and np.max(np.abs(q[-1] - goal)) <= o.goal_tolerance
                    and np.max(np.abs(qd[-1])) <= o.rest_tolerance
                    and np.all(np.abs(qd) <= lim.velocity))

    def solve(self, on_iteration: Callable[[IterationRecord], None] | None = None,
              initial: np.ndarray | None = None) -> Plan:
        """Run the ILQ game from each initialization in turn (or from ``initial`` controls)."""
        start_time = time.perf_counter()
        p, o = self.problem, self.options
        starts = [("given", initial)] if initial is not None else [
            (name, None) for name in o.initializations]
        budget = _Budget(o.max_iterations, start_time + o.time_limit)
        best = None
        for name, controls in starts:
            U0 = initial_controls(p, name) if controls is None else np.array(controls, float)
            attempt = self._attempt(U0, budget, on_iteration, start_time)
            attempt.init = name
            if best is None or attempt.rank() > best.rank():
                best = attempt
            if attempt.report.valid or budget.exhausted():
                break
        X, U, ev, report = best.X, best.U, best.ev, best.report
        N = p.n_arms
        q, qd = split_state(X, N)
        elapsed = time.perf_counter() - start_time
        message = best.message
        if not best.converged and report.valid:
            message = f"{message}; final trajectory valid"
        if len(starts) > 1:
            message = f"{message} (initialization: {best.init})"
        return Plan(
            problem=p.name, dt=p.dt, arm_names=tuple(a.name for a in p.arms), q=q, qd=qd,
            qdd=U.reshape(-1, N, DOF), success=bool(report.valid and elapsed <= o.time_limit),
            iterations=budget.used, planning_time_s=elapsed, route=f"ilq:{best.init}",
            converged=best.converged,
            message=message if report.valid else f"{message}: {'; '.join(report.issues)}",
            costs=ev.costs.tolist(), validation={**report.to_dict(), **best.notes},
            goal=np.array([a.goal for a in p.arms]))

    def _attempt(self, U: np.ndarray, budget: _Budget,
                 on_iteration: Callable[[IterationRecord], None] | None,
                 start_time: float) -> _Attempt:
        p, o = self.problem, self.options
        N = p.n_arms
        self.cost.collision_scale = self.cost.terminal_scale = 1.0
        self.cost.substeps = GameCost.default_substeps(p, o.weights)
        x0 = join_state(np.array([a.start for a in p.arms]), np.array([a.start_qd for a in p.arms]))
        X = rollout_open_loop(x0, U, p.dt, N)
        ev = self.cost.evaluate(X, U)
        merit = float(ev.costs.sum())
        escalations, converged, finished, report, notes = 0, False, False, None, {}
        refine_first = self.refine is not None
        early_tried = o.refine_step is None or self.refine is None
        first_eta = o.initial_step  # the line search's first trial
        message = "iteration limit reached"
        while not budget.exhausted():
            budget.used += 1
            report = None
            strategy = solve_lq_game(self._local_game(ev))
            eta, accepted = first_eta, None
            q_old, _ = split_state(X, N)
            # Convergence is judged on the full LQ step, not on the step the line search kept:
            # a short accepted step says nothing about stationarity.
            full = _rollout(strategy, X, U, o.initial_step, p.dt)[0] if eta != o.initial_step else None
            change = None if full is None else float(np.max(np.abs(split_state(full, N)[0] - q_old)))
            for _ in range(o.line_search_steps):
                Xn, Un = _rollout(strategy, X, U, eta, p.dt)
                if change is None:
                    change = float(np.max(np.abs(split_state(Xn, N)[0] - q_old)))
                evn = self.cost.evaluate(Xn, Un)
                if float(evn.costs.sum()) < merit:
                    accepted = (Xn, Un, evn)
                    break
                if change < o.convergence_threshold:
                    break  # stationary by the full step: shorter ones would change less still
                eta *= 0.5
            if accepted is None:
                eta, step = 0.0, 0.0
            else:
                step = float(np.max(np.abs(split_state(accepted[0], N)[0] - q_old)))
                X, U, ev = accepted
                merit = float(ev.costs.sum())
            if o.adaptive_step and accepted is not None:
                first_eta = min(o.initial_step, 2.0 * eta)
            if on_iteration is not None:
                q, qd = split_state(X, N)
                on_iteration(IterationRecord(budget.used, ev.costs.copy(), eta, change, q.copy(),
                                             qd.copy(), ev.distances.minimum(),
                                             time.perf_counter() - start_time,
                                             self.cost.collision_scale))
            stationary = change < o.convergence_threshold or accepted is None
            converging = stationary or step < o.convergence_threshold
            if (not converging and not early_tried and step < o.refine_step
                    and self._knot_feasible(X, ev)):
                early_tried = True  # one try: each costs a validation
                refined = self._refined(X, U, early=True)
                if refined is not None:
                    X, U, report, notes = refined
                    ev = self.cost.evaluate(X, U, derivatives=False)  # the costs of the plan
                    finished, message = True, f"refined before convergence (step {step:.3f} rad)"
                    break
                continue
            if converging and self._knot_feasible(X, ev):
                # The refinement first (its validation stands for the trajectory's) until it
                # fails once; then only on trajectories that validated themselves (a solve that
                # keeps converging into contact between knots would pay for it every time).
                refined = self._refined(X, U) if refine_first else None
                refine_first = refine_first and refined is not None
                if refined is None:
                    report = self._validate(X, U)
                    if report.valid and self.refine is not None and not refine_first:
                        refined = self._refined(X, U)
                if refined is not None:
                    X, U, report, notes = refined
                    ev = self.cost.evaluate(X, U, derivatives=False)  # the costs of the plan
                if report.valid:
                    finished, converged, message = True, True, "converged"
                    break
            if stationary:
                sampled_contact = not self.validator.knots_clear(ev.distances, ev.samples)
                colliding = sampled_contact or (report is not None and not report.collision_free)
                if colliding and not sampled_contact and self.cost.substeps < o.max_collision_substeps:
                    # The contact falls between the cost's collision samples: sample finer.
                    self.cost.substeps *= 2
                    ev = self.cost.evaluate(X, U)
                    merit, first_eta = float(ev.costs.sum()), o.initial_step  # a new cost
                elif escalations < o.max_escalations and (colliding or accepted is None):
                    # Stuck: in contact, or at a point where no step lowers the cost without
                    # meeting the goal. Raise the violated term's weight and go on.
                    escalations += 1
                    if colliding:
                        self.cost.collision_scale *= o.collision_escalation
                    else:
                        self.cost.terminal_scale *= o.collision_escalation
                    ev = self.cost.evaluate(X, U)
                    merit, first_eta = float(ev.costs.sum()), o.initial_step
                elif accepted is None or colliding:
                    message = "converged in collision" if colliding else "no descent step"
                    break
        else:
            if time.perf_counter() > budget.deadline:
                message = "time limit reached"
        if report is None or not finished:
            report = self._validate(X, U)
        return _Attempt(X, U, ev, report, converged, message, notes=notes if finished else {})

    def _refined(self, X: np.ndarray, U: np.ndarray, early: bool = False) -> tuple | None:
        """``refine`` of a trajectory as (X, U, report, notes), or None."""
        N = self.problem.n_arms
        out = self.refine(*split_state(X, N), U.reshape(-1, N, DOF), early)
        if out is None:
            return None
        (q, qd, qdd), report, notes = out
        return join_state(q, qd), qdd.reshape(qdd.shape[0], -1), report, notes

    def _validate(self, X: np.ndarray, U: np.ndarray):
        q, qd = split_state(X, self.problem.n_arms)
        return self.validator.validate(q, qd, U.reshape(-1, self.problem.n_arms, DOF))


def plan(problem: Problem, options: PlannerOptions | None = None,
         on_iteration: Callable[[IterationRecord], None] | None = None) -> Plan:
    """Plan coordinated motion for every arm of ``problem`` with the ILQ game."""
    start = time.perf_counter()
    solver = ILQGameSolver(problem, options)
    result = solver.solve(on_iteration)
    result.planning_time_s = time.perf_counter() - start  # include model set-up
    return result
