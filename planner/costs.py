"""Every player's cost and its quadratic approximation around a trajectory.

Player i (arm i) pays, at every knot, weighted by dt:

* self-collision: sum over its non-adjacent capsule pairs of 1/2 w_s max(0, d_s - d)^2, with
  d_s the problem's clearance plus ``CostWeights.safety_margin``;
* inter-arm: sum over its capsules and every other arm's of 1/2 w_t max(0, d_s - d)^2;
* environment: sum over its capsules and the floor / obstacles / other bases of
  1/2 w_e max(0, d_s - d)^2;
* control: 1/2 lambda_c |u_i|^2 (or a pseudo-Huber loss, for the paper's ablation);
* limits the paper leaves implicit: hinge-squared penalties where |qd| exceeds a fraction of
  the velocity limit, q comes near the position limits, or |u| exceeds the acceleration limit;

plus the terminal goal cost 1/2 beta |q_i(T) - g_i|^2 + 1/2 beta_v |qd_i(T)|^2 (the second
term makes the plan end at rest). With ``running_goal`` the goal term is paid at every knot
instead (the paper's ablation).

Summing per-pair hinge penalties (rather than the paper's min over pairs) keeps the cost
smooth where the closest pair changes. Hessians are Gauss-Newton: w grad(d) grad(d)' for an
active pair, so every player's Q is positive semi-definite and R positive definite.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .collision import CellCollision, CellDistances
from .dynamics import split_state
from .kernels import add_joint_terms, add_pair_penalties
from .lq_game import LQGame
from .problem import Problem
from .robot import DOF


@dataclass(frozen=True)
class CostWeights:
    safety_margin: float = 0.04  # m: d_s is the problem's clearance plus this
    # Collision samples per step (None: from the thinnest geometry, see GameCost); the solver
    # doubles it when a contact falls between samples.
    collision_substeps: int | None = None
    self_collision: float = 2.0e4  # w_s; 0 disables the term (paper's ablation)
    inter_arm: float = 2.0e4  # w_t
    environment: float = 2.0e4  # w_e
    control: float = 1.0  # lambda_c
    pseudo_huber_delta: float | None = None  # None: quadratic control cost
    goal: float = 2.0e3  # beta (terminal) or running goal weight
    rest: float = 2.0e3  # beta_v: terminal velocity
    running_goal: bool = False
    velocity: float = 1.0e4
    velocity_fraction: float = 0.9  # penalize |qd| above this fraction of the limit
    position: float = 1.0e3
    position_margin: float = 0.05  # rad inside the position limits
    acceleration: float = 1.0e4
    acceleration_fraction: float = 0.9


@dataclass
class CostEvaluation:
    costs: np.ndarray  # (N,) total cost of every player
    distances: CellDistances
    breakdown: dict[str, np.ndarray] | None = None  # term -> (N,) cost
    samples: np.ndarray | None = None  # (S, N, 6): the configurations ``distances`` are at
    _quadratize: Callable[[], LQGame] | None = field(default=None, repr=False)
    _game: LQGame | None = field(default=None, repr=False)

    @property
    def game(self) -> LQGame | None:
        """The quadratic approximation (when derivatives were requested), built on first use:
        line-search trials that are rejected never need it."""
        if self._game is None and self._quadratize is not None:
            self._game, self._quadratize = self._quadratize(), None
        return self._game


# Q, l, R, r placeholders of the right dimensions when only values are wanted
_NO_DERIVATIVES = (np.empty((0,) * 4), np.empty((0,) * 3), np.empty((0,) * 4), np.empty((0,) * 3))




class GameCost:
    """The N players' costs for one problem."""

    def __init__(self, problem: Problem, cell: CellCollision, weights: CostWeights):
        self.problem, self.cell, self.w = problem, cell, weights
        self.n = problem.n_arms
        self.dt = problem.dt
        self.goal = np.array([a.goal for a in problem.arms])  # (N, 6)
        lim = problem.robot.limits
        self.v_lim = lim.velocity * weights.velocity_fraction
        # Acceleration bound per step: the limit, and at the first two and last two steps what
        # the jerk limit allows from / to rest (the plan starts and ends at rest with zero
        # acceleration, and the executor's jerk-limited segment from rest must reach the first
        # knot's state, with the knot acceleration (u0 + u1) / 2, within dt). Measured with
        # Ruckig (J = 50 rad/s^3, dt = 0.1 s): every |u0| <= 0.15 J dt with |u1| <= 0.34 J dt
        # fits in dt. (Half of J dt on the first step alone, the bound before, let plans through
        # that the Ruckig check rejected.)
        T = problem.steps
        self.a_lim = np.tile(lim.acceleration * weights.acceleration_fraction, (T, 1))
        jerk_dt = weights.acceleration_fraction * lim.jerk * problem.dt
        for steps, share in (((0, T - 1), 0.15), ((1, T - 2), 0.34)):
            idx = [k for k in steps if 0 <= k < T]
            self.a_lim[idx] = np.minimum(self.a_lim[idx], share * jerk_dt)
        self.a_lim = self.a_lim[:, None, :]  # (T, 1, 6) broadcast over arms
        self.q_lo = lim.position_lower + weights.position_margin
        self.q_hi = lim.position_upper - weights.position_margin
        self.collision_scale = 1.0  # raised by the solver when a converged plan still collides
        self.substeps = self.default_substeps(problem, weights)
        self.terminal_scale = 1.0  # raised by the solver when a converged plan misses the goal

    @staticmethod
    def _hinge(group, margin: float) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """margin - d > 0 of a group's entries closer than ``margin`` and their (sample, arm or
        arm pair) indices; in the order of ``group.active`` when the group has it."""
        if group.active is not None:
            return margin - group.d[group.active], group.active[:2]
        idx = np.nonzero(group.d < margin)  # d = +inf (culled pairs) never is
        return margin - group.d[idx], idx[:2]

    @staticmethod
    def default_substeps(problem: Problem, weights: CostWeights) -> int:
        """Collision samples per step: enough that two things moving a typical 0.1 m per step
        relative to each other cannot pass through each other between samples -- the thinnest
        two in the cell (capsules, obstacles) together. (The solver samples finer when a contact
        falls between samples; the validator checks the continuous motion.)"""
        if weights.collision_substeps is not None:
            return max(1, int(weights.collision_substeps))
        sizes = [2 * c.radius for m in problem.arm_models for c in m.capsules if c.radius > 0]
        for o in problem.obstacles:
            if o.type == "box":
                sizes.append(float(np.min(o.size)))
            elif o.type == "sphere":
                sizes.append(2 * float(o.radius))
            else:
                sizes.append(min(2 * float(o.radius), float(o.length)))
        thinnest = sorted(sizes)[:2]
        return int(np.clip(np.ceil(0.1 / sum(thinnest) * (2 / len(thinnest))), 1, 4))

    def evaluate(self, X: np.ndarray, U: np.ndarray, derivatives: bool = True) -> CostEvaluation:
        w, dt, N = self.w, self.dt, self.n
        T = U.shape[0]
        q, qd = split_state(X, N)  # (T+1, N, 6)
        u = U.reshape(T, N, DOF)
        ds = self.problem.clearance + w.safety_margin
        S = self.substeps
        # Collision samples: S per interval at tau = 0, dt/S, ..., plus the final knot. Sample j
        # belongs to knot t = j // S and sits tau after it, at q_t + tau qd_t: a function of the
        # state alone (the true motion adds tau^2/2 u_t, at most ~6 mm at the wrist; the
        # validator checks the true motion), so each player's cost stays free of other
        # players' controls and the LQ game keeps its own-control form.
        tau = (np.arange(S) / S) * dt
        q_samples = (q[:-1, None] + qd[:-1, None] * tau[:, None, None]).reshape(T * S, N, DOF)
        q_samples = np.concatenate([q_samples, q[-1:]])
        sample_knot = np.minimum(np.arange(T * S + 1) // S, T)
        sample_tau = np.concatenate([np.tile(tau, T), [0.0]])
        sample_w = np.full(T * S + 1, dt / S)  # collision penalties integrate over time
        dist = self.cell.evaluate(q_samples, gradients=derivatives, active_below=ds,
                                  times=sample_knot * dt + sample_tau)  # (moving spheres)
        scale = self.collision_scale
        costs = {}
        # (weight, hinge, group, inter) of every penalty group, for the derivatives
        penalties: list[tuple[float, np.ndarray, object, bool]] = []
        # Hinge penalties (ds - d)^2 over the pairs closer than ds. With derivatives those are
        # exactly the entries the distance pass lists as active (the rest are 0), so only they
        # are touched; without, the dense arrays are.
        for weight, group, name in ((w.self_collision, dist.self_, "self"),
                                    (w.environment, dist.env, "environment")):
            if group.d.shape[-1] == 0 or weight == 0:
                costs[name] = np.zeros(N)
                continue
            a, (m_idx, g_idx) = self._hinge(group, ds)  # pairs that involve one arm's joints
            costs[name] = 0.5 * weight * scale * np.bincount(g_idx, sample_w[m_idx] * a * a, minlength=N)
            penalties.append((weight, a, group, False))
        # Inter-arm pairs: both arms' players pay, and each player's Hessian couples both arms.
        inter_cost = np.zeros(N)
        pairs = self.cell.arm_pairs
        if len(pairs) and w.inter_arm > 0:
            a, (m_idx, g_idx) = self._hinge(dist.inter, ds)
            per_pair = 0.5 * w.inter_arm * scale * np.bincount(g_idx, sample_w[m_idx] * a * a,
                                                                minlength=len(pairs))
            np.add.at(inter_cost, pairs[:, 0], per_pair)
            np.add.at(inter_cost, pairs[:, 1], per_pair)
            penalties.append((w.inter_arm, a, dist.inter, True))
        costs["inter_arm"] = inter_cost

        # Limits, goal, rest and control: per arm, diagonal derivatives.
        joint_args = (q, qd, u, self.goal, dt, self.v_lim, self.q_lo, self.q_hi,
                      self.a_lim[:T, 0], w.velocity, w.position, w.acceleration, w.control,
                      float(w.pseudo_huber_delta or 0.0), w.goal * self.terminal_scale,
                      w.rest * self.terminal_scale, w.running_goal)
        values = np.empty((4, N))
        add_joint_terms(*joint_args, False, values, *_NO_DERIVATIVES)
        for key, row in zip(("limits", "goal", "rest", "control"), values):
            costs[key] = row
        total = sum(costs.values())
        if not derivatives:
            return CostEvaluation(total, dist, breakdown=costs, samples=q_samples)

        def quadratize() -> LQGame:
            n = 2 * DOF * N
            Q, l = np.zeros((T + 1, N, n, n)), np.zeros((T + 1, N, n))
            R, r = np.empty((T, N, DOF, DOF)), np.empty((T, N, DOF))
            coupled = np.zeros((T + 1, N, N), dtype=bool)  # the arms in contact, per knot
            for weight, a, group, inter in penalties:
                if len(group.active[0]) == 0:
                    continue
                j, g = group.active[0], group.active[1]
                ww = weight * scale * sample_w[j]
                arm_a, arm_b = (pairs[g, 0], pairs[g, 1]) if inter else (g, g)
                if inter:
                    coupled[sample_knot[j], arm_a, arm_b] = True
                grad_b = group.active_grad_b if inter else group.active_grad
                add_pair_penalties(Q, l, sample_knot[j], sample_tau[j], arm_a, group.active_grad,
                                   arm_b, grad_b, -ww * a, ww, inter)
            add_joint_terms(*joint_args, True, np.empty((4, N)), Q, l, R, r)
            return LQGame(A=np.empty(0), B=np.empty(0), Q=Q, l=l, R=R, r=r, coupled=coupled)

        return CostEvaluation(total, dist, breakdown=costs, samples=q_samples, _quadratize=quadratize)
