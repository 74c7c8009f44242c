"""Control-rate interpolation with Ruckig, synchronized stop and final approach (real Ruckig)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ilqarm_exec.execution.check import PlanRejected, check_plan, default_limits, retime, scale_plan
from ilqarm_exec.execution.interpolate import PlanInterpolator, final_approach, stop_trajectory
from planner.plan import Plan

ROOT = Path(__file__).resolve().parents[1]
DT = 0.1
T = 50
Q0 = np.array([[0.0, -1.6, 1.0, -1.5, -1.5, 0.0],
               [0.5, -1.4, 1.2, -1.6, -1.4, 0.2]])
AMPLITUDE = np.array([[0.6, -0.4, 0.3, 0.5, -0.5, 0.8],
                      [-0.5, 0.3, -0.25, -0.4, 0.6, -0.7]])
LIMITS = default_limits()


def plan_from_qdd(qdd: np.ndarray, q0: np.ndarray = Q0, dt: float = DT) -> Plan:
    qdd = np.asarray(qdd, dtype=float)
    q = np.zeros((qdd.shape[0] + 1,) + qdd.shape[1:])
    qd = np.zeros_like(q)
    q[0] = q0
    for k in range(qdd.shape[0]):
        q[k + 1] = q[k] + qd[k] * dt + 0.5 * qdd[k] * dt * dt
        qd[k + 1] = qd[k] + qdd[k] * dt
    return Plan(problem="test", dt=dt, arm_names=("a0", "a1"), q=q, qd=qd, qdd=qdd,
                success=True, iterations=0, planning_time_s=0.0)


def smooth_plan(scale: float = 1.0) -> Plan:
    k = np.arange(T)
    qdd = scale * AMPLITUDE[None] * np.sin(2 * np.pi * (k + 0.5) / T)[:, None, None]
    return plan_from_qdd(qdd)


def assert_within_limits(q, qd, qdd, rate_hz, jerk_slack=1.05):
    """(M, N, 6) samples on a grid of 1/rate_hz: velocity, acceleration within the limits,
    finite-difference jerk roughly within (one sample may straddle a jerk switch)."""
    assert np.all(q >= LIMITS.position_lower - 1e-9) and np.all(q <= LIMITS.position_upper + 1e-9)
    assert np.all(np.abs(qd) <= LIMITS.velocity * (1 + 1e-9) + 1e-12)
    assert np.all(np.abs(qdd) <= LIMITS.acceleration * (1 + 1e-9) + 1e-12)
    jerk = np.diff(qdd, axis=0) * rate_hz
    assert np.all(np.abs(jerk) <= LIMITS.jerk * jerk_slack)
    # the samples are one consistent motion: positions integrate the velocities
    fd = np.diff(q, axis=0) * rate_hz
    np.testing.assert_allclose(fd, 0.5 * (qd[1:] + qd[:-1]), atol=1e-4)


@pytest.fixture(scope="module")
def smooth():
    return PlanInterpolator(smooth_plan(), LIMITS, rate_hz=500.0)


def test_reproduces_knots_exactly(smooth):
    plan = smooth.plan
    assert smooth.duration == pytest.approx(T * DT)
    for k in range(T + 1):
        q, qd, _ = smooth.sample(k * DT)
        np.testing.assert_array_equal(q, plan.q[k])
        np.testing.assert_array_equal(qd, plan.qd[k])
    # on the 500 Hz grid every 50th sample is a knot (i / 500 vs k dt differ by round-off)
    for k in range(T + 1):
        q, qd, qdd = smooth.sample_index(50 * k)
        np.testing.assert_array_equal(q, plan.q[k])
        np.testing.assert_array_equal(qd, plan.qd[k])
        np.testing.assert_array_equal(qdd, smooth.knot_acc[k])
    # Ruckig's own segment ends agree with the next knot, so the stream is continuous there
    assert smooth.max_knot_error < 1e-7
    eps = 1e-7
    for k in (1, 17, 49):
        before = np.concatenate(smooth.sample(k * DT - eps))
        after = np.concatenate(smooth.sample(k * DT + eps))
        np.testing.assert_allclose(before, after, atol=1e-4)
    # rest at both ends, clamped outside
    for t in (-1.0, 0.0):
        q, qd, qdd = smooth.sample(t)
        np.testing.assert_array_equal(q, plan.q[0])
        assert not qd.any() and not qdd.any()
    q, qd, qdd = smooth.sample(99.0)
    np.testing.assert_array_equal(q, plan.q[-1])


def test_within_limits_and_close_to_plan_at_500hz(smooth):
    times, q, qd, qdd = smooth.sample_all()
    assert len(times) == smooth.num_samples == 2501
    assert times[0] == 0.0 and times[-1] == smooth.duration
    np.testing.assert_allclose(np.diff(times), 1 / 500.0, atol=1e-12)
    assert q.shape == qd.shape == qdd.shape == (2501, 2, 6)
    assert_within_limits(q, qd, qdd, 500.0)
    planned = [np.array(x) for x in zip(*(smooth.planned(t) for t in times))]
    assert np.abs(q - planned[0]).max() < 2e-4  # rad
    assert np.abs(qd - planned[1]).max() < 5e-3  # rad/s
    assert np.abs(qdd - planned[2]).mean() < 0.02  # rad/s^2


def test_least_jerk_segments_follow_the_plan_closer():
    plan = scale_plan(smooth_plan(), 1 / 1.6)  # 1.6x faster: 2 rad/s, 2 rad/s^2 peaks
    assert check_plan(plan, LIMITS).ok
    smooth = PlanInterpolator(plan, LIMITS, smooth=True)
    full = PlanInterpolator(plan, LIMITS, smooth=False)
    assert np.all(smooth.segment_jerk <= LIMITS.jerk)
    assert np.all(full.segment_jerk == LIMITS.jerk)
    errors = {}
    for name, ip in (("smooth", smooth), ("full", full)):
        times, q, qd, qdd = ip.sample_all()
        assert_within_limits(q, qd, qdd, 500.0)
        planned_qdd = np.array([ip.planned(t)[2] for t in times])
        errors[name] = np.abs(qdd - planned_qdd).mean()
    assert errors["smooth"] < 0.5 * errors["full"]


def test_125hz_and_off_grid_duration():
    plan = smooth_plan()
    slow = PlanInterpolator(plan, LIMITS, rate_hz=125.0)
    assert slow.num_samples == 626 and slow.times()[-1] == pytest.approx(5.0)
    times, q, qd, qdd = slow.sample_all()
    assert_within_limits(q, qd, qdd, 125.0)
    # a retimed plan's duration is no multiple of the period: the end is still sampled
    stretched = scale_plan(plan, 1.0137)
    ip = PlanInterpolator(stretched, LIMITS, rate_hz=500.0)
    times = ip.times()
    assert times[-1] == ip.duration and np.all(np.diff(times) > 0)
    q, qd, _ = ip.sample(times[-1])
    np.testing.assert_array_equal(q, stretched.q[-1])
    with pytest.raises(ValueError):
        PlanInterpolator(plan, LIMITS, rate_hz=0.0)


def test_rejects_unchecked_plan_and_accepts_retimed():
    fast = scale_plan(smooth_plan(), 1 / 2.5)
    with pytest.raises(PlanRejected) as err:
        PlanInterpolator(fast, LIMITS)
    assert not err.value.report.ok
    ip = PlanInterpolator(retime(fast, LIMITS), LIMITS)
    _, q, qd, qdd = ip.sample_all()
    assert_within_limits(q, qd, qdd, 500.0)


def test_stop_brings_all_arms_to_rest_together(smooth):
    q, qd, qdd = smooth.sample(1.83)  # mid-motion, both arms moving at different speeds
    stop = stop_trajectory(q, qd, qdd, LIMITS, arm_names=("a0", "a1"))
    assert stop.duration == pytest.approx(max(stop.own_durations))
    assert stop.own_durations[0] != pytest.approx(stop.own_durations[1], rel=1e-3)
    assert all(tr.duration == pytest.approx(stop.duration, abs=1e-9)
               for tr in stop.trajectories)
    # starts from the current state, without a step
    q0, qd0, qdd0 = stop.sample(0.0)
    np.testing.assert_allclose(q0, q, atol=1e-12)
    np.testing.assert_allclose(qd0, qd, atol=1e-12)
    np.testing.assert_allclose(qdd0, qdd, atol=1e-9)
    _, qd_end, qdd_end = stop.final_state()
    assert np.abs(qd_end).max() < 1e-9 and np.abs(qdd_end).max() < 1e-9
    grid = np.append(np.arange(0.0, stop.duration, 0.002), stop.duration)
    samples = [np.array(x) for x in zip(*(stop.sample(t) for t in grid))]
    assert_within_limits(samples[0], samples[1], samples[2], 500.0, jerk_slack=1.2)
    # no arm is at rest before the end: the quicker one was slowed to the common duration
    _, qd_late, _ = stop.sample(0.8 * stop.duration)
    assert np.all(np.abs(qd_late).max(axis=1) > 1e-4)
    assert stop.violations == []
    # holds at rest after the end
    np.testing.assert_allclose(stop.sample(stop.duration + 1.0)[0], stop.final_state()[0])


def test_stop_from_rest_and_above_acceleration_limit(smooth):
    q = smooth.plan.q[0]
    stop = stop_trajectory(q, np.zeros_like(q), np.zeros_like(q), LIMITS)
    assert stop.duration == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(stop.final_state()[0], q)
    qdd = np.zeros_like(q)
    qdd[0, 1] = 6.0  # measured beyond the limit: Ruckig brakes first, the stop still ends at rest
    stop = stop_trajectory(q, np.full_like(q, 0.5), qdd, LIMITS)
    assert np.abs(stop.final_state()[1]).max() < 1e-9


def test_final_approach_ends_exactly_at_goal_at_rest(smooth):
    q, qd, qdd = smooth.sample(4.73)
    goal = smooth.plan.q[-1] + np.array([[0.01, -0.02, 0.0, 0.005, 0.0, 0.0],
                                         [0.0, 0.0, 0.03, 0.0, -0.01, 0.0]])
    approach = final_approach(q, qd, qdd, goal, LIMITS, arm_names=("a0", "a1"))
    assert approach.duration == pytest.approx(max(approach.own_durations))
    assert all(tr.duration == pytest.approx(approach.duration, abs=1e-9)
               for tr in approach.trajectories)
    q_end, qd_end, qdd_end = approach.final_state()
    np.testing.assert_allclose(q_end, goal, atol=1e-9)
    assert np.abs(qd_end).max() < 1e-9 and np.abs(qdd_end).max() < 1e-9
    grid = np.append(np.arange(0.0, approach.duration, 0.002), approach.duration)
    samples = [np.array(x) for x in zip(*(approach.sample(t) for t in grid))]
    assert_within_limits(samples[0], samples[1], samples[2], 500.0, jerk_slack=1.2)
    np.testing.assert_allclose(samples[0][0], q, atol=1e-12)
    bad_goal = goal.copy()
    bad_goal[0, 2] = 3.5
    with pytest.raises(ValueError, match="elbow_joint"):
        final_approach(q, qd, qdd, bad_goal, LIMITS)
    with pytest.raises(ValueError):
        final_approach(q, qd, qdd, goal[:1], LIMITS)


def test_planner_plan_interpolates():
    from planner.problem import load_problem
    from planner.solver import plan as solve

    result = solve(load_problem(ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"))
    assert check_plan(result, LIMITS).ok
    ip = PlanInterpolator(result, LIMITS, rate_hz=500.0)
    times, q, qd, qdd = ip.sample_all()
    assert_within_limits(q, qd, qdd, 500.0)
    np.testing.assert_array_equal(q[::50], result.q)
    assert math.isclose(times[-1], result.duration)


def test_final_approach_from_a_plan_end_with_rounding_residue():
    """A re-solved plan ended at its goal up to rounding (1e-17 rad off, 3e-16 rad/s): Ruckig's
    time synchronization failed on it (in a crossing-obstacle run: the splice was dropped and
    the online checks stopped); such residue is zero, the approach ends at once, at the goal."""
    q = np.array([[2.342, -1.9, 1.9, -1.571, -1.571, 9.540979117872439e-18]] * 2)
    qd = np.array([[-5.551115123125783e-17, 3.33066907387547e-16, 0.0, 1.387778780781446e-16,
                    -1.040834085586084e-17, -1.387778780781446e-17]] * 2)
    goal = q.copy()
    goal[:, 5] = 0.0
    approach = final_approach(q, qd, np.zeros((2, 6)), goal, default_limits())
    assert approach.duration == pytest.approx(0.0, abs=1e-9)
    end = approach.final_state()
    assert np.array_equal(end[0], goal) and np.all(end[1] == 0)
