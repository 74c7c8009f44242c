"""Shortening a valid plan: every arm's detour shrunk toward its straight line, kept valid.

The game's solutions are smooth but often wide: its control cost (squared accelerations) barely
notices a broad detour, so an arm that had to leave the straight line to pass something keeps a
larger sideways excursion than it needs (on problems over the full joint ranges a median of
1.4 rad at its widest, path length / straight line 1.066 on ring2).

The shortening map, per arm i with chord c_i = goal_i - start_i and P_i the projector onto it
(0 when the arm does not move), is the constant affine map

    q -> start_i + M_i(beta) (q - start_i),   M_i(beta) = P_i + beta (I - P_i),  0 <= beta <= 1,

applied to every knot: the motion along the chord is kept, the sideways part scaled by beta.
Being linear and constant in time it maps the plan's double-integrator motion onto one: qd and
qdd map by M_i too, so the knots stay consistent, the start state is kept (the start is at
rest) and the goal error can only shrink (M_i maps goal - start onto itself). The map from the
plan shrunk by beta to the one shrunk by beta' < beta is M_i(beta' / beta), a contraction, so
the path length can only fall as beta does. The smallest beta whose knots keep the clearance
is found by bisection on the
knot distances (cheap: one distance pass per trial), then the whole motion is validated as
every plan is (limits, continuous collisions); if that fails, beta halfway back to 1 is tried,
and if that fails too the plan is kept as it was.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .plan import Plan
from .validate import CellValidator, ValidationReport

KNOT_MARGIN = 0.004  # m beyond the clearance the bisection asks of the knots: the motion
# between knots dips a few mm below them, which the final validation would otherwise reject
MIN_GAIN = 0.01  # plans within this share of their straight line are left alone (little to gain)
BISECTIONS = 4  # beta to 1/16


@dataclass(frozen=True)
class Shortening:
    """What ``shorten`` did: the factor kept and the path lengths (rad) before and after."""

    beta: float
    path_length_before: float
    path_length_after: float
    trials: int  # knot checks and validations run
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"beta": round(self.beta, 4), "path_length_before": round(self.path_length_before, 4),
                "path_length_after": round(self.path_length_after, 4), "trials": self.trials,
                "seconds": round(self.seconds, 4)}


def shrink_maps(start: np.ndarray, goal: np.ndarray, beta: float) -> np.ndarray:
    """M_i(beta) (N, 6, 6) for starts and goals (N, 6)."""
    chord = goal - start
    length = np.linalg.norm(chord, axis=-1, keepdims=True)
    u = np.where(length > 1e-9, chord / np.maximum(length, 1e-12), 0.0)
    proj = np.einsum("ni,nj->nij", u, u)
    return proj + beta * (np.eye(start.shape[-1]) - proj)


def shrunk(plan: Plan, start: np.ndarray, goal: np.ndarray, beta: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plan's q, qd, qdd under the shortening map with factor ``beta``."""
    M = shrink_maps(start, goal, beta)

    def mapped(x: np.ndarray) -> np.ndarray:  # C order: what the compiled kernels are built for
        return np.ascontiguousarray(np.einsum("nij,tnj->tni", M, x))

    return start + mapped(plan.q - start), mapped(plan.qd), mapped(plan.qdd)


def shorten(plan: Plan, goal: np.ndarray, validator: CellValidator
            ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ValidationReport, Shortening] | None:
    """The shortest valid shrink of a valid plan that starts at rest: its (q, qd, qdd), its
    validation and what was done; None when the plan is left as it is (nothing to gain, or no
    shrink validates)."""
    started = time.perf_counter()
    if np.any(plan.qd[0]):
        raise ValueError("shorten: the plan must start at rest (a moving start's velocity "
                         "would change under the map)")
    start = plan.q[0]
    straight = float(np.sum(np.linalg.norm(goal - start, axis=-1)))
    before = plan.path_length()
    if before <= straight * (1.0 + MIN_GAIN):
        return None
    cell, dt = validator.cell, plan.dt
    times = np.arange(plan.q.shape[0]) * dt
    clear_to = validator.clearance + KNOT_MARGIN
    trials = 0

    def knots_keep(beta: float) -> bool:
        q = shrunk(plan, start, goal, beta)[0]
        dist = cell.evaluate(q, gradients=False, exact_below=clear_to, times=times)
        # the validator's knot rule (a start or goal inside the clearance may stay so near it),
        # with the margin on top
        return validator.knots_clear(dist, q, margin=KNOT_MARGIN)

    lo, hi = 0.0, 1.0  # hi: knots known to keep the clearance
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        trials += 1
        if knots_keep(mid):
            hi = mid
        else:
            lo = mid
    for beta in (hi, 0.5 * (hi + 1.0)):
        if beta >= 1.0:
            break
        trials += 1
        arrays = shrunk(plan, start, goal, beta)
        report = validator.validate(*arrays)
        if report.valid:
            after = float(np.sum(np.linalg.norm(np.diff(arrays[0], axis=0), axis=-1)))
            return arrays, report, Shortening(beta, before, after, trials,
                                              time.perf_counter() - started)
    return None
