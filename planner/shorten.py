"""Shortening a valid plan: every arm's detour shrunk toward its straight line, kept valid.

The game's solutions are smooth but often wide: its control cost (squared accelerations) barely
notices a broad detour, so an arm that had to leave the straight line to pass something keeps a
larger sideways excursion than it needs (BENCHMARKS.md, "Shortening": over the full joint
ranges, path length / straight line 1.058-1.069 without this, 1.026-1.046 with it).

The shortening map, per arm i with chord c_i = goal_i - start_i and P_i the projector onto it
(0 when the arm does not move), is the constant affine map

    q -> start_i + M_i(beta) (q - start_i),   M_i(beta) = P_i + beta (I - P_i),  0 <= beta <= 1,

applied to every knot: the motion along the chord is kept, the sideways part scaled by beta.
Being linear and constant in time it maps the plan's double-integrator motion onto one: qd and
qdd map by M_i too, so the knots stay consistent, the start state is kept (the start is at
rest) and the goal error can only shrink (M_i maps goal - start onto itself). The map from the
plan shrunk by beta to the one shrunk by beta' < beta is M_i(beta' / beta), a contraction, so
the path length can only fall as beta does. One beta for every arm is bisected on the knot
distances first (cheap: one distance pass per trial), then, for each arm still more than 2 %
off its line, that arm's below it (one arm may need its detour where another does not); then
the whole motion is validated as every plan is (limits, continuous collisions). If that
fails, the common beta alone, then halfway back to 1, are tried; if they fail too the plan is
kept as it was.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .plan import path_length
from .validate import CellValidator, ValidationReport, per_config_minimum

KNOT_MARGIN = 0.004  # m beyond the clearance the bisection asks of the knots: the motion
# between knots dips a few mm below them, which the final validation would otherwise reject
MIN_GAIN = 0.01  # plans within this share of their straight line are left alone (little to gain)
BISECTIONS = 4  # one beta for every arm, to 1/16
ARM_BISECTIONS = 2  # then each arm's below that, to a quarter of it,
SUSPECTS = 6  # failing knots a trial checks first
# m: a knot keeps what it must unless it falls this much short. A knot that keeps no more than
# it must at beta 1 (closer than the clearance plus the margin) and that the shrink barely
# moves (an arm on its chord, a knot at the goal) would otherwise pass or fail on the rounding
# of its recomputed distance: measured, one rounding-level change in the game's iterate took a
# full-range cell_obs plan from 1.019 to 1.044 of its straight line. The validator decides.
KNOT_TOLERANCE = 1e-6
ARM_PASS_ABOVE = 0.02  # for the arms the common factor leaves longer than this share of their line


@dataclass(frozen=True)
class Shortening:
    """What ``shorten`` did: each arm's factor and the path lengths (rad) before and after."""

    beta: tuple[float, ...]
    path_length_before: float
    path_length_after: float
    trials: int  # knot checks and validations run
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"beta": [round(b, 4) for b in self.beta],
                "path_length_before": round(self.path_length_before, 4),
                "path_length_after": round(self.path_length_after, 4), "trials": self.trials,
                "seconds": round(self.seconds, 4)}


def shrink_maps(start: np.ndarray, goal: np.ndarray, beta: float | np.ndarray) -> np.ndarray:
    """M_i(beta) (N, 6, 6) for starts and goals (N, 6); beta: one for all arms or (N,)."""
    chord = goal - start
    length = np.linalg.norm(chord, axis=-1, keepdims=True)
    u = np.where(length > 1e-9, chord / np.maximum(length, 1e-12), 0.0)
    proj = np.einsum("ni,nj->nij", u, u)
    return proj + np.asarray(beta, float)[..., None, None] * (np.eye(start.shape[-1]) - proj)


Motion = tuple[np.ndarray, np.ndarray, np.ndarray]  # q, qd (T+1, N, 6) and qdd (T, N, 6)


def shrunk(motion: Motion, goal: np.ndarray, beta: float | np.ndarray) -> Motion:
    """A motion (starting at ``motion[0][0]``) under the shortening map with factor ``beta``."""
    q, qd, qdd = motion
    start = q[0]
    M = shrink_maps(start, goal, beta)

    def mapped(x: np.ndarray) -> np.ndarray:  # C order: what the compiled kernels are built for
        return np.ascontiguousarray(np.einsum("nij,tnj->tni", M, x))

    return start + mapped(q - start), mapped(qd), mapped(qdd)


def worth_shortening(q: np.ndarray, goal: np.ndarray) -> bool:
    """Whether a path q (T+1, N, 6) is more than ``MIN_GAIN`` longer than its straight lines."""
    straight = float(np.sum(np.linalg.norm(goal - q[0], axis=-1)))
    return path_length(q) > straight * (1.0 + MIN_GAIN)


def shorten(motion: Motion, goal: np.ndarray, validator: CellValidator,
            longest: float | None = None, fallbacks: bool = True
            ) -> tuple[Motion, ValidationReport, Shortening] | None:
    """The shortest valid shrink of a motion that starts at rest (``validator``'s problem, at
    its dt): the shrunk motion, its validation and what was done; None when the motion is left
    as it is (nothing to gain, or no shrink validates). ``longest``: a shrink with a longer
    path (rad) is not wanted (not validated); ``fallbacks`` False: only the shortest shrink the
    knots allow is validated (not the common factor, then halfway back to 1, after it)."""
    started = time.perf_counter()
    if np.any(motion[1][0]):
        raise ValueError("shorten: the motion must start at rest (a moving start's velocity "
                         "would change under the map)")
    start = motion[0][0]
    before = path_length(motion[0])
    if not worth_shortening(motion[0], goal):
        return None
    if longest is not None and path_length(shrunk(motion, goal, 0.0)[0]) > longest:
        return None  # even on its chords (the narrowest shrink) the path is too long
    cell = validator.cell
    times = np.arange(motion[0].shape[0]) * validator.problem.dt
    clear_to = validator.clearance + KNOT_MARGIN
    trials = 0

    def least(q: np.ndarray, knots: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Each knot's smallest distance (exact below what the knots must keep)."""
        return per_config_minimum(cell.evaluate(q[knots], gradients=False, exact_below=clear_to,
                                                times=times[knots]))

    # What every knot must keep: the clearance plus the margin, or what the motion itself keeps
    # there if that is less (a start or goal may be that close; the validator has the last word).
    need = np.minimum(clear_to, least(motion[0]))
    suspects = np.zeros(0, dtype=int)  # knots that failed a trial: where the next one fails first

    def knots_keep(beta: np.ndarray) -> bool:
        nonlocal suspects
        q = shrunk(motion, goal, beta)[0]
        if len(suspects) and np.any(least(q, suspects) < need[suspects] - KNOT_TOLERANCE):
            return False  # a trial that fails mostly fails where the last one did
        short = np.nonzero(least(q) < need - KNOT_TOLERANCE)[0]
        if len(short):
            suspects = short[:SUSPECTS]
        return not len(short)

    def bisect(beta: np.ndarray, arms: slice | int, steps: int) -> np.ndarray:
        """beta with ``arms``' factor bisected ``steps`` times below its value (kept)."""
        nonlocal trials
        lo, hi = 0.0, float(np.max(beta[arms]))
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            trial = beta.copy()
            trial[arms] = mid
            trials += 1
            if knots_keep(trial):
                hi = mid
            else:
                lo = mid
        out = beta.copy()
        out[arms] = hi
        return out

    n = start.shape[0]
    together = bisect(np.ones(n), slice(None), BISECTIONS)  # every arm by one factor first
    each = together
    if n > 1:  # then each arm still well off its own line on its own (one may need its
        # detour where another does not)
        q = shrunk(motion, goal, together)[0]
        own = np.linalg.norm(np.diff(q, axis=0), axis=-1).sum(axis=0)  # (N,) each arm's path
        chord = np.linalg.norm(goal - start, axis=-1)
        for arm in np.nonzero(own > chord * (1.0 + ARM_PASS_ABOVE))[0]:
            each = bisect(each, int(arm), ARM_BISECTIONS)
    tried: list[np.ndarray] = []
    for beta in (each, together, 0.5 * (together + 1.0))[:3 if fallbacks else 1]:
        if np.all(beta >= 1.0):
            break
        if any(np.array_equal(beta, t) for t in tried):
            continue
        tried.append(beta)
        arrays = shrunk(motion, goal, beta)
        length = path_length(arrays[0])
        if longest is not None and length > longest:
            break  # the later ones are longer still
        trials += 1
        report = validator.validate(*arrays)
        if report.valid:
            return arrays, report, Shortening(tuple(float(b) for b in beta), before, length,
                                              trials, time.perf_counter() - started)
    return None
