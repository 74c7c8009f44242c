"""What the strategy's sampling stage and every baseline share: batched collision checks with
a margin, continuous (proven) edge checks, and turning a timed path into a validated ``Plan``.

Edge checks (``MotionChecker.segment_clear``) are exact in the sense the validator is: a
straight joint-space segment is accepted only when every pair's distance is *proven* to stay
above the margin along the whole segment, not merely at samples. Along a straight segment of
joint change dq, a point of a capsule moved by joints j moves at most sum_j R_j |dq_j|, where
R_j bounds the distance from joint j's axis to the capsule's axis (chain lengths from the arm
model, valid in every configuration); capsule distances (to capsules, boxes, cylinders, the
floor) are 1-Lipschitz in that motion. So with distances d_i, d_{i+1} at two samples a fraction
f apart and the pair's bound delta (for the whole segment), the pair is clear in between when
(d_i + d_{i+1} - f delta) / 2 >= margin. Samples start ``target_motion`` (m) apart and intervals
that are not proven are bisected; all samples of one round are one batched
``CellCollision.evaluate`` call, and pairs whose bounding spheres are far apart keep that gap
(a lower bound) instead of an exact distance -- all the proof needs.

Near a start or goal that the capsules put inside the margin, the entries concerned are judged
on the fine model there (``near_ends``), so that a start clear on the meshes can be left.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..collision import CellCollision
from ..plan import Plan
from ..problem import Problem
from ..robot import DOF
from ..solver import PlannerOptions
from ..validate import CellValidator
from .near_ends import NearEnds, flat
from .timing import TimedPath

DEFAULT_MARGIN = 0.01  # m: baselines keep this much more than the problem's clearance (0.02 at 0.01)


def make_validator(problem: Problem, cell: CellCollision | None = None,
                   options: PlannerOptions | None = None) -> CellValidator:
    """The validator ILQ's plans go through, with the same settings (the problem's clearance;
    sub-steps, goal and rest tolerances from ``PlannerOptions``)."""
    o = options or PlannerOptions()
    return CellValidator(problem, cell, min_substeps=o.validation_substeps, goal_tolerance=o.goal_tolerance,
                         rest_tolerance=o.rest_tolerance)


def start_goal(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([a.start for a in problem.arms], dtype=float),
            np.array([a.goal for a in problem.arms], dtype=float))


@dataclass
class CheckStats:
    calls: int = 0  # batched evaluate calls
    states: int = 0  # configurations evaluated
    seconds: float = 0.0  # inside evaluate
    edges: int = 0
    edges_valid: int = 0
    single: int = 0  # single-state checks (OMPL's per-state validity callback)
    single_seconds: float = 0.0

    @property
    def states_per_second(self) -> float:
        return self.states / self.seconds if self.seconds > 0 else float("nan")

    def to_dict(self) -> dict:
        batched = self.seconds - self.single_seconds
        return {"calls": self.calls, "states": self.states, "seconds": round(self.seconds, 4),
                "states_per_second": round(self.states_per_second, 1), "edges": self.edges,
                "edges_valid": self.edges_valid, "single_state_checks": self.single,
                "single_state_seconds": round(self.single_seconds, 4),
                "batched_states_per_second": round((self.states - self.single) / batched, 1)
                if batched > 0 else None}


class MotionChecker:
    """Margin checks of configurations and proven checks of straight segments for one cell."""

    def __init__(self, problem: Problem, cell: CellCollision | None = None,
                 margin: float = DEFAULT_MARGIN, target_motion: float = 0.08,
                 min_interval: float = 1e-4, pieces: str = "near_ends"):
        self.problem = problem
        self.cell = cell = cell or CellCollision(problem)
        self.margin, self.target_motion, self.min_interval = margin, target_motion, min_interval
        self.n = problem.n_arms
        self.stats = CheckStats()
        R = cell.reach_bounds()
        self.R = R
        # self pairs: relative motion only through the joints between the two links
        hi, between = cell.self_pair_motion(DOF)
        self._self_R = R[hi] * between  # (Ks, 6)
        self._inter_a = R[cell.inter_caps[:, 0]]  # (Ki, 6)
        self._inter_b = R[cell.inter_caps[:, 1]]
        n_other = len(cell.env_others)
        self._env_R = np.repeat(R[cell.moving], n_other, axis=0)  # (Ke, 6), env entry k order
        # where the pieces judge: near an end the capsules put inside the margin, or everywhere
        if pieces not in ("near_ends", "everywhere"):
            raise ValueError("pieces must be 'near_ends' or 'everywhere'")
        self.near = NearEnds.for_checker(self, everywhere=pieces == "everywhere")

    # ---------------------------------------------------------------------------------------
    def _evaluate(self, q: np.ndarray, exact_below: float):
        t0 = time.perf_counter()
        dist = self.cell.evaluate(q, gradients=False, exact_below=exact_below)
        self.stats.seconds += time.perf_counter() - t0
        self.stats.calls += 1
        self.stats.states += len(q)
        return dist

    _flat = staticmethod(flat)

    def min_distance(self, q: np.ndarray, exact_below: float | None = None) -> np.ndarray:
        """Per-configuration minimum capsule distance (M,) of q (M, N, 6); exact below
        ``exact_below`` (default: the margin), a lower bound above it."""
        eb = self.margin if exact_below is None else exact_below
        return self._flat(self._evaluate(np.asarray(q, float), eb)).min(axis=1)

    def valid(self, q: np.ndarray) -> np.ndarray:
        """Whether each configuration (M, N, 6) keeps the margin (near a start or goal inside
        it, what ``near_ends`` requires there)."""
        if self.near is None:
            return self.min_distance(q) >= self.margin
        q = np.asarray(q, float)
        dist = self._evaluate(q, self.margin)
        return self.near.config_check(self._flat(dist), dist, q)

    def state_valid(self, q: np.ndarray) -> bool:
        t0 = time.perf_counter()
        ok = bool(self.valid(np.asarray(q, float).reshape(1, self.n, DOF))[0])
        self.stats.single += 1
        self.stats.single_seconds += time.perf_counter() - t0
        return ok

    def motion_bounds(self, dq: np.ndarray) -> np.ndarray:
        """Flattened (same order as ``_flat``) bound on each pair's distance change along a
        straight segment with joint change dq (N, 6)."""
        cell = self.cell
        adq = np.abs(dq)
        parts = [adq @ self._self_R.T]  # (N, Ks)
        if len(cell.arm_pairs):
            ia, ib = cell.arm_pairs[:, 0], cell.arm_pairs[:, 1]
            parts.append(adq[ia] @ self._inter_a.T + adq[ib] @ self._inter_b.T)  # (P, Ki)
        parts.append(adq @ self._env_R.T)  # (N, Ke)
        return np.concatenate([p.ravel() for p in parts])

    def segment_clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight segment a -> b (N, 6 each) provably keeps the margin."""
        self.stats.edges += 1
        a, b = np.asarray(a, float).reshape(self.n, DOF), np.asarray(b, float).reshape(self.n, DOF)
        dq = b - a
        delta = self.motion_bounds(dq)
        if self.near is not None:
            zone_lo, zone_hi = self.near.segment_zones(a, dq)
            if np.any((zone_lo <= zone_hi) & np.isfinite(self.near.required)):
                return self._segment_clear_near(a, dq, delta, zone_lo, zone_hi)
        dmax = float(delta.max()) if delta.size else 0.0
        k0 = max(1, int(np.ceil(dmax / self.target_motion)))
        margin = self.margin
        exact_below = margin + 0.5 * dmax / k0 + 0.01

        def measure(fr: np.ndarray) -> np.ndarray | None:
            d = self._flat(self._evaluate(a[None] + fr[:, None, None] * dq[None], exact_below))
            return None if np.any(d.min(axis=1) < margin) else d

        return self._prove(np.linspace(0.0, 1.0, k0 + 1), measure, delta, lambda lo_f, hi_f: margin)

    def _prove(self, fr: np.ndarray, measure, bound: np.ndarray, required) -> bool:
        """The interval proof of the module doc over a segment's fractions: ``measure(fr)`` gives
        the (flat) distances at samples, None when a sample itself does not keep what it must;
        ``bound`` each entry's motion bound over the whole segment; ``required(lo, hi)`` what
        each entry must keep in the intervals (lo, hi). Intervals not proven are halved."""
        d = measure(fr)  # the start is measured too (its distances enter the first interval's proof)
        if d is None:
            return False
        lo_f, hi_f, lo_d, hi_d = fr[:-1], fr[1:], d[:-1], d[1:]
        while True:
            width = hi_f - lo_f
            proven = 0.5 * (lo_d + hi_d - width[:, None] * bound[None]) >= required(lo_f, hi_f)
            open_ = ~np.all(proven, axis=1)
            if not np.any(open_):
                self.stats.edges_valid += 1
                return True
            if np.any(width[open_] < self.min_interval):
                return False  # hugging what it must keep: count it as touching
            lo_f, hi_f, lo_d, hi_d = lo_f[open_], hi_f[open_], lo_d[open_], hi_d[open_]
            mid = 0.5 * (lo_f + hi_f)
            dm = measure(mid)
            if dm is None:
                return False
            lo_f, hi_f = np.concatenate([lo_f, mid]), np.concatenate([mid, hi_f])
            lo_d, hi_d = np.concatenate([lo_d, dm]), np.concatenate([dm, hi_d])

    def _segment_clear_near(self, a: np.ndarray, dq: np.ndarray, delta: np.ndarray,
                            zone_lo: np.ndarray, zone_hi: np.ndarray) -> bool:
        """``segment_clear`` for a segment that passes near a start or goal the capsules put
        inside the margin: the same proof, the near entries on the better of the two bounds with
        the larger motion bound, and what they must keep inside their zones (``near_ends``; the
        zones' borders are samples)."""
        near, margin = self.near, self.margin
        cols = near.entries
        # a near entry's samples may be on the fine bound: its intervals use the larger motion
        # bound (valid for the larger of the two distances) everywhere
        bound = delta.copy()
        bound[cols] = np.maximum(delta[cols], near.fine_motion(dq))
        dmax = float(bound.max())
        k0 = max(1, int(np.ceil(dmax / self.target_motion)))
        exact_below = margin + 0.5 * dmax / k0 + 0.01
        some = zone_lo <= zone_hi
        borders = np.concatenate([zone_lo[some], zone_hi[some]])
        borders = borders[(borders > 0.0) & (borders < 1.0)]

        def measure(fr: np.ndarray) -> np.ndarray | None:
            q = a[None] + fr[:, None, None] * dq[None]
            dist = self._evaluate(q, exact_below)
            raw = self._flat(dist)
            f = fr[:, None, None]  # a zone's border inside the segment keeps the margin already
            zone = (((zone_lo[None] < f) | (zone_lo[None] <= 0.0)) & ((f < zone_hi[None]) | (zone_hi[None] >= 1.0))
                    & some[None])
            need = near.requirements(zone)  # (S, E)
            if np.any(raw[:, cols] < margin):
                raw[:, cols] = near.refine(dist, q)[:, cols]
            ok = np.all(np.delete(raw, cols, axis=1) >= margin, axis=1) & np.all(raw[:, cols] >= need, axis=1)
            return raw if bool(np.all(ok)) else None

        def required(lo_f: np.ndarray, hi_f: np.ndarray) -> np.ndarray:
            inside = (zone_lo[None] <= lo_f[:, None, None]) & (hi_f[:, None, None] <= zone_hi[None])
            out = np.full((len(lo_f), len(delta)), margin)
            out[:, cols] = near.requirements(inside)
            return out

        return self._prove(np.unique(np.concatenate([np.linspace(0.0, 1.0, k0 + 1), borders])),
                           measure, bound, required)

    def path_clear(self, waypoints: np.ndarray) -> bool:
        """Every segment of a polyline (W, N, 6) provably keeps the margin."""
        w = np.asarray(waypoints, float)
        return all(self.segment_clear(w[i], w[i + 1]) for i in range(len(w) - 1))


# -------------------------------------------------------------------------------------------

@dataclass
class Outcome:
    """What a baseline found, before it becomes a Plan."""

    timed: TimedPath | None
    iterations: int = 0
    message: str = ""
    converged: bool = False
    costs: list[float] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def finish_plan(problem: Problem, route: str, outcome: Outcome, started: float,
                time_limit: float, validator: CellValidator) -> Plan:
    """Validate a timed path with the shared validator and wrap it as a Plan.

    Without a path (the planner found nothing), the plan is the start held for the horizon,
    marked unsuccessful (it does not reach the goal), so every baseline always returns a Plan.
    """
    start, goal = start_goal(problem)
    timed = outcome.timed
    if timed is None:
        T = problem.steps
        q = np.repeat(start[None], T + 1, axis=0)
        qd, qdd = np.zeros_like(q), np.zeros((T, problem.n_arms, DOF))
    else:
        q, qd, qdd = timed.q, timed.qd, timed.qdd
    report = validator.validate(q, qd, qdd)
    elapsed = time.perf_counter() - started
    in_time = elapsed <= time_limit
    success = bool(timed is not None and report.valid and in_time)
    message = outcome.message
    if timed is not None and not report.valid:
        message = f"{message}: {'; '.join(report.issues)}" if message else "; ".join(report.issues)
    elif timed is not None and not in_time:
        message = f"{message}; over the time limit ({elapsed:.2f} s > {time_limit:g} s)"
    validation = report.to_dict()
    validation["planner"] = outcome.extra
    return Plan(problem=problem.name, dt=problem.dt, arm_names=tuple(a.name for a in problem.arms),
                q=q, qd=qd, qdd=qdd, success=success, iterations=int(outcome.iterations),
                planning_time_s=elapsed, route=route, converged=outcome.converged,
                message=message, costs=list(outcome.costs), validation=validation, goal=goal)
