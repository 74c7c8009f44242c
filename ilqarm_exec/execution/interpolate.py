"""Control-rate interpolation of a checked plan with Ruckig, and the synchronized stop / final
approach trajectories the executor switches to.

``PlanInterpolator`` turns a plan's knots (every dt, typically 0.1 s) into the jerk-limited motion
streamed at the control rate (500 Hz, the UR e-Series rate; 125 Hz for the CB-series rate). All
arms share one clock: segment k of every arm runs from k dt to (k+1) dt and reaches the knot
state exactly at (k+1) dt (the knots' accelerations are those of the plan check, see
``ilqarm_exec.execution.check``). Each segment is Ruckig's time-synchronized motion between the knot
states under the arm's velocity and acceleration limits and, by default (``smooth=True``), the
*least* jerk per joint with which that joint still makes the segment in dt (found by bisection,
never above the arm's jerk limit). With the full jerk limit Ruckig's fixed-duration profiles
run bang-coast-bang in every segment (the acceleration swings by up to the full planned
acceleration inside each 0.1 s step); with the least jerk they follow the planned
constant-acceleration motion about ten times closer (interior segments of the default cell's
plan: 2e-5 rad, 1e-3 rad/s, 0.01 rad/s^2 mean acceleration deviation, against 3e-4 / 1e-2 /
0.3). Building costs ~25 ms for two arms x 50 segments (3 ms without ``smooth``); a sample of
two arms ~7 us.

``stop_trajectory`` and ``final_approach`` return a ``SyncTrajectory``: one Ruckig trajectory per
arm, all stretched to the slowest arm's duration, sampled on the same clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import ruckig

from planner.plan import Plan
from planner.robot import DOF, UR_JOINT_NAMES, ArmLimits

from .check import (
    DEFAULT_DURATION_TOLERANCE,
    POSITION_TOLERANCE,
    LimitsArg,
    PlanRejected,
    Violation,
    arm_limits_list,
    check_plan,
    knot_accelerations,
    set_limits,
)

DEFAULT_RATE_HZ = 500.0
RATES_HZ = (500.0, 125.0)
KNOT_SNAP_S = 1e-9  # a sample time this close to a knot returns the knot state itself
NEGLIGIBLE = 1e-12  # rad, rad/s, rad/s^2: rounding, taken as zero by the final approach
_OK = (ruckig.Result.Working, ruckig.Result.Finished)


class _LeastJerk:
    """Per joint, the least jerk (a fraction of the limit) with which the joint alone still moves
    between two states in exactly ``dt`` (1-DoF Ruckig, log bisection)."""

    def __init__(self, rel: float = 2e-3, floor: float = 1e-4):
        self.otg = ruckig.Ruckig(1)
        self.inp = ruckig.InputParameter(1)
        self.traj = ruckig.Trajectory(1)
        self.rel, self.floor = rel, floor

    def _fits(self, jerk: float, dt: float) -> bool:
        self.inp.max_jerk = [jerk]
        try:
            result = self.otg.calculate(self.inp, self.traj)
        except (ruckig.RuckigError, ValueError):  # ValueError: a result code the binding
            return False                          # does not name (e.g. -101, too long)
        return result in _OK and self.traj.duration <= dt + 1e-12

    def jerks(self, p0, v0, a0, p1, v1, a1, limits: ArmLimits, dt: float) -> list[float]:
        out = []
        inp = self.inp
        inp.minimum_duration = dt
        for j in range(len(p0)):
            jmax = float(limits.jerk[j])
            inp.current_position = [p0[j]]
            inp.current_velocity = [v0[j]]
            inp.current_acceleration = [a0[j]]
            inp.target_position = [p1[j]]
            inp.target_velocity = [v1[j]]
            inp.target_acceleration = [a1[j]]
            inp.max_velocity = [float(limits.velocity[j])]
            inp.max_acceleration = [float(limits.acceleration[j])]
            if not self._fits(jmax, dt):  # infeasible even at the limit: keep the limit
                out.append(jmax)
                continue
            lo, hi = jmax * self.floor, jmax
            if self._fits(lo, dt):
                out.append(lo)
                continue
            while hi / lo > 1 + self.rel:
                mid = math.sqrt(lo * hi)
                if self._fits(mid, dt):
                    hi = mid
                else:
                    lo = mid
            out.append(hi)
        return out


class PlanInterpolator:
    """The plan as one synchronized, jerk-limited motion of all arms, sampleable at any time.

    ``sample(t)`` -> (q, qd, qdd), each (N, 6), for t in [0, duration] (clamped outside);
    exactly the knot state at t = k dt. ``rate_hz`` sets the streaming grid of ``times()`` /
    ``sample_index(i)`` / ``sample_all()``. The plan is checked first (``check=True``): a plan
    that fails ``check_plan`` raises ``PlanRejected``."""

    def __init__(self, plan: Plan, limits: LimitsArg = None, rate_hz: float = DEFAULT_RATE_HZ,
                 *, smooth: bool = True, check: bool = True,
                 tolerance: float = DEFAULT_DURATION_TOLERANCE,
                 reuse: PlanInterpolator | None = None, reuse_segments: int = 0):
        """``reuse``, ``reuse_segments``: an interpolator of a plan whose first
        ``reuse_segments`` + 1 knots (positions, velocities, knot accelerations) are this
        plan's (a splice: the running plan's), at the same limits and smoothing: those
        segments are taken from it instead of being solved again (none are when they differ:
        ``reused_segments`` says how many were)."""
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"control rate must be a positive number of Hz, got {rate_hz}")
        start = time.perf_counter()
        self.plan = plan
        self.arm_names = tuple(plan.arm_names)
        self.limits = arm_limits_list(limits, self.arm_names)
        if check:
            report = check_plan(plan, self.limits, tolerance=tolerance)
            if not report.ok:
                raise PlanRejected(report)
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.dt = float(plan.dt)
        self.steps = plan.steps
        self.duration = self.steps * self.dt
        self.q = np.array(plan.q, dtype=float)
        self.qd = np.array(plan.qd, dtype=float)
        self.qdd_plan = np.array(plan.qdd, dtype=float)
        self.knot_acc = knot_accelerations(self.qdd_plan)
        n = len(self.arm_names)
        otg = ruckig.Ruckig(DOF)
        inp = ruckig.InputParameter(DOF)
        inp.control_interface = ruckig.ControlInterface.Position
        inp.synchronization = ruckig.Synchronization.Time
        inp.minimum_duration = self.dt
        self.smooth = smooth
        least = _LeastJerk() if smooth else None
        self.segment_jerk = np.zeros((self.steps, n, DOF))
        self._segments: list[list[ruckig.Trajectory]] = []
        end_error = 0.0
        kept = self._reusable(reuse, reuse_segments, smooth)
        if kept:
            self.segment_jerk[:kept] = reuse.segment_jerk[:kept]
            end_error = reuse.max_knot_error
        for a in range(n):
            lim = self.limits[a]
            set_limits(inp, lim)
            ql, vl, al = self.q[:, a].tolist(), self.qd[:, a].tolist(), self.knot_acc[:, a].tolist()
            row = list(reuse._segments[a][:kept]) if kept else []
            for k in range(kept, self.steps):
                state = (ql[k], vl[k], al[k], ql[k + 1], vl[k + 1], al[k + 1])
                jerk = least.jerks(*state, lim, self.dt) if least else lim.jerk.tolist()
                inp.max_jerk = jerk
                inp.current_position, inp.current_velocity, inp.current_acceleration = state[:3]
                inp.target_position, inp.target_velocity, inp.target_acceleration = state[3:]
                traj = ruckig.Trajectory(DOF)
                try:
                    result = otg.calculate(inp, traj)
                except ruckig.RuckigError as exc:
                    raise PlanRejected(check_plan(plan, self.limits, tolerance=tolerance),
                                       f"{self.arm_names[a]} segment {k}: {exc}") from exc
                if result not in _OK or traj.duration > self.dt + tolerance:
                    raise PlanRejected(
                        check_plan(plan, self.limits, tolerance=tolerance),
                        f"{self.arm_names[a]} segment {k}: Ruckig needs "
                        f"{traj.duration:.6f} s > dt {self.dt:.6f} s (check or retime the plan)")
                self.segment_jerk[k, a] = jerk
                p, v, acc = traj.at_time(self.dt)
                end_error = max(end_error, max(abs(x - y) for x, y in zip(p, state[3])),
                                max(abs(x - y) for x, y in zip(v, state[4])))
                row.append(traj)
            self._segments.append(row)
        self.max_knot_error = end_error  # Ruckig's end state vs the next knot (rad, rad/s)
        self.reused_segments = kept
        self.build_time_s = time.perf_counter() - start

    def _reusable(self, reuse: PlanInterpolator | None, segments: int, smooth: bool) -> int:
        """How many leading segments ``reuse`` shares with this plan (``__init__``): all
        ``segments`` or, when its knots or settings differ, none."""
        if reuse is None or segments <= 0:
            return 0
        segments = min(segments, self.steps, reuse.steps)
        k = segments + 1  # the knots those segments join
        same = (reuse.arm_names == self.arm_names and math.isclose(reuse.dt, self.dt, abs_tol=1e-12)
                and len(reuse.limits) == len(self.limits) and reuse.smooth == smooth
                and all(np.array_equal(getattr(x, f), getattr(y, f)) for x, y in zip(reuse.limits, self.limits)
                        for f in ("position_lower", "position_upper", "velocity", "acceleration", "jerk"))
                and np.array_equal(reuse.q[:k], self.q[:k]) and np.array_equal(reuse.qd[:k], self.qd[:k])
                and np.array_equal(reuse.knot_acc[:k], self.knot_acc[:k]))
        return segments if same else 0

    # --- sampling ---------------------------------------------------------------------------
    @property
    def num_samples(self) -> int:
        """Samples on the control-rate grid, both ends included (the end is added when
        ``duration`` is not a multiple of the period)."""
        periods = self.duration * self.rate_hz
        whole = int(math.floor(periods + 1e-9))
        return whole + 1 + (1 if periods - whole > 1e-9 else 0)

    def time_at(self, i: int) -> float:
        """Time of grid sample i (the last one is exactly ``duration``)."""
        return min(i * self.period, self.duration)

    def times(self) -> np.ndarray:
        return np.array([self.time_at(i) for i in range(self.num_samples)])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd), each (N, 6), of every arm at time t (s from the plan's start)."""
        t = min(max(float(t), 0.0), self.duration)
        k = int(round(t / self.dt))
        if abs(t - k * self.dt) <= KNOT_SNAP_S:
            return self.q[k].copy(), self.qd[k].copy(), self.knot_acc[k].copy()
        k = min(int(t // self.dt), self.steps - 1)
        tau = t - k * self.dt
        n = len(self.arm_names)
        q, qd, qdd = np.empty((n, DOF)), np.empty((n, DOF)), np.empty((n, DOF))
        for a in range(n):
            q[a], qd[a], qdd[a] = self._segments[a][k].at_time(tau)
        return q, qd, qdd

    def sample_index(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.sample(self.time_at(i))

    def sample_all(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The whole stream on the control-rate grid: times (M,), q, qd, qdd (M, N, 6)."""
        times = self.times()
        n = len(self.arm_names)
        q, qd, qdd = (np.empty((len(times), n, DOF)) for _ in range(3))
        for i, t in enumerate(times):
            q[i], qd[i], qdd[i] = self.sample(t)
        return times, q, qd, qdd

    def planned(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The plan's own constant-acceleration motion at t (for comparison)."""
        t = min(max(float(t), 0.0), self.duration)
        k = min(int(t // self.dt), self.steps - 1)
        tau = t - k * self.dt
        a = self.qdd_plan[k]
        return self.q[k] + self.qd[k] * tau + 0.5 * a * tau ** 2, self.qd[k] + a * tau, a.copy()


class SyncTrajectory:
    """One Ruckig trajectory per arm, all ending together at ``duration`` (stop / final
    approach). ``sample(t)`` -> (q, qd, qdd), each (N, 6); t is clamped to [0, duration], so
    after the end every arm holds its final state (at rest)."""

    def __init__(self, kind: str, arm_names: Sequence[str], trajectories: list[ruckig.Trajectory],
                 own_durations: list[float], violations: list[Violation]):
        self.kind = kind
        self.arm_names = tuple(arm_names)
        self.trajectories = trajectories
        self.own_durations = own_durations  # each arm's fastest duration on its own
        self.duration = max((tr.duration for tr in trajectories), default=0.0)
        self.violations = violations  # position-limit excursions (the free Ruckig ignores them)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = min(max(float(t), 0.0), self.duration)
        n = len(self.trajectories)
        q, qd, qdd = np.empty((n, DOF)), np.empty((n, DOF)), np.empty((n, DOF))
        for a, tr in enumerate(self.trajectories):
            q[a], qd[a], qdd[a] = tr.at_time(min(t, tr.duration))
        return q, qd, qdd

    def final_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.sample(self.duration)


def _states(q, qd, qdd, n_expected: int | None = None):
    arrays = [np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, qd, qdd)]
    shape = arrays[0].shape
    if shape[-1] != DOF or any(x.shape != shape for x in arrays) or (
            n_expected is not None and shape[0] != n_expected):
        raise ValueError(f"states must be (N, {DOF}) arrays of equal shape, got "
                         f"{[x.shape for x in arrays]}")
    if not all(np.all(np.isfinite(x)) for x in arrays):
        raise ValueError("states contain NaN or infinite values")
    return arrays


def _synchronize(kind: str, arm_names: Sequence[str], limits: list[ArmLimits], inputs: list[dict],
                 interface) -> SyncTrajectory:
    otg = ruckig.Ruckig(DOF)
    inp = ruckig.InputParameter(DOF)
    inp.control_interface = interface
    inp.synchronization = ruckig.Synchronization.Time

    def solve(a: int, minimum: float | None) -> ruckig.Trajectory:
        set_limits(inp, limits[a])
        for key, value in inputs[a].items():
            setattr(inp, key, value)
        inp.minimum_duration = minimum
        traj = ruckig.Trajectory(DOF)
        try:
            result = otg.calculate(inp, traj)
        except ruckig.RuckigError as exc:
            raise ValueError(f"{kind} of {arm_names[a]}: {str(exc).strip()}") from exc
        if result not in _OK:
            raise ValueError(f"{kind} of {arm_names[a]}: Ruckig failed ({result})")
        return traj

    trajs = [solve(a, None) for a in range(len(arm_names))]
    own = [tr.duration for tr in trajs]
    target = max(own, default=0.0)
    for _ in range(5):  # stretch every arm to the slowest; a blocked duration may push it on
        for a, tr in enumerate(trajs):
            if abs(tr.duration - target) > 1e-9:
                trajs[a] = solve(a, target)
        longest = max((tr.duration for tr in trajs), default=0.0)
        if longest <= target + 1e-9:
            break
        target = longest
    violations = []
    for a, tr in enumerate(trajs):
        lim = limits[a]
        for j, ext in enumerate(tr.position_extrema):
            if ext.max > lim.position_upper[j] + POSITION_TOLERANCE:
                violations.append(Violation(arm_names[a], UR_JOINT_NAMES[j], ext.t_max,
                                            "position", ext.max, float(lim.position_upper[j]),
                                            kind, "passes the upper position limit"))
            if ext.min < lim.position_lower[j] - POSITION_TOLERANCE:
                violations.append(Violation(arm_names[a], UR_JOINT_NAMES[j], ext.t_min,
                                            "position", ext.min, float(lim.position_lower[j]),
                                            kind, "passes the lower position limit"))
    return SyncTrajectory(kind, arm_names, trajs, own, violations)


def _names(arm_names, n: int) -> tuple[str, ...]:
    names = tuple(arm_names) if arm_names is not None else tuple(f"arm{i}" for i in range(n))
    if len(names) != n:
        raise ValueError(f"{len(names)} arm names for {n} arms")
    return names


def stop_trajectory(q, qd, qdd, limits: LimitsArg = None,
                    arm_names: Sequence[str] | None = None) -> SyncTrajectory:
    """A synchronized jerk-limited stop of every arm from its current state (q, qd, qdd), each
    (N, 6), to rest: Ruckig's velocity interface to velocity 0 and acceleration 0, all joints of
    an arm stopping together (Synchronization.Time), all arms stretched to the slowest arm's stop
    duration (like ros2_control's JTC decelerating on cancel). Current states beyond the
    acceleration limit are braked by Ruckig first."""
    q, qd, qdd = _states(q, qd, qdd)
    names = _names(arm_names, q.shape[0])
    per_arm = arm_limits_list(limits, names)
    zero = [0.0] * DOF
    inputs = [dict(current_position=q[a].tolist(), current_velocity=qd[a].tolist(),
                   current_acceleration=qdd[a].tolist(), target_velocity=zero,
                   target_acceleration=zero) for a in range(len(names))]
    return _synchronize("stop", names, per_arm, inputs, ruckig.ControlInterface.Velocity)


def final_approach(q, qd, qdd, goal_q, limits: LimitsArg = None,
                   arm_names: Sequence[str] | None = None) -> SyncTrajectory:
    """Ruckig position control of every arm from its current state (q, qd, qdd), each (N, 6),
    onto ``goal_q`` (N, 6) at rest (velocity 0, acceleration 0), all arms synchronized to the
    slowest arm's duration; it ends exactly at the goal."""
    q, qd, qdd = _states(q, qd, qdd)
    goal = np.atleast_2d(np.asarray(goal_q, dtype=float))
    if goal.shape != q.shape or not np.all(np.isfinite(goal)):
        raise ValueError(f"goal must be a finite {q.shape} array, got {goal.shape}")
    names = _names(arm_names, q.shape[0])
    per_arm = arm_limits_list(limits, names)
    for a, lim in enumerate(per_arm):
        bad = (goal[a] < lim.position_lower) | (goal[a] > lim.position_upper)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise ValueError(f"goal of {names[a]} {UR_JOINT_NAMES[j]} {goal[a, j]:.4f} rad is "
                             f"outside the position limits")
    # Ruckig's time synchronization fails on a joint that is at its goal up to rounding with a
    # velocity of rounding size (a plan's end: 1e-17 rad, 3e-16 rad/s): such values are zero.
    q = np.where(np.abs(q - goal) < NEGLIGIBLE, goal, q)
    qd, qdd = (np.where(np.abs(x) < NEGLIGIBLE, 0.0, x) for x in (qd, qdd))
    zero = [0.0] * DOF
    inputs = [dict(current_position=q[a].tolist(), current_velocity=qd[a].tolist(),
                   current_acceleration=qdd[a].tolist(), target_position=goal[a].tolist(),
                   target_velocity=zero, target_acceleration=zero) for a in range(len(names))]
    return _synchronize("final approach", names, per_arm, inputs, ruckig.ControlInterface.Position)
