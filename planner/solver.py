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
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .collision import CellCollision
from .costs import CostEvaluation, CostWeights, GameCost
from .dynamics import join_state, rest_to_rest_profile, rollout_open_loop, split_state, system_matrices
from .lq_game import LQStrategy, solve_lq_game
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
    initialization: str = "straight"  # "straight": rest-to-rest line to the goal; "rest": stay
    collision_escalation: float = 10.0  # factor on collision weights when stuck in contact
    max_escalations: int = 3
    validation_clearance: float = 0.01  # m: capsules may not come closer (they already enclose the arm)
    validation_substeps: int = 10
    goal_tolerance: float = 0.05  # rad, every joint
    rest_tolerance: float = 0.01  # rad/s, every joint at the end

    @classmethod
    def variant(cls, name: str, **overrides) -> "PlannerOptions":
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
            # Spread the goal pressure over the horizon with the same total weight.
            return replace(base, weights=replace(w, running_goal=True, goal=w.goal / 10.0))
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


def _initial_controls(problem: Problem, options: PlannerOptions) -> np.ndarray:
    T, N = problem.steps, problem.n_arms
    if options.initialization == "rest":
        return np.zeros((T, N * DOF))
    if options.initialization != "straight":
        raise ValueError(f"unknown initialization {options.initialization!r}")
    _, _, acc = rest_to_rest_profile(T, problem.dt)
    delta = np.array([a.goal - a.start for a in problem.arms])  # (N, 6)
    return (acc[:, None, None] * delta[None]).reshape(T, N * DOF)


def _rollout(strategy: LQStrategy, X: np.ndarray, U: np.ndarray, eta: float,
             A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = U.shape[0]
    Xn, Un = np.empty_like(X), np.empty_like(U)
    x = X[0].copy()
    Xn[0] = x
    P, alpha = strategy.P, strategy.alpha
    for t in range(T):
        u = U[t] - P[t] @ (x - X[t]) - eta * alpha[t]
        Un[t] = u
        x = A @ x + B @ u
        Xn[t + 1] = x
    return Xn, Un


class ILQGameSolver:
    """Solver state for one problem; ``plan()`` is the usual entry point."""

    def __init__(self, problem: Problem, options: PlannerOptions | None = None):
        self.problem = problem
        self.options = options or PlannerOptions()
        self.cell = CellCollision(problem)
        self.cost = GameCost(problem, self.cell, self.options.weights)
        self.A, self.B = system_matrices(problem.n_arms, problem.dt)
        self.validator = CellValidator(
            problem, self.cell, clearance=self.options.validation_clearance,
            min_substeps=self.options.validation_substeps,
            goal_tolerance=self.options.goal_tolerance, rest_tolerance=self.options.rest_tolerance)

    def _evaluate(self, X, U, derivatives=True) -> CostEvaluation:
        ev = self.cost.evaluate(X, U, derivatives)
        if ev.game is not None:
            ev.game.A, ev.game.B = self.A, self.B
        return ev

    def _knot_feasible(self, X: np.ndarray, ev: CostEvaluation) -> bool:
        o, lim = self.options, self.problem.robot.limits
        q, qd = split_state(X, self.problem.n_arms)
        goal = np.array([a.goal for a in self.problem.arms])
        return bool(ev.distances.minimum() >= o.validation_clearance
                    and np.max(np.abs(q[-1] - goal)) <= o.goal_tolerance
                    and np.max(np.abs(qd[-1])) <= o.rest_tolerance
                    and np.all(np.abs(qd) <= lim.velocity))

    def solve(self, on_iteration: Callable[[IterationRecord], None] | None = None,
              initial_controls: np.ndarray | None = None) -> Plan:
        start_time = time.perf_counter()
        p, o = self.problem, self.options
        N = p.n_arms
        x0 = join_state(np.array([a.start for a in p.arms]), np.zeros((N, DOF)))
        U = _initial_controls(p, o) if initial_controls is None else np.array(initial_controls, float)
        X = rollout_open_loop(x0, U, p.dt, N)
        ev = self._evaluate(X, U)
        merit = float(ev.costs.sum())
        escalations, converged, report = 0, False, None
        message = "iteration limit reached"
        iteration = 0
        for iteration in range(1, o.max_iterations + 1):
            strategy = solve_lq_game(ev.game)
            eta, accepted = o.initial_step, None
            for _ in range(o.line_search_steps):
                Xn, Un = _rollout(strategy, X, U, eta, self.A, self.B)
                evn = self._evaluate(Xn, Un)
                if float(evn.costs.sum()) < merit:
                    accepted = (Xn, Un, evn)
                    break
                eta *= 0.5
            if accepted is None:
                change, eta = 0.0, 0.0
            else:
                qn, _ = split_state(accepted[0], N)
                q_old, _ = split_state(X, N)
                change = float(np.max(np.abs(qn - q_old)))
                X, U, ev = accepted
                merit = float(ev.costs.sum())
            elapsed = time.perf_counter() - start_time
            if on_iteration is not None:
                q, qd = split_state(X, N)
                on_iteration(IterationRecord(iteration, ev.costs.copy(), eta, change, q.copy(),
                                             qd.copy(), ev.distances.minimum(), elapsed,
                                             self.cost.collision_scale))
            if change < o.convergence_threshold:
                if self._knot_feasible(X, ev):
                    report = self._validate(X, U)
                    if report.valid:
                        converged, message = True, "converged"
                        break
                colliding = ev.distances.minimum() < o.validation_clearance or (
                    report is not None and not report.collision_free)
                if escalations < o.max_escalations and (colliding or accepted is None):
                    # Stuck: in contact, or at a point where no step lowers the cost without
                    # meeting the goal. Raise the violated term's weight and go on.
                    escalations += 1
                    if colliding:
                        self.cost.collision_scale *= o.collision_escalation
                    else:
                        self.cost.terminal_scale *= o.collision_escalation
                    ev = self._evaluate(X, U)
                    merit = float(ev.costs.sum())
                elif accepted is None or colliding:
                    message = "converged in collision" if colliding else "no descent step"
                    break
                report = None
            if elapsed > o.time_limit:
                message = "time limit reached"
                break
        if report is None or not converged:
            report = self._validate(X, U)
        q, qd = split_state(X, N)
        elapsed = time.perf_counter() - start_time
        if not converged and report.valid:
            message = f"{message}; final trajectory valid"
        return Plan(
            problem=p.name, dt=p.dt, arm_names=tuple(a.name for a in p.arms), q=q, qd=qd,
            qdd=U.reshape(-1, N, DOF), success=bool(report.valid and elapsed <= o.time_limit),
            iterations=iteration, planning_time_s=elapsed, route="ilq", converged=converged,
            message=message if report.valid else f"{message}: {'; '.join(report.issues)}",
            costs=ev.costs.tolist(), validation=report.to_dict())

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
