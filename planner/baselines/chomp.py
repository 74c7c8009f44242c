"""Centralized CHOMP and best-response CHOMP (Ratliff et al., ICRA 2009), on the project's
capsule collision model.

The trajectory xi is the problem's T+1 knots of every arm (stacked joint space), with the start
and the goal fixed; the T-1 interior waypoints are optimized. The objective is

    F(xi) = w_obs * sum_samples sum_pairs c(d_pair)  +  lambda/2 * |K xi + e|^2

* K: the finite-difference acceleration matrix (second differences, the fixed endpoints in e),
  so A = K'K is CHOMP's smoothness metric and its minimizer is the straight line;
* c: CHOMP's obstacle potential of a signed distance with margin eps,
  c(d) = eps/2 - d (d < 0), (eps - d)^2 / (2 eps) (0 <= d < eps), 0 beyond -- over every
  capsule pair the cell checks (self, arm-arm, floor/obstacles/other bases), with the analytic
  distance gradients of ``CellCollision``; samples are the waypoints and ``substeps - 1``
  points between consecutive waypoints (their gradient shared linearly by the two waypoints).
  (Simplification with respect to the paper: no workspace-velocity weighting of the potential.)

The update is the covariant functional-gradient step xi <- xi - (1/eta) A^{-1} grad F, with the
update of every joint scaled to at most ``update_limit`` rad per iteration (as MoveIt's CHOMP
does), then
clipped to the joint position limits. It stops ``iterations_after_collision_free`` iterations
after the first iterate whose samples all keep ``target_clearance`` (MoveIt's
``max_iterations_after_collision_free``), keeping the best collision-free iterate; the path is
then timed (``timing.retime_smooth``) and validated. If the validator finds a contact between
the samples, sampling is doubled and the optimization goes on.

Best response: every arm in turn runs CHOMP on its own waypoints against the others' latest
trajectories (its gradient is the same objective's, restricted to its joints: its own self and
environment pairs and the arm-arm pairs it takes part in); an arm whose pairs already keep the
clearance does not move. Rounds repeat until no trajectory changes by more than ``tolerance``
in a round (or the round / time limit).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..collision import CellCollision
from ..motion.checker import Outcome, finish_plan, make_validator, start_goal
from ..motion.timing import time_parameterize
from ..plan import Plan
from ..problem import Problem
from ..robot import DOF


@dataclass(frozen=True)
class ChompOptions:
    epsilon: float = 0.08  # m: obstacle potential margin (0.06 with the CAD-fitted capsules left the
    # tests' box sweep stuck grazing the box: the potential fades out too close to the target)
    obstacle_weight: float = 1.0
    smoothness_weight: float = 1.0  # lambda
    learning_rate: float = 0.05  # 1 / eta
    update_limit: float = 0.1  # rad per joint per iteration
    substeps: int = 2  # samples per waypoint interval
    max_substeps: int = 8
    target_clearance: float = 0.02  # m at every sample: "collision-free"
    iterations_after_collision_free: int = 5
    max_iterations: int = 500  # centralized; per turn for best response: turn_iterations
    turn_iterations: int = 100
    max_rounds: int = 30
    tolerance: float = 1e-3  # rad: a best response that moves no joint more is "no change"
    position_margin: float = 0.05  # rad inside the position limits


class ChompProblem:
    """CHOMP's objective for one problem: smoothness metric, samples, potential and gradient."""

    def __init__(self, problem: Problem, options: ChompOptions, cell: CellCollision | None = None):
        self.problem, self.o = problem, options
        self.cell = cell or CellCollision(problem)
        self.N = problem.n_arms
        self.T = max(problem.steps, 3)
        n = self.T - 1  # interior waypoints
        self.n = n
        # Second differences a_k = x_{k-1} - 2 x_k + x_{k+1}, k = 1..n (x_0, x_{n+1} fixed).
        K = -2.0 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
        self.K = K
        self.A = K.T @ K
        self.A_inv = np.linalg.inv(self.A)
        self.start, self.goal = start_goal(problem)
        e = np.zeros((n, self.N * DOF))
        e[0] += self.start.ravel()
        e[-1] += self.goal.ravel()
        self.e = e
        lim = problem.robot.limits
        self.q_lo = lim.position_lower + options.position_margin
        self.q_hi = lim.position_upper - options.position_margin
        self.substeps = options.substeps
        self.evaluations = 0

    def straight_line(self) -> np.ndarray:
        s = np.linspace(0.0, 1.0, self.T + 1)[1:-1, None, None]
        return self.start[None] + s * (self.goal - self.start)[None]  # (n, N, 6)

    def full(self, xi: np.ndarray) -> np.ndarray:
        return np.concatenate([self.start[None], xi, self.goal[None]])

    def _samples(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample configurations (M, N, 6) and for each its two waypoint indices (into the full
        trajectory) and the weight of the second one."""
        X = self.full(xi)
        S = self.substeps
        k = np.repeat(np.arange(self.T), S)
        f = np.tile(np.arange(S) / S, self.T)
        keep = ~((k == 0) & (f == 0))  # the start itself is fixed (and valid)
        k, f = k[keep], f[keep]
        q = X[k] + f[:, None, None] * (X[k + 1] - X[k])
        return q, k, f

    def potential(self, xi: np.ndarray, gradient: bool = True):
        """Obstacle potential, its gradient w.r.t. xi (n, N, 6), and the smallest sampled
        distance overall and per arm (only pairs involving the arm)."""
        o, cell = self.o, self.cell
        q, k, f = self._samples(xi)
        eps = o.epsilon
        dist = cell.evaluate(q, gradients=gradient, active_below=eps)
        self.evaluations += 1
        M = len(q)
        Gs = np.zeros((M, self.N, DOF))
        cost = 0.0
        arm_min = np.full(self.N, np.inf)
        weight = 1.0 / self.substeps

        def pot(d):
            return np.where(d < 0, eps / 2 - d, (eps - d) ** 2 / (2 * eps))

        def dpot(d):
            return np.where(d < 0, -1.0, -(eps - d) / eps)

        for name, pd in dist.groups().items():
            if not pd.d.size:
                continue
            per = pd.d.reshape(M, pd.d.shape[1], -1).min(axis=(0, 2))  # per arm / arm pair
            if name == "inter":
                for p, (a, b) in enumerate(cell.arm_pairs):
                    arm_min[a] = min(arm_min[a], per[p])
                    arm_min[b] = min(arm_min[b], per[p])
            else:
                arm_min = np.minimum(arm_min, per)
            if pd.active is None or len(pd.active[0]) == 0:
                continue
            t, g, _ = pd.active
            d = pd.d[pd.active]
            cost += float(np.sum(pot(d))) * weight
            if not gradient:
                continue
            c1 = dpot(d)[:, None] * weight
            if name == "inter":
                ia, ib = cell.arm_pairs[g, 0], cell.arm_pairs[g, 1]
                np.add.at(Gs, (t, ia), c1 * pd.active_grad)
                np.add.at(Gs, (t, ib), c1 * pd.active_grad_b)
            else:
                np.add.at(Gs, (t, g), c1 * pd.active_grad)
        grad = None
        if gradient:
            Gfull = np.zeros((self.T + 1, self.N, DOF))
            np.add.at(Gfull, k, (1.0 - f)[:, None, None] * Gs)
            np.add.at(Gfull, k + 1, f[:, None, None] * Gs)
            grad = o.obstacle_weight * Gfull[1:-1]
        return o.obstacle_weight * cost, grad, float(arm_min.min()), arm_min

    def smoothness(self, xi: np.ndarray) -> tuple[float, np.ndarray]:
        flat = xi.reshape(self.n, -1)
        acc = self.K @ flat + self.e
        lam = self.o.smoothness_weight
        return 0.5 * lam * float(np.sum(acc * acc)), lam * (self.K.T @ acc).reshape(xi.shape)

    def step(self, xi: np.ndarray, grad: np.ndarray, arms: np.ndarray | None = None) -> np.ndarray:
        """One covariant step on the arms in ``arms`` (all when None)."""
        o = self.o
        delta = o.learning_rate * (self.A_inv @ grad.reshape(self.n, -1)).reshape(xi.shape)
        if arms is not None:
            mask = np.zeros(self.N, dtype=bool)
            mask[arms] = True
            delta[:, ~mask] = 0.0
        # Every joint's update scaled to at most update_limit (as MoveIt's CHOMP does).
        biggest = np.max(np.abs(delta), axis=0)  # (N, 6)
        delta *= np.minimum(1.0, o.update_limit / np.maximum(biggest, 1e-300))[None]
        return np.clip(xi - delta, self.q_lo, self.q_hi)


def _collision_free(min_d: float, o: ChompOptions) -> bool:
    return min_d >= o.target_clearance


class _Runner:
    """Shared bookkeeping: deadline, validation of candidates, best candidate so far."""

    def __init__(self, problem: Problem, options: ChompOptions, time_limit: float, started: float):
        self.problem, self.o = problem, options
        self.cp = ChompProblem(problem, options)
        self.validator = make_validator(problem, self.cp.cell)
        self.deadline = started + time_limit
        self.iterations = 0
        self.costs: list[float] = []
        self.validations = 0

    def out_of_time(self) -> bool:
        return time.perf_counter() > self.deadline

    def timed(self, xi: np.ndarray):
        return time_parameterize(self.problem, self.cp.full(xi), "smooth")

    def try_validate(self, xi: np.ndarray):
        """(timed path, report) for a candidate trajectory."""
        self.validations += 1
        timed = self.timed(xi)
        return timed, self.validator.validate(timed.q, timed.qd, timed.qdd)

    def refine_sampling(self) -> bool:
        """A contact between the samples: sample finer (False when already at the finest)."""
        cp = self.cp
        if cp.substeps >= self.o.max_substeps:
            return False
        cp.substeps *= 2
        return True


def _optimize_arms(run: _Runner, xi: np.ndarray, arms: np.ndarray | None, max_iterations: int
                   ) -> tuple[np.ndarray, bool, int]:
    """CHOMP iterations on ``arms`` (None: all) until collision-free (+ a few iterations),
    the iteration cap or the deadline. Returns (best trajectory, collision-free, iterations)."""
    cp, o = run.cp, run.o
    best, best_cost, free_iters, done = None, np.inf, -1, 0
    for _ in range(max_iterations):
        if run.out_of_time():
            break
        obs, g_obs, min_all, arm_min = cp.potential(xi)
        smooth, g_s = cp.smoothness(xi)
        total = obs + smooth
        run.costs.append(total)
        min_d = min_all if arms is None else float(arm_min[arms].min())
        if _collision_free(min_d, o):
            if total < best_cost:
                best, best_cost = xi.copy(), total
            free_iters += 1
            if free_iters >= o.iterations_after_collision_free:
                break
        elif free_iters >= 0:
            free_iters += 1  # left the collision-free set: keep counting towards the stop
            if free_iters >= o.iterations_after_collision_free:
                break
        xi = cp.step(xi, g_obs + g_s, arms)
        done += 1
        run.iterations += 1
    if best is None:
        _, _, min_all, arm_min = cp.potential(xi, gradient=False)
        min_d = min_all if arms is None else float(arm_min[arms].min())
        return xi, _collision_free(min_d, o), done
    return best, True, done


def centralized_chomp(problem: Problem, time_limit: float = 120.0,
                      options: ChompOptions | None = None) -> Plan:
    """CHOMP over the composite joint space of all arms."""
    started = time.perf_counter()
    o = options or ChompOptions()
    run = _Runner(problem, o, time_limit, started)
    xi = run.cp.straight_line()
    outcome = Outcome(None, message="chomp: not collision-free")
    timed = None
    while not run.out_of_time() and run.iterations < o.max_iterations:
        xi, free, _ = _optimize_arms(run, xi, None, o.max_iterations - run.iterations)
        if not free:
            break
        timed, report = run.try_validate(xi)
        if report.valid:
            outcome = Outcome(timed, message="chomp: collision-free and valid", converged=True)
            break
        if report.collision_free or not run.refine_sampling():
            outcome = Outcome(timed, message="chomp: collision-free at the samples")
            break
    else:
        outcome.message = ("chomp: time limit reached" if run.out_of_time()
                           else "chomp: iteration limit reached")
    if outcome.timed is None:
        try:
            outcome.timed = run.timed(xi)  # judged like any plan: the validator says why not
        except ValueError as exc:
            outcome.message += f" ({exc})"
    outcome.iterations, outcome.costs = run.iterations, run.costs[-50:]
    outcome.extra = {"substeps": run.cp.substeps, "evaluations": run.cp.evaluations,
                     "validations": run.validations}
    return finish_plan(problem, "chomp", outcome, started, time_limit, run.validator)


def best_response_chomp(problem: Problem, time_limit: float = 120.0,
                        options: ChompOptions | None = None) -> Plan:
    """Every arm in turn optimizes its own trajectory against the others' latest ones."""
    started = time.perf_counter()
    o = options or ChompOptions()
    run = _Runner(problem, o, time_limit, started)
    cp = run.cp
    xi = cp.straight_line()
    outcome = Outcome(None, message="br-chomp: round limit reached")
    rounds = 0
    while rounds < o.max_rounds and not run.out_of_time():
        rounds += 1
        changed = False
        for arm in range(cp.N):
            if run.out_of_time():
                break
            _, _, _, arm_min = cp.potential(xi, gradient=False)
            if _collision_free(float(arm_min[arm]), o):
                continue  # its best response is its current trajectory
            new, _, _ = _optimize_arms(run, xi, np.array([arm]), o.turn_iterations)
            if float(np.max(np.abs(new - xi))) > o.tolerance:
                changed = True
            xi = new
        if run.out_of_time():
            outcome.message = "br-chomp: time limit reached"
            break
        if not changed:
            _, _, min_all, _ = cp.potential(xi, gradient=False)
            if not _collision_free(min_all, o):
                outcome.message = "br-chomp: converged in collision"
                break
            timed, report = run.try_validate(xi)
            if report.valid:
                outcome = Outcome(timed, message=f"br-chomp: converged in {rounds} round(s)",
                                  converged=True)
                break
            if report.collision_free or not run.refine_sampling():
                outcome = Outcome(timed, message="br-chomp: converged, collision-free at the samples")
                break
    if outcome.timed is None:
        try:
            outcome.timed = run.timed(xi)
        except ValueError as exc:
            outcome.message += f" ({exc})"
    outcome.iterations, outcome.costs = run.iterations, run.costs[-50:]
    outcome.extra = {"rounds": rounds, "substeps": cp.substeps, "evaluations": cp.evaluations,
                     "validations": run.validations}
    return finish_plan(problem, "br-chomp", outcome, started, time_limit, run.validator)
