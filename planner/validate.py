"""Validation of a finished trajectory over its continuous motion.

The motion between knots is the plan's own: constant acceleration per step. The validator
checks

* collisions: for every capsule pair and every step, either the step is *proven* clear, or
  the pair is measured (closed form for capsules, spheres and the floor, coal for boxes and
  cylinders; tests/test_solver.py cross-checks verdicts with pinocchio + coal) at
  ``max(min_substeps, delta / resolution)`` sub-steps. A step is proven clear for a pair when
  ``(d(t) + d(t+1) - delta) / 2 >= clearance``, where d are the closed-form capsule distances
  at the two knots (tests/test_geometry.py checks them against coal) and delta bounds how far
  the two capsules can move during the step: joint path lengths (|qd| is linear within a step,
  so its maximum is at a knot) times the lever of each joint (measured at the knot, plus what
  the downstream joints' motion can add). With resolution = 2 * clearance, sub-sampling proves
  the rest clear too or finds the contact;
* position limits over the continuous motion (knots and each parabola's vertex), velocity
  limits at knots (velocity is linear in between), acceleration limits;
* the goal (every joint within ``goal_tolerance``) and rest at the end.

The clearance is the problem's. A start or goal may already be closer than that (loading
refuses only states that touch): then, for each pair that is, the plan may stay that close
(1 mm less, for rounding) near that end -- while every arm of the pair is within
``NEAR_END_RAD`` of its start (goal) configuration and until the pair first reaches the
clearance -- and nowhere else. ``ValidationReport.relaxed`` says where.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .collision import CellCollision, capsule_world
from .compiled import kernel
from .fine import refined
from .kinematics import chain_reach
from .problem import Problem
from .robot import DOF

NEAR_END_RAD = 0.2  # rad (every joint): "near" a start or goal that is inside the clearance
END_TOLERANCE = 0.001  # m: how much closer than at the end itself the plan may come there
FINE_MAX_SAMPLES = 512  # per (step, link pair) the fine model is asked to prove


COLLISION_ISSUE = "collision at"  # how a collision issue of ``ValidationReport.issues`` starts


@dataclass
class ValidationReport:
    valid: bool
    collision_free: bool
    within_limits: bool
    at_goal: bool
    at_rest: bool
    min_distance: float  # m, over all pairs and all of the motion that was measured
    max_goal_error: float  # rad
    max_final_speed: float  # rad/s
    issues: list[str] = field(default_factory=list)
    substep_samples: int = 0  # (pair, sub-step) distances measured
    collision_group: str = ""  # "self", "inter" or "env" for the first contact found
    relaxed: list[str] = field(default_factory=list)  # pairs allowed inside the clearance, where

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in (
            "valid", "collision_free", "within_limits", "at_goal", "at_rest", "min_distance",
            "max_goal_error", "max_final_speed", "issues", "substep_samples", "collision_group",
            "relaxed")}


def per_config_minimum(dist) -> np.ndarray:
    """Smallest distance of every configuration of a batch (over all pair groups)."""
    groups = [g.d.reshape(g.d.shape[0], -1).min(axis=1)
              for g in (dist.self_, dist.inter, dist.env) if g.d.size]
    return np.min(groups, axis=0)


class CellValidator:
    """Validates finished plans for one problem's cell."""

    def __init__(self, problem: Problem, cell: CellCollision | None = None,
                 clearance: float | None = None, min_substeps: int = 10,
                 goal_tolerance: float = 0.05, rest_tolerance: float = 0.01):
        self.problem = problem
        self.cell = cell or CellCollision(problem)
        clearance = problem.clearance if clearance is None else clearance
        self.clearance, self.min_substeps = clearance, min_substeps
        self.resolution = 2.0 * max(clearance, 0.005)  # sub-step spacing (a 0 clearance needs one too)
        self.screen_distance = 0.5  # m: exact knot distances below this bounding-sphere gap
        self.goal_tolerance, self.rest_tolerance = goal_tolerance, rest_tolerance
        self.arm = arm = problem.robot
        self.n = problem.n_arms
        # Lever-arm slack: how much downstream joints (k > j) can lengthen joint j's lever,
        # per unit path of joint k: the chain distance from joint k's origin to the capsule.
        cell = self.cell
        self.chain_reach = chain_reach(arm, cell.p0, cell.p1, np.broadcast_to(cell.joint, cell.radius.shape))
        # The start and goal distances of every pair: those inside the clearance are allowed
        # to stay that close near their end.
        ends = np.array([[a.start for a in problem.arms], [a.goal for a in problem.arms]])
        self._ends = ends
        # (exact where it matters: a pair closer than the clearance has a sphere gap below it)
        end_dist = cell.evaluate(ends, gradients=False, exact_below=clearance + 1e-3,
                                 times=np.array([0.0, problem.horizon]))
        self._end_capsules = {g: pd.d for g, pd in end_dist.groups().items()}
        # where the capsules are inside the clearance at an end, the game's knots are judged on
        # the fine model near that end (``knots_clear``): the end itself cannot move away
        self.near_fine_ends = any(bool(np.any(d < clearance)) for d in self._end_capsules.values() if d.size)
        end_dist = refined(cell.fine, end_dist, ends, clearance, times=np.array([0.0, problem.horizon]))
        self._end_d = {g: pd.d for g, pd in end_dist.groups().items()}
        self.relaxing = any(bool(np.any(d < clearance)) for d in self._end_d.values() if d.size)
        self._pairs: dict[tuple, tuple] = {}  # capsule entry -> fine link pair (``_entry_pair``)

    # ---------------------------------------------------------------------------------------
    def _joint_motion(self, q: np.ndarray, path: np.ndarray) -> np.ndarray:
        """Bound (T, N, C, 6) on how far each joint's motion moves each capsule's axis per step.

        Joint j contributes its path length times its lever: the distance from its axis to the
        capsule's axis ends at the step's first knot, plus what the downstream joints' motion
        during the step can add to that distance.
        """
        cell = self.cell
        frames = cell.frames(q[:-1])
        end0, end1, _, _ = capsule_world(frames.poses, cell.joint, cell.p0, cell.p1)  # (compiled)
        lever = _levers(end0, end1, np.ascontiguousarray(frames.origins), np.ascontiguousarray(frames.axes),
                        cell.joint.astype(np.int64))
        moving = np.arange(1, DOF + 1)[None, :] <= cell.joint[:, None]  # (C, 6)
        # downstream slack for joint j: sum over joints k > j of path_k * chain reach_k
        reach = path[:, :, None, :] * self.chain_reach[None]  # (T, N, C, 6)
        slack = np.cumsum(reach[..., ::-1], axis=-1)[..., ::-1] - reach
        return path[:, :, None, :] * (lever + slack) * moving

    def _arms_of(self, group: str) -> list[tuple[int, ...]]:
        """The arms of each ``g`` index of a group (an arm, or the two arms of an arm pair)."""
        if group == "inter":
            return [tuple(int(x) for x in p) for p in self.cell.arm_pairs]
        return [(a,) for a in range(self.n)]

    def thresholds(self, group: str, d: np.ndarray, q: np.ndarray,
                   end_distances: dict[str, np.ndarray] | None = None) -> np.ndarray | float:
        """What each entry (knot, g, k) of a group must keep: the clearance, or near a start
        or goal that is inside it, that end's own distance (see the module doc). The ends'
        distances are the fine model's where the capsules could not tell (``end_distances``:
        others, e.g. the capsules' own)."""
        c = self.clearance
        if end_distances is None and not self.relaxing:
            return c
        end_d = (self._end_d if end_distances is None else end_distances)[group]
        if not end_d.size or not np.any(end_d < c):
            return c
        thr = np.full(d.shape, c)
        arms = self._arms_of(group)
        T1 = d.shape[0]
        for e, order in ((0, range(T1)), (1, range(T1 - 1, -1, -1))):
            near = np.max(np.abs(q - self._ends[e][None]), axis=-1) <= NEAR_END_RAD  # (T+1, N)
            for g, k in zip(*np.nonzero(end_d[e] < c)):
                allowed = max(float(end_d[e, g, k]) - END_TOLERANCE, 0.0)
                for t in order:
                    if not all(near[t, a] for a in arms[g]) or d[t, g, k] >= c:
                        break
                    thr[t, g, k] = min(thr[t, g, k], allowed)
        return thr

    def relaxed_notes(self, thresholds: dict[str, np.ndarray | float]) -> list[str]:
        notes = []
        dt = self.problem.dt
        for group, thr in thresholds.items():
            if np.isscalar(thr):
                continue
            for g, k in zip(*np.nonzero(np.any(thr < self.clearance, axis=0))):
                knots = np.nonzero(thr[:, g, k] < self.clearance)[0]
                lo = float(thr[:, g, k].min())
                where = []
                if knots[0] == 0:
                    where.append(f"near the start (t <= {knots[knots < len(thr) // 2 + 1].max() * dt:.1f} s)"
                                 if np.any(knots < len(thr) // 2 + 1) else "near the start")
                if knots[-1] == len(thr) - 1:
                    where.append(f"near the goal (t >= {knots[knots >= len(thr) // 2].min() * dt:.1f} s)")
                notes.append(f"{self.cell.describe_entry(group, int(g), int(k))}: allowed down to "
                             f"{lo * 1e3:.1f} mm (clearance {self.clearance * 1e3:g} mm) "
                             + " and ".join(where))
        return notes

    def knots_clear(self, dist, q: np.ndarray) -> bool:
        """Every pair keeps what it must at every knot (the solver's quick check)."""
        if not self.near_fine_ends:
            return bool(dist.minimum() >= self.clearance)
        # Near a start or goal the capsules put inside the clearance, the knots are judged on
        # the fine model (the end cannot move away; what may be kept there is the fine
        # model's); elsewhere the capsules' verdict stands, so the game goes on until its own
        # model is clear, as the cost wants.
        zone = {g: np.where(np.asarray(self.thresholds(g, pd.d, q, self._end_capsules)) < self.clearance,
                            self.clearance, -np.inf) for g, pd in dist.groups().items() if pd.d.size}
        dist = refined(self.cell.fine, dist, q, zone)
        for group, pd in dist.groups().items():
            if pd.d.size and np.any(pd.d < self.thresholds(group, pd.d, q)):
                return False
        return True

    def _entry_pair(self, group: str, g: int, k: int) -> tuple:
        """The fine model's link pair of a capsule entry (``FineModel.entry_pair``), kept."""
        key = (group, g, k)
        if key not in self._pairs:
            self._pairs[key] = self.cell.fine.entry_pair(group, g, k)
        return self._pairs[key]

    def _fine_step(self, t: int, pair: tuple, need: float, q: np.ndarray, qd: np.ndarray,
                   qdd: np.ndarray, first_tau: float) -> tuple[bool, float, float]:
        """Step t of a link pair on the fine model: (proven clear, smallest distance measured,
        when the first violation is). First at ``first_tau`` (where the capsules are deepest:
        a real contact is usually confirmed by that one measure), then samples the step and proves
        each interval between samples keeps ``need`` -- ``(h_i + h_i+1 - delta_i) / 2 >= need``,
        delta_i bounding how far any point of the two links can move in it (``FineModel.levers``
        times each joint's largest speed in the interval, plus a moving sphere's path) --
        halving intervals it cannot prove, up to ``FINE_MAX_SAMPLES`` samples."""
        cell, dt, fine = self.cell, self.problem.dt, self.cell.fine
        other = pair[1]
        w = fine.pair_levers(pair)
        speed = float(np.linalg.norm(cell.moving_spheres[other[1]].velocity)) if other[0] == "moving" else 0.0

        def at(taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            tau = taus[:, None, None]
            configs = q[t] + qd[t] * tau + 0.5 * qdd[t] * tau * tau
            poses = cell.frames(configs).poses
            h = np.array([fine.distance(pair, poses[i], t * dt + taus[i]) for i in range(len(taus))])
            return h, np.abs(qd[t] + qdd[t] * tau)

        h_first, _ = at(np.array([first_tau]))
        if h_first[0] < need:
            return False, float(h_first[0]), float(t * dt + first_tau)
        taus = np.linspace(0.0, dt, self.min_substeps + 1)
        h, v = at(taus)
        while True:
            low = float(h.min())
            if low < need:
                return False, low, float(t * dt + taus[int(np.argmax(h < need))])
            delta = ((np.maximum(v[:-1], v[1:]) * w[None]).sum(axis=(1, 2)) + speed) * np.diff(taus)
            open_ = np.nonzero(0.5 * (h[:-1] + h[1:] - delta) < need)[0]
            if not len(open_):
                return True, low, -1.0
            if len(taus) + len(open_) > FINE_MAX_SAMPLES:
                return False, low, float(t * dt + taus[open_[0]])
            mid = (taus[open_] + taus[open_ + 1]) / 2
            hm, vm = at(mid)
            order = np.argsort(np.concatenate([taus, mid]), kind="stable")
            taus = np.concatenate([taus, mid])[order]
            h, v = np.concatenate([h, hm])[order], np.concatenate([v, vm])[order]

    @staticmethod
    def _path_lengths(qd: np.ndarray, qdd: np.ndarray, dt: float) -> np.ndarray:
        """Exact joint path length of each step (T, N, 6) under constant acceleration."""
        v0, v1 = qd[:-1], qd[1:]
        straight = np.abs(v0 + v1) * dt / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            turning = (v0 * v0 + v1 * v1) / (2 * np.abs(qdd))
        return np.where(v0 * v1 < 0, turning, straight)

    def validate(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> ValidationReport:
        """q, qd: (T+1, N, 6) knots; qdd: (T, N, 6) constant accelerations between them."""
        problem, lim, cell = self.problem, self.arm.limits, self.cell
        dt = problem.dt
        issues: list[str] = []
        names = [a.name for a in problem.arms]
        joints = self.arm.joint_names

        # Limits: position over the continuous motion (knots and each parabola's vertex).
        tol = 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(np.abs(qdd) > 1e-12, -qd[:-1] / qdd, -1.0)
        vertex = np.where((tau > 0) & (tau < dt), q[:-1] + qd[:-1] * tau + 0.5 * qdd * tau * tau, q[:-1])
        within = True
        for arr in (q, vertex):
            bad = np.argwhere((arr < lim.position_lower - tol) | (arr > lim.position_upper + tol))
            if len(bad):
                t, a, j = bad[0]
                issues.append(f"{names[a]} {joints[j]} leaves its position limits near t = {t * dt:.2f} s")
                within = False
                break
        for values, limit, what, unit in ((qd, lim.velocity, "velocity", "rad/s"),
                                          (qdd, lim.acceleration, "acceleration", "rad/s^2")):
            bad = np.argwhere(np.abs(values) > limit + tol)
            if len(bad):
                t, a, j = bad[0]
                issues.append(f"{names[a]} {joints[j]} {what} {values[t, a, j]:.3f} {unit} exceeds "
                              f"{limit[j]:.3f} at t = {t * dt:.2f} s")
                within = False

        goal = np.array([a.goal for a in problem.arms])
        goal_err = float(np.max(np.abs(q[-1] - goal)))
        at_goal = goal_err <= self.goal_tolerance
        if not at_goal:
            issues.append(f"final configuration {goal_err:.3f} rad from the goal "
                          f"(tolerance {self.goal_tolerance})")
        final_speed = float(np.max(np.abs(qd[-1])))
        at_rest = final_speed <= self.rest_tolerance
        if not at_rest:
            issues.append(f"not at rest at the end ({final_speed:.3f} rad/s)")

        # Collisions: screen every (step, pair) with the motion bound; sample the steps that
        # are not proven clear. Pairs whose bounding spheres are far apart keep that gap, a
        # lower bound, which is all the screen needs.
        contrib = self._joint_motion(q, self._path_lengths(qd, qdd, dt))  # (T, N, C, 6)
        move = contrib.sum(-1)
        # A pair whose knot distances are both >= clearance + its step's motion / 2 is proven
        # clear; its motion is at most twice the largest capsule's: pairs farther apart than
        # clearance + that need no exact distance (their bounding-sphere gap proves them).
        screen = min(self.screen_distance, self.clearance + float(move.max(initial=0.0)) + 1e-3)
        dist = cell.evaluate(q, gradients=False, exact_below=screen, times=np.arange(len(q)) * dt)
        # env entry k is (moving capsule k // n_other, static thing k % n_other)
        env_move = np.repeat(move[:, :, cell.moving], len(cell.env_others), axis=-1)
        if len(cell.moving_spheres):  # a moving sphere moves too: its path per step adds
            env_move = env_move + np.tile(cell.moving_speed() * dt, len(cell.moving))
        # A self pair only moves apart or together through the joints between its links.
        a_idx, b_idx = cell.self_pairs[:, 0], cell.self_pairs[:, 1]
        cols = np.arange(DOF)[None, :]
        between = (cols >= cell.joint[a_idx][:, None]) & (cols < cell.joint[b_idx][:, None])
        self_move = np.einsum("tnkj,kj->tnk", contrib[:, :, b_idx], between.astype(float))
        groups = [("self", dist.self_.d, self_move), ("env", dist.env.d, env_move)]
        if len(cell.arm_pairs):
            ia, ib = cell.arm_pairs[:, 0], cell.arm_pairs[:, 1]
            ca, cb = cell.inter_caps[:, 0], cell.inter_caps[:, 1]
            groups.append(("inter", dist.inter.d, move[:, ia][:, :, ca] + move[:, ib][:, :, cb]))
        thr = {name: self.thresholds(name, d, q) for name, d, _ in groups}
        step_thr = {name: (t if np.isscalar(t) else np.minimum(t[:-1], t[1:])) for name, t in thr.items()}
        # Knots the capsules put closer than allowed, measured again on the fine model.
        knot_d = {g: pd.d for g, pd in refined(cell.fine, dist, q, thr, times=np.arange(len(q)) * dt).groups().items()}
        min_d = float(min((d.min() for d in knot_d.values() if d.size), default=np.inf))
        hit: tuple[float, str, str] | None = None  # (time, description, group)
        for name, _, _ in groups:  # the earliest knot where a pair is closer than it may be
            d = knot_d[name]
            if d.size:
                bad = np.argwhere(d < thr[name])
                if len(bad) and (hit is None or bad[0][0] * dt < hit[0]):
                    t, g, kk = (int(x) for x in bad[0])
                    hit = (t * dt, f"{cell.describe_entry(name, g, kk)} (distance {d[t, g, kk]:.3f} m)", name)
        # The (step, pair) entries not proven clear, and per step the largest motion among them.
        flagged = {}
        need = np.zeros(q.shape[0] - 1)
        for name, d, delta in groups:
            if d.size:
                bound = 0.5 * (d[:-1] + d[1:] - delta)
                entries = np.nonzero(bound < step_thr[name])
                flagged[name] = entries
                np.maximum.at(need, entries[0], delta[entries])
        steps = np.nonzero(need > 0)[0]
        samples = 0
        if hit is None and len(steps):
            # Sub-step configurations of the flagged steps; first_row[t] is step t's first one.
            n_sub = np.maximum(self.min_substeps, np.ceil(need[steps] / self.resolution)).astype(int)
            per_step = np.zeros(q.shape[0] - 1, dtype=int)
            per_step[steps] = n_sub - 1
            first_row = np.concatenate([[0], np.cumsum(per_step)[:-1]])
            t_idx = np.repeat(steps, n_sub - 1)
            frac = np.concatenate([np.arange(1, n) / n for n in n_sub])
            tau_s = (frac * dt)[:, None, None]
            axes = cell.capsule_axes(q[t_idx] + qd[t_idx] * tau_s + 0.5 * qdd[t_idx] * tau_s ** 2)
            # (step, group, link pair) -> (need, group, g, k, deepest capsule d, its time in the step)
            suspects: dict[tuple, tuple] = {}
            for name, (t, g, k) in flagged.items():
                if len(t) == 0:
                    continue
                count = per_step[t]
                rows = np.repeat(first_row[t], count) + (
                    np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
                g_rows, k_rows = np.repeat(g, count), np.repeat(k, count)
                d = cell.distances_at(axes, name, rows, g_rows, k_rows, times=(t_idx + frac) * dt)
                samples += len(d)
                st = step_thr[name]
                need_here = st if np.isscalar(st) else st[t_idx[rows], g_rows, k_rows]
                bad = d < need_here
                if np.any(~bad):
                    min_d = min(min_d, float(d[~bad].min()))
                # the steps where capsules come too close: per link pair, the fine model's turn
                bad_at = np.nonzero(bad)[0]
                if not len(bad_at):
                    continue
                need_bad = np.broadcast_to(need_here, d.shape)[bad_at]
                entry = np.stack([t_idx[rows[bad_at]], g_rows[bad_at], k_rows[bad_at]], axis=1)
                order = np.lexsort((d[bad_at], entry[:, 2], entry[:, 1], entry[:, 0]))
                first = np.ones(len(order), dtype=bool)  # the deepest sample of each (step, entry)
                first[1:] = np.any(entry[order[1:]] != entry[order[:-1]], axis=1)
                for e in order[first]:
                    ts, g_e, k_e = (int(x) for x in entry[e])
                    key = (ts, name, self._entry_pair(name, g_e, k_e))
                    depth, tau = float(d[bad_at[e]]), float(frac[rows[bad_at[e]]] * dt)
                    old = suspects.get(key)
                    need_e = float(need_bad[e]) if old is None else min(float(need_bad[e]), old[0])
                    if old is None or depth < old[4]:
                        suspects[key] = (need_e, name, g_e, k_e, depth, tau)
                    else:
                        suspects[key] = (need_e, *old[1:])
            # Earliest step first, and in a step the deepest capsule contact first (the likeliest
            # real one); the first contact the pieces confirm ends the search (the plan is invalid).
            for (t, name, pair), (need_f, _, g, k, _, tau) in sorted(suspects.items(),
                                                                     key=lambda kv: (kv[0][0], kv[1][4])):
                if hit is not None and t * dt >= hit[0]:
                    break
                clear, low, when = self._fine_step(t, pair, need_f, q, qd, qdd, tau)
                min_d = min(min_d, low)
                if not clear:
                    where = cell.describe_entry(name, g, k)
                    hit = (when, f"{where} (distance {low:.3f} m)", name)
                    break
        collision_free = hit is None
        group = hit[2] if hit is not None else ""
        if hit is not None:
            issues.append(f"{COLLISION_ISSUE} t = {hit[0]:.3f} s: {hit[1]} (clearance {self.clearance} m)")
        return ValidationReport(
            valid=collision_free and within and at_goal and at_rest,
            collision_free=collision_free, within_limits=within, at_goal=at_goal,
            at_rest=at_rest, min_distance=min_d, max_goal_error=goal_err,
            max_final_speed=final_speed, issues=issues, substep_samples=samples,
            collision_group=group, relaxed=self.relaxed_notes(thr))


@kernel("(f8[:, :, :, ::1],) * 4 + (i8[::1],)")
def _levers(end0: np.ndarray, end1: np.ndarray, origins: np.ndarray, axes: np.ndarray,
            joint: np.ndarray) -> np.ndarray:
    """(T, N, C, 6): distance from joint j's axis (origins, axes (T, N, 6, 3)) to the farther
    of capsule c's axis ends (end0, end1 (T, N, C, 3)), for the joints that move it (0 else)."""
    T, N, C = end0.shape[0], end0.shape[1], end0.shape[2]
    out = np.zeros((T, N, C, 6))
    for t in range(T):
        for n in range(N):
            for c in range(C):
                for j in range(min(joint[c], 6)):
                    ax, ay, az = axes[t, n, j, 0], axes[t, n, j, 1], axes[t, n, j, 2]
                    best = 0.0
                    for e in range(2):
                        p = end0 if e == 0 else end1
                        vx = p[t, n, c, 0] - origins[t, n, j, 0]
                        vy = p[t, n, c, 1] - origins[t, n, j, 1]
                        vz = p[t, n, c, 2] - origins[t, n, j, 2]
                        cx, cy, cz = vy * az - vz * ay, vz * ax - vx * az, vx * ay - vy * ax
                        r = np.sqrt(cx * cx + cy * cy + cz * cz)
                        if r > best:
                            best = r
                    out[t, n, c, j] = best
    return out
