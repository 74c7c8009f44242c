"""Streams a checked plan to the cell's adapters over Zenoh on one clock, and stops safely.

Before the first command, the whole stream is computed (``CommandTable``: the plan's Ruckig
interpolation of every arm on the control grid, then the final approach). One loop at the
control rate (500 Hz by default) then publishes all arms' rows for the same instant together
(patched wire templates, the stamp taken just before the puts) and drains the state reports
that arrived since the last tick (a Zenoh ring channel: no callback thread). Each tick it checks
the monitors: path tolerance (commanded vs measured, per joint), a fault reported by any
adapter, an adapter's liveliness token disappearing or its state stream going silent, and
cancellation (SIGINT or ``cancel()``). On any of them every arm gets a synchronized
jerk-limited stop from its last commanded state (decelerate-on-cancel, like ros2_control's
JTC) and the result says why. After the plan, a final approach brings every arm exactly onto
its goal at rest, then the executor waits (goal time tolerance) for the measured state to settle
within the goal tolerance.
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hw_adapters import zenoh_session
from hw_adapters.loop_stalls import LoopStalls
from hw_adapters.protocol import (
    AdapterStatus,
    ControlCode,
)
from planner.plan import Plan
from planner.robot import ArmLimits

from .check import CheckReport, PlanRejected, arm_limits_list, check_start
from .check import retime as retime_plan
from .clock import ClockLimits, ClockWatch, ScaledClock
from .commands import CommandTable, PlanClockStream
from .interpolate import PlanInterpolator, stop_trajectory
from .link import CellLink, Event, ExecutionObserver
from .safety import safety_problem
from .splicing import PreparedSplice

STALL_EVENT_S = 0.02  # s: a tick this late is an event (the adapters' watchdog fires at 50 ms)


@dataclass(frozen=True)
class ExecutorConfig:
    rate_hz: float = 500.0  # UR e-Series control rate; 125 for CB-series
    path_tolerance: float = 0.2  # rad, |commanded - measured| on any joint while moving
    goal_tolerance: float = 0.01  # rad, every joint at the end
    goal_speed_tolerance: float = 0.01  # rad/s, "at rest" at the end
    goal_time_tolerance: float = 2.0  # s after the final approach to settle within tolerance
    start_tolerance: float = 0.01  # rad, plan start vs measured state
    state_timeout: float = 0.1  # s without a state report from an arm (this loop running): abort
    ready_timeout: float = 10.0  # s to wait for every adapter's liveliness and first state
    start_delay: float = 0.02  # s between the last check and the first command
    retime: bool = False  # slow a plan that fails the Ruckig check down until it passes
    realtime_priority: int = 20  # SCHED_FIFO priority of the control loop when permitted; 0: off
    # The end of every period is spun instead of slept: a woken thread can start late on a
    # kernel without preemption (a shared VM), a running one is not delayed. Longer costs CPU
    # (1 ms of 2 is half a core) and saves late ticks; see BENCHMARKS.md.
    spin_s: float = 3e-4
    # how fast the shared plan clock may change its rate when an arm slows down (``clock``)
    clock: ClockLimits = field(default_factory=ClockLimits)
    # False: the plan runs on the wall clock whatever the arms report (only to measure what
    # the shared clock prevents: a slowed arm lagging its plan)
    follow_speed_scaling: bool = True


@dataclass
class ExecutionResult:
    outcome: str  # "succeeded" | "aborted" | "rejected"
    reason: str
    arm_names: tuple[str, ...]
    duration_s: float = 0.0  # first command to the end of streaming
    ticks: int = 0
    deadline_misses: int = 0  # ticks published more than one period late
    lateness_p50_ms: float = 0.0
    lateness_p99_ms: float = 0.0
    latency_p50_ms: float = float("nan")  # executor publish -> adapter receive, all arms
    latency_p99_ms: float = float("nan")
    max_tracking_error: list[float] = field(default_factory=list)  # rad, per arm, while moving
    final_error: list[float] = field(default_factory=list)  # rad, per arm, measured vs goal
    check: dict[str, Any] = field(default_factory=dict)
    retime_factor: float = 1.0
    events: list[Event] = field(default_factory=list)
    stop_started_ns: int = 0  # when the synchronized stop began (0: none)
    plan_time_s: float = 0.0  # how far the plan clock got (the plan's duration + the approach when done)
    min_clock_rate: float = 1.0  # slowest rate of the plan clock (the arms' speed scaling)
    scaled_time_s: float = 0.0  # time the plan clock ran below full speed
    paused_time_s: float = 0.0  # time it stood still (some arm at speed scaling 0)
    min_speed_scaling: list[float] = field(default_factory=list)  # per arm, as reported
    splices: int = 0  # re-solved plans swapped in while moving
    splices_refused: int = 0  # offered too late (or after the plan) and dropped

    @property
    def succeeded(self) -> bool:
        return self.outcome == "succeeded"

    def to_dict(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in (
            "outcome", "reason", "duration_s", "ticks", "deadline_misses", "lateness_p50_ms",
            "lateness_p99_ms", "latency_p50_ms", "latency_p99_ms", "max_tracking_error",
            "final_error", "check", "retime_factor", "stop_started_ns", "plan_time_s",
            "min_clock_rate", "scaled_time_s", "paused_time_s", "min_speed_scaling", "splices",
            "splices_refused")}
        out["arm_names"] = list(self.arm_names)
        out["events"] = [e.to_dict() for e in self.events]
        return out

    def summary(self) -> str:
        lines = [f"{self.outcome}: {self.reason}"]
        if self.ticks:
            track = ", ".join(f"{a} {e:.4f}" for a, e in zip(self.arm_names, self.max_tracking_error))
            final = ", ".join(f"{a} {e:.4f}" for a, e in zip(self.arm_names, self.final_error))
            lines += [
                f"  duration {self.duration_s:.2f} s, {self.ticks} ticks, {self.deadline_misses} "
                f"deadline misses ({100.0 * self.deadline_misses / max(self.ticks, 1):.3f} %), "
                f"lateness p50 {self.lateness_p50_ms:.3f} ms p99 {self.lateness_p99_ms:.3f} ms",
                f"  command latency p50 {self.latency_p50_ms:.3f} ms p99 {self.latency_p99_ms:.3f} ms",
                f"  max tracking error (rad): {track}",
                f"  final error (rad): {final}"]
            if self.scaled_time_s > 0:
                slowest = ", ".join(f"{a} {s:.2f}" for a, s in zip(self.arm_names, self.min_speed_scaling))
                lines.append(f"  plan clock scaled for {self.scaled_time_s:.2f} s (paused "
                             f"{self.paused_time_s:.2f} s, slowest rate {self.min_clock_rate:.2f}); "
                             f"lowest speed scaling: {slowest}")
            if self.splices or self.splices_refused:
                lines.append(f"  re-solved plans spliced in: {self.splices} ({self.splices_refused} "
                             f"offered too late)")
        return "\n".join(lines)


def _realtime_priority(priority: int):
    """Run the calling thread SCHED_FIFO at ``priority`` if allowed (root or CAP_SYS_NICE, as on
    a robot controller PC); returns what to restore, or None when not possible / not asked."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return None
    try:
        previous = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return previous
    except (PermissionError, OSError):
        return None


def _restore_priority(previous) -> None:
    try:
        os.sched_setscheduler(0, previous[0], previous[1])
    except (PermissionError, OSError):
        pass


def _sleep_until(target: float, spin: float) -> None:
    # sleep most of the way, then spin: time.sleep overshoots by ~0.1 ms on Linux
    remaining = target - time.perf_counter()
    if remaining > spin + 1e-4:
        time.sleep(remaining - spin)
    while time.perf_counter() < target:
        pass


class Executor:
    """Executes plans on the arms behind one ``CellLink``."""

    def __init__(self, link: CellLink, limits: ArmLimits | Sequence[ArmLimits],
                 config: ExecutorConfig | None = None, observer: ExecutionObserver | None = None):
        self.link = link
        self.limits = limits
        self.config = config or ExecutorConfig()
        self.observer = observer
        self._cancel = threading.Event()
        self._cancel_reason = ""
        self._offer: PreparedSplice | None = None  # handed to the loop (one slot, latest wins)
        self._progress = (False, "", 0.0)  # (streaming, phase, plan time s), written by the loop
        self._streamed: tuple | None = None  # (plan, interpolator, table) streaming now, one tuple
        self._result: ExecutionResult | None = None  # of the execution streaming now
        self._hold_reason = ""  # non-empty: the plan clock is held at a standstill
        self._standstill: tuple[float, np.ndarray] | None = None  # held at rate 0: (plan time, q)

    def hold(self, reason: str) -> None:
        """Hold every arm on the plan (from any thread): the plan clock ramps to 0, as for a
        speed scaling of 0, and stays there until ``release``; the arms stop on their path and
        resume along it. Cleared when an execution starts."""
        self._hold_reason = reason or "held"

    def release(self) -> None:
        self._hold_reason = ""

    def standstill(self) -> tuple[float, np.ndarray] | None:
        """(plan time s, commanded positions (N, 6)) while a hold has brought the plan clock to
        rate 0 in the plan phase (every arm at rest there), else None; from any thread."""
        return self._standstill

    def record_event(self, kind: str, detail: str = "", arm: str = "") -> None:
        """An event from another thread (a world update, a re-solve): into the running
        execution's result and to the observer, as the loop's own events."""
        event = Event(time.monotonic_ns(), kind, detail, arm)
        result = self._result
        if result is not None:
            result.events.append(event)
        if self.observer is not None:
            self.observer.on_event(event)

    def progress(self) -> tuple[bool, str, float, Plan | None]:
        """(streaming, phase, plan time in s, the plan being streamed), from any thread."""
        streaming, phase, plan_time = self._progress
        streamed = self._streamed
        return streaming, phase, plan_time, streamed[0] if streamed is not None else None

    def record_spliced_plan(self, plan: Plan) -> None:
        """A plan the loop has spliced in, to the observer (from the thread that offered it)."""
        on_spliced = getattr(self.observer, "on_spliced_plan", None)
        if on_spliced is not None:
            on_spliced(plan)

    def streamed(self) -> tuple[Plan, PlanInterpolator, CommandTable] | None:
        """(plan, its interpolator, its command table) being streamed, from any thread: what
        a splice's stream shares up to its knot (``splicing.prepare_splice``)."""
        return self._streamed

    def offer_splice(self, splice: PreparedSplice) -> None:
        """Hand a prepared splice to the running loop (from any thread). The loop swaps it in
        at its next tick if the plan clock is still before ``splice.swap_before_s`` and the
        stream is in the plan, else drops it; either way ``splice.taken`` is set with the
        verdict. A newer offer replaces one not yet taken."""
        previous, self._offer = self._offer, splice
        if previous is not None and previous is not splice:
            previous.settle("replaced by a newer splice")

    def cancel(self, reason: str = "cancelled") -> None:
        """Request a synchronized stop of the running motion (thread- and signal-safe)."""
        self._cancel_reason = reason
        self._cancel.set()

    def _event(self, result: ExecutionResult, kind: str, detail: str = "", arm: str = "") -> Event:
        event = Event(time.monotonic_ns(), kind, detail, arm)
        result.events.append(event)
        if self.observer is not None:
            self.observer.on_event(event)
        return event

    def _report_check(self, report: CheckReport) -> None:
        # optional observer hook (a recorder): every check report this executor acts on
        on_check = getattr(self.observer, "on_check", None)
        if on_check is not None:
            on_check(report)

    def _reject(self, result: ExecutionResult, reason: str, report: CheckReport | None = None):
        result.outcome, result.reason = "rejected", reason
        if report is not None:
            result.check = report.to_dict()
            self._report_check(report)
        self._event(result, "reject", reason)
        return result

    def execute(self, plan: Plan, goal: np.ndarray | None = None) -> ExecutionResult:
        """Check ``plan`` against the limits and the measured state, then stream it."""
        cfg, link = self.config, self.link
        names = tuple(plan.arm_names)
        result = ExecutionResult("rejected", "", names)
        if names != link.arm_names:
            return self._reject(result, f"plan arms {list(names)} are not the cell's {list(link.arm_names)}")
        self._cancel.clear()
        missing = link.wait_ready(cfg.ready_timeout)
        if missing:
            return self._reject(result, missing)
        states = link.states()
        for arm in names:
            report = states[arm][0]
            if report.status in (AdapterStatus.FAULT, AdapterStatus.STOPPED):
                link.control(ControlCode.RESET, [arm])
        if any(states[a][0].status in (AdapterStatus.FAULT, AdapterStatus.STOPPED) for a in names):
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                states = link.states()
                if all(states[a][0].status in (AdapterStatus.IDLE, AdapterStatus.OK) for a in names):
                    break
                time.sleep(0.01)
            else:
                bad = [f"{a} {states[a][0].status.name} {states[a][0].message}" for a in names
                       if states[a][0].status not in (AdapterStatus.IDLE, AdapterStatus.OK)]
                return self._reject(result, f"adapters not ready: {'; '.join(bad)}")
        try:
            interp = PlanInterpolator(plan, self.limits, cfg.rate_hz)
        except PlanRejected as exc:
            if not cfg.retime:
                return self._reject(result, f"plan violates the limits: {exc.report.summary()}", exc.report)
            try:
                plan = retime_plan(plan, self.limits)
            except PlanRejected as exc2:
                return self._reject(result, f"plan cannot be retimed: {exc2.report.summary()}", exc2.report)
            result.retime_factor = float(plan.validation.get("retime", {}).get("factor", 1.0))
            interp = PlanInterpolator(plan, self.limits, cfg.rate_hz)
        q_meas, _ = link.measured()
        start = check_start(plan, q_meas, cfg.start_tolerance)
        if start.ok:
            self._report_check(start)
        else:
            return self._reject(result, f"plan does not start at the measured state: {start.summary()}",
                                start)
        goal_q = np.asarray(goal if goal is not None else plan.q[-1], dtype=float)
        return self._stream(plan, interp, goal_q, result)

    def _stream(self, plan: Plan, interp: PlanInterpolator, goal_q: np.ndarray,
                result: ExecutionResult) -> ExecutionResult:
        # every command of the stream, computed before the first one goes out
        table = CommandTable(interp, goal_q, self.limits, self.link.arm_names)
        # Real-time hygiene for the control loop: SCHED_FIFO where permitted (and Zenoh's
        # transmit / receive threads, so a put is on the wire without waiting for a CPU),
        # other threads handing the GIL back within 0.5 ms (CPython's default switch interval
        # is 5 ms), and no garbage-collection pause inside a period.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(5e-4)
        policy = _realtime_priority(self.config.realtime_priority)
        io_threads: zenoh_session.ThreadPolicies = {}
        if policy is not None:  # one below the loop: they preempt everything but the loop
            io_threads = zenoh_session.realtime_io_threads(max(self.config.realtime_priority - 1, 1))
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.disable()
        self.link.claim(threading.get_ident())  # before t0: no drain of another thread in the way
        self._offer, self._result, self._streamed = None, result, (plan, interp, table)
        self._hold_reason, self._standstill = "", None
        try:
            return self._loop(plan, interp, table, goal_q, result)
        finally:
            self._progress, self._standstill = (False, "", self._progress[2]), None
            self._result, self._streamed = None, None
            offer, self._offer = self._offer, None
            if offer is not None:
                offer.settle("the execution ended")
            self.link.claim(None)
            sys.setswitchinterval(switch)
            if gc_was_enabled:
                gc.enable()
            if policy is not None:
                _restore_priority(policy)
            zenoh_session.restore_threads(io_threads)

    def _take_splice(self, offer: PreparedSplice, phase: str, stream: PlanClockStream,
                     result: ExecutionResult) -> str:
        """Swap the stream's table for the offer's when that is invisible (module doc of
        ``planner.replan``): in the plan phase, the plan clock before the last segment both
        streams share; else drop it. Returns and settles the verdict."""
        # the next command is at most one tick of plan time ahead, and (on a scaled clock) is
        # interpolated between the rows around it: both must be rows the two streams share
        next_s = stream.plan_time_s + 2 * stream.table.period
        if phase != "plan":
            verdict = f"too late: the stream is in its {phase} phase"
        elif offer.plan.arm_names != self.link.arm_names:
            verdict = "not a plan of this cell's arms"
        elif offer.restart_s is not None:
            verdict = self._take_restart(offer, stream, result)
            if verdict == "spliced":
                return verdict
        elif next_s > offer.swap_before_s:
            verdict = (f"too late: plan time {stream.plan_time_s:.3f} s, the splice at knot "
                       f"{offer.knot} needed it before {offer.swap_before_s:.3f} s")
        else:
            stream.table, stream.last = offer.table, len(offer.table) - 1
            self._streamed = (offer.plan, offer.interp, offer.table)
            result.splices += 1
            self._event(result, "splice", f"at knot {offer.knot} ({offer.knot * offer.plan.dt:.2f} s), plan "
                                          f"time {stream.plan_time_s:.3f} s; {offer.detail}".rstrip("; "))
            offer.settle("spliced")
            return "spliced"
        result.splices_refused += 1
        self._event(result, "splice_refused", f"{verdict}; {offer.detail}".rstrip("; "))
        offer.settle(verdict)
        return verdict

    def _take_restart(self, offer: PreparedSplice, stream: PlanClockStream, result: ExecutionResult) -> str:
        """A motion from the standstill (``PreparedSplice.restart_s``): taken only while held at
        rate 0 with the arms commanded where the offer's table stands at ``restart_s``; the
        stream goes on from there on the new table and the hold ends. Returns "spliced" (and
        settles the offer) or why not (``_take_splice`` refuses it)."""
        standstill = self._standstill
        start_q = offer.table.planned(offer.restart_s / offer.table.period)
        if standstill is None or not self._hold_reason:
            verdict = "not at a standstill: the plan clock is not held at rate 0"
        elif float(np.max(np.abs(start_q[:, 1]))) > 1e-9:
            verdict = "the motion does not stand still where it would start"
        elif (gap := float(np.max(np.abs(start_q[:, 0] - standstill[1])))) > 1e-9:
            verdict = f"the motion starts {gap:.2e} rad from where the arms stand"
        else:
            stream.table, stream.last = offer.table, len(offer.table) - 1
            stream.u = offer.restart_s / offer.table.period
            self._streamed = (offer.plan, offer.interp, offer.table)
            self._hold_reason, self._standstill = "", None
            result.splices += 1
            self._event(result, "splice", f"from the standstill at plan time {standstill[0]:.3f} s, "
                                          f"the new plan from {offer.restart_s:.3f} s; {offer.detail}".rstrip("; "))
            offer.settle("spliced")
            return "spliced"
        return verdict

    def _loop(self, plan: Plan, interp: PlanInterpolator, table: CommandTable,
              goal_q: np.ndarray, result: ExecutionResult) -> ExecutionResult:
        cfg, link = self.config, self.link
        names = link.arm_names
        n = len(names)
        period = 1.0 / cfg.rate_hz
        timeout_ns = int(cfg.state_timeout * 1e9)
        # silence is counted in this loop's running time: after its own stall, the states that
        # came meanwhile are still with the receive thread (``loop_stalls``)
        stalls = LoopStalls(int(5e9 * period))
        seen_ns, stalled_at = dict.fromkeys(names, -1), dict.fromkeys(names, 0)
        track = np.zeros(n)
        lateness: list[float] = []
        phase, phase_t0, traj = "plan", 0.0, None
        abort_reason = ""
        settle_deadline = None
        held = ""
        per_arm = arm_limits_list(self.limits, names)
        clock = ScaledClock(period, np.array([lim.acceleration for lim in per_arm]),
                            np.array([lim.jerk for lim in per_arm]), cfg.clock)
        stream = PlanClockStream(table, clock)
        clock_watch = ClockWatch(names)
        on_clock = getattr(self.observer, "on_clock", None)
        self._event(result, "start", f"{plan.problem}: {interp.duration:.2f} s at {cfg.rate_hz:g} Hz")
        t0 = time.perf_counter() + cfg.start_delay
        t0_ns = time.monotonic_ns() + int(cfg.start_delay * 1e9)
        i = 0
        while True:
            target = t0 + i * period
            _sleep_until(target, self.config.spin_s)
            late = woke_late = time.perf_counter() - target
            skipped = 0
            if late > period:  # fell behind: count the missed ticks and skip to now
                skipped = int(late // period)
                result.deadline_misses += skipped
                i += skipped
                late -= skipped * period
                if phase != "stopping":
                    stream.skip(skipped)
                if woke_late >= STALL_EVENT_S:  # told: an adapter's watchdog may fire
                    self._event(result, "stall", f"the control loop woke {woke_late * 1e3:.0f} ms "
                                                 f"late at t = {(i - skipped) * period:.3f} s")
            lateness.append(late)
            stalls.cycle(time.monotonic_ns())
            t = i * period
            # --- command for t: the table at plan tick u, or the synchronized stop
            finished = False
            if phase == "stopping":
                cmd = traj.sample(t - phase_t0)  # clamped: at the end, at rest
                finished = t - phase_t0 >= traj.duration
                link.send(*cmd)
            else:
                row = stream.row()  # past the table (settling): the final state, held
                cmd = stream.command()
                if row is not None:  # full speed: a precomputed row's bytes as they are
                    link.send_values(table.values(row))
                else:
                    link.send(*cmd)
                if phase == "plan" and stream.tick >= table.approach_start:
                    phase = "approach"
                    self._event(result, "approach", f"{table.approach.duration:.3f} s onto the goal")
                finished = phase == "approach" and stream.at_end
            if self.observer is not None:
                self.observer.on_command(time.monotonic_ns(), phase, *cmd)
            result.ticks += 1
            i += 1
            if finished:
                if phase == "stopping":
                    break
                phase, settle_deadline = "settle", t + cfg.goal_time_tolerance
            # --- monitors
            if phase != "stopping":
                now_ns = time.monotonic_ns()
                states = link.states()
                reason = ""
                if self._cancel.is_set():
                    reason = f"cancelled ({self._cancel_reason})"
                for a, arm in enumerate(names):
                    if reason:
                        break
                    if not link.alive.get(arm, False):
                        reason = f"adapter of {arm} lost (liveliness)"
                        break
                    report, recv_ns = states[arm]
                    if recv_ns != seen_ns[arm]:
                        seen_ns[arm], stalled_at[arm] = recv_ns, stalls.total_ns
                    silence_ns = stalls.silence_ns(recv_ns, stalled_at[arm], now_ns)
                    if report.status == AdapterStatus.FAULT:
                        reason = f"{arm} fault {report.fault.name}: {report.message}"
                    elif report.status in (AdapterStatus.STOPPING, AdapterStatus.STOPPED):
                        reason = f"{arm} adapter stopped ({report.status.name}: {report.message})"
                    elif silence_ns > timeout_ns and now_ns - t0_ns > timeout_ns:
                        reason = f"no state from {arm} for {silence_ns / 1e6:.0f} ms"
                    elif (unsafe := safety_problem(report)) is not None:
                        reason = f"{arm} {unsafe}"
                    else:
                        err = float(np.max(np.abs(np.asarray(report.q) - cmd[0][a])))
                        if phase != "settle":
                            track[a] = max(track[a], err)
                        if err > cfg.path_tolerance and phase != "settle":
                            reason = (f"{arm} path tolerance: {err:.3f} rad from the command "
                                      f"(tolerance {cfg.path_tolerance})")
                if reason:
                    abort_reason = reason
                    kind = "cancel" if self._cancel.is_set() else "abort"
                    self._event(result, kind, reason)
                    phase, phase_t0 = "stopping", t
                    traj = stop_trajectory(*cmd, self.limits, names)
                    result.stop_started_ns = time.monotonic_ns()
                    continue
                if phase == "settle":
                    q_meas = np.array([states[arm][0].q for arm in names])
                    qd_meas = np.array([states[arm][0].qd for arm in names])
                    err = np.max(np.abs(q_meas - goal_q), axis=1)
                    at_rest = np.all(np.abs(qd_meas) <= cfg.goal_speed_tolerance)
                    if np.all(err <= cfg.goal_tolerance) and at_rest:
                        break
                    if t >= settle_deadline:
                        abort_reason = (f"goal not reached within {cfg.goal_time_tolerance} s: "
                                        f"errors {', '.join(f'{e:.4f}' for e in err)} rad")
                        self._event(result, "abort", abort_reason)
                        break
                    continue
                # --- a re-solved plan offered by another thread: swapped in where it is the same
                if self._offer is not None:
                    offer, self._offer = self._offer, None
                    verdict = self._take_splice(offer, phase, stream, result)
                    if verdict == "spliced":
                        plan, table, goal_q = offer.plan, offer.table, offer.goal_q
                # --- the plan clock: one rate for every arm, the slowest arm's speed scaling
                scalings = clock_watch.scalings(states)
                slowest = float(np.min(scalings)) if cfg.follow_speed_scaling else 1.0
                hold = self._hold_reason
                if hold != held:  # a hold asked by another thread (replanning): the clock pauses
                    self._event(result, "hold" if hold else "release", hold or f"released ({held})")
                    held = hold
                stream.advance(0.0 if hold else slowest)
                st = clock.state
                self._standstill = ((stream.plan_time_s, np.array(cmd[0], float))
                                    if hold and phase == "plan" and st.rate == 0.0 and st.rate_dot == 0.0
                                    and st.rate_ddot == 0.0 else None)
                for kind, detail, arm in clock_watch.changes(slowest, scalings):
                    self._event(result, kind, detail, arm)
                clock_watch.tick(clock.state.rate, period)
                if on_clock is not None and (not clock.state.full_speed or result.ticks % 10 == 0):
                    on_clock(time.monotonic_ns(), stream.plan_time_s, clock.state.rate, slowest, scalings)
                self._progress = (True, phase, stream.plan_time_s)
        link.control(ControlCode.HOLD)  # end of the stream: adapters hold still, watchdog off
        result.duration_s = time.perf_counter() - t0
        states = link.states()
        q_meas = np.array([states[arm][0].q for arm in names])
        result.final_error = np.max(np.abs(q_meas - goal_q), axis=1).tolist()
        result.max_tracking_error = track.tolist()
        lat = np.array(lateness)
        result.lateness_p50_ms = float(np.percentile(lat, 50) * 1e3)
        result.lateness_p99_ms = float(np.percentile(lat, 99) * 1e3)
        result.latency_p50_ms, result.latency_p99_ms = link.latency_percentiles_ms()
        result.plan_time_s = stream.plan_time_s
        result.min_clock_rate = clock_watch.min_rate
        result.scaled_time_s, result.paused_time_s = clock_watch.scaled_time_s, clock_watch.paused_time_s
        result.min_speed_scaling = clock_watch.min_scaling.tolist()
        if abort_reason:
            result.outcome, result.reason = "aborted", abort_reason
        else:
            result.outcome, result.reason = "succeeded", "every arm at its goal, at rest"
        self._event(result, "finish", f"{result.outcome}: {result.reason}")
        return result
