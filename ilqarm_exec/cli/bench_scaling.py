"""``ilqarm bench-scaling``: arms that slow down on their own, on an embedded PyBullet cell.

Executes the default problem and its reverse alternately under scenarios driven through the
simulated cell's speed sliders and safety (``hw_adapters.sim_control``):

* ``full``    no slider moves (the reference: the precomputed stream as it is);
* ``scaled``  a1 at 0.5 from the start, 0.3 from 0.8 T, 1.0 from 1.5 T (T: the plan's duration);
* ``hold``    a1 at 0 for 1 s from 0.4 T, then 1.0;
* ``unaware`` a1 at 0.1 from the start, the executor NOT following speed scaling (what the
  shared clock prevents: the slowed arm lags its plan);
* ``pstop``   a protective stop raised on a1 at 0.4 T; then the cell is planned again from the
  measured states (``planner.states.with_starts``) and executed to the goal.

Per run: outcome, duration (and the plan time it covered), deadline misses, tick lateness, the
inter-arm minimum distance over the measured states against the plan's (the coordination the
clock keeps), and for ``pstop`` the stop latency: the executor receiving a1's fault -> the
synchronized stop of every arm starting, and -> every arm at rest.

Exit codes: 0 done, 3 the problem is not solved, 5 a run that must succeed did not.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from .common import EXIT_BAD_INPUT, EXIT_OK, err, positive_int
from .executing import EXIT_ABORTED, add_executor_arguments, executor_config
from .inputs import check_executor_config, read_problem

EXIT_UNSOLVED = 3
SCENARIOS = ("full", "scaled", "hold", "unaware", "pstop")


def add_bench_scaling(subparsers) -> None:
    p = subparsers.add_parser(
        "bench-scaling", help="speed scaling and safety stops on an embedded PyBullet cell: "
                              "distance error, durations, stop latency, deadline misses",
        description="Execute the default problem (and its reverse) under speed-slider and "
                    "protective-stop scenarios on an embedded PyBullet cell; print per run and "
                    "in total.")
    p.add_argument("--runs", type=positive_int, default=2, help="rounds of every scenario (default 2)")
    p.add_argument("--scenarios", default=",".join(SCENARIOS),
                   help=f"comma-separated subset of {', '.join(SCENARIOS)}")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_bench_scaling)


class Tap:
    """ExecutionObserver keeping the measured states per arm and when a fault arrived."""

    def __init__(self, arm_names):
        self.arm_names = tuple(arm_names)
        self.states: dict[str, list[tuple[int, np.ndarray, np.ndarray]]] = {a: [] for a in self.arm_names}
        self.first_fault: dict[str, int] = {}
        self.fault_codes: dict[str, str] = {}  # the first fault's code per arm
        self._was_ok: dict[str, bool] = {}  # a report without a fault came from the arm
        self.commands: list[tuple[int, np.ndarray]] = []
        self.started = threading.Event()
        self.started_ns = 0  # when the executor's start event came

    def on_event(self, event) -> None:
        if event.kind == "start":
            self.started_ns = time.monotonic_ns()
            self.started.set()

    def on_command(self, t_ns, phase, q, qd, qdd) -> None:
        self.commands.append((t_ns, np.array(q)))

    def on_state(self, report, recv_ns) -> None:
        if report.arm in self.states:
            self.states[report.arm].append((recv_ns, np.array(report.q), np.array(report.qd)))
            faulted = getattr(report.status, "name", "") == "FAULT"
            # a fault that comes in this run (not one an earlier run left, until it is reset)
            if faulted and self._was_ok.get(report.arm, False):
                self.first_fault.setdefault(report.arm, recv_ns)
                self.fault_codes.setdefault(report.arm, getattr(report.fault, "name", str(report.fault)))
            self._was_ok[report.arm] = self._was_ok.get(report.arm, False) or not faulted

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """(times ns (M,), configurations (M, arms, 6)): at every report of the first arm, the
        latest report of each other arm (from the first report of every arm on)."""
        first, *others = self.arm_names
        times = {a: np.array([t for t, _, _ in self.states[a]]) for a in others}
        out_t, out_q = [], []
        for t, q, _ in self.states[first]:
            row = [q]
            for a in others:
                j = int(np.searchsorted(times[a], t, side="right")) - 1
                if j < 0:
                    break
                row.append(self.states[a][j][1])
            else:
                out_t.append(t)
                out_q.append(np.stack(row))
        return np.array(out_t, dtype=np.int64), np.array(out_q)

    def synchronized(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, arms, 6) measured and (M, arms, 6) commanded: ``measured`` and, at each of its
        times, the latest command of the executor (times before the first command left out)."""
        times, measured = self.measured()
        cmd_times = np.array([t for t, _ in self.commands])
        c = np.searchsorted(cmd_times, times, side="right") - 1
        keep = c >= 0
        commanded = [self.commands[i][1] for i in c[keep]]
        return measured[keep], np.array(commanded)

    def at_rest_after(self, t_ns: int, speed: float = 0.01) -> int | None:
        """When every arm's measured speed last rose above ``speed`` after ``t_ns`` (ns)."""
        last = t_ns
        for arm in self.arm_names:
            moving = [t for t, _, qd in self.states[arm] if t >= t_ns and np.max(np.abs(qd)) > speed]
            if moving:
                last = max(last, moving[-1])
        return last


def inter_arm_distances(problem, q: np.ndarray) -> np.ndarray:
    """Per configuration of q (M, N, 6): the smallest distance between capsules of different arms."""
    from planner.collision import CellCollision

    cell = CellCollision(problem)
    chunks = np.array_split(q, max(1, len(q) // 500))
    return np.concatenate([cell.evaluate(c, gradients=False).inter.d.min(axis=(1, 2)) for c in chunks])


def inter_arm_minimum(problem, q: np.ndarray) -> float:
    """The smallest distance between capsules of different arms over configurations q (M, N, 6)."""
    return float(inter_arm_distances(problem, q).min())


def planned_minimum(problem, plan, rate_hz: float) -> float:
    """``inter_arm_minimum`` over the plan as the executor streams it (the Ruckig interpolation)."""
    from ..execution.commands import CommandTable
    from ..execution.interpolate import PlanInterpolator

    limits = problem.robot.limits
    table = CommandTable(PlanInterpolator(plan, limits, rate_hz), plan.q[-1], limits, plan.arm_names)
    return inter_arm_minimum(problem, table.rows[:, :, 0])


def _at(tap: Tap, actions) -> threading.Thread:
    """Run (seconds after the first command, callable) actions on a thread."""
    def run():
        if not tap.started.wait(30):
            return
        t0 = time.monotonic()
        for at, action in actions:
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            action()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def parse_scenarios(text: str, known: tuple[str, ...]) -> list[str] | None:
    """The comma-separated scenario names of ``--scenarios`` (None, said on stderr, when one is
    unknown or none is given)."""
    scenarios = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in scenarios if s not in known]
    if unknown or not scenarios:
        err(f"--scenarios: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(known)}")
        return None
    return scenarios


def default_problem_and_reverse() -> list:
    """The default problem and the same with every start and goal swapped (a bench executes
    them in turn, so that every run starts where the last one ended)."""
    from planner.problem import parse_problem

    from ..execution.cell import DEFAULT_PROBLEM

    forward = read_problem(DEFAULT_PROBLEM)
    raw = forward.to_dict()
    for arm in raw["arms"]:
        arm["start"], arm["goal"] = arm["goal"], arm["start"]
    return [forward, parse_problem(raw)]


def bench_inputs(args, known: tuple[str, ...]):
    """What a bench on the PyBullet cell starts from: (its ``--scenarios``, the default problem
    and its reverse, the executor configuration); None, said on stderr, for a bad
    ``--scenarios`` (a bad executor config raises like every command's)."""
    scenarios = parse_scenarios(args.scenarios, known)
    if scenarios is None:
        return None
    check_executor_config(args)
    return scenarios, default_problem_and_reverse(), executor_config(args)


def cmd_bench_scaling(args) -> int:
    from dataclasses import replace

    from hw_adapters import zenoh_session
    from hw_adapters.sim_control import SimControl
    from planner.states import with_starts
    from planner.strategy import plan as run_planner

    from ..execution.cell import DEFAULT_PROBLEM, SIM_CELL_NAME, embedded_cell, executor_link
    from ..execution.executor import Executor

    inputs = bench_inputs(args, SCENARIOS)
    if inputs is None:
        return EXIT_BAD_INPUT
    scenarios, problems, config = inputs
    forward = problems[0]
    plans = [run_planner(p) for p in problems]
    if not all(p.success for p in plans):
        err("the benchmark problem (or its reverse) is not solved")
        return EXIT_UNSOLVED
    planned_min = [planned_minimum(p, plan, config.rate_hz) for p, plan in zip(problems, plans)]
    names = plans[0].arm_names
    port = args.port or zenoh_session.free_port()
    rows: dict[str, list[dict]] = {s: [] for s in scenarios}
    status = EXIT_OK
    with embedded_cell(problem=DEFAULT_PROBLEM, cell=None, cell_name=SIM_CELL_NAME, port=port), \
            executor_link(SIM_CELL_NAME, names, port, args.zenoh_config) as link:
        control = SimControl(link.session, SIM_CELL_NAME)
        k = 0
        for _ in range(args.runs):
            for scenario in scenarios:
                d = k % 2
                problem, plan, duration = problems[d], plans[d], plans[d].duration
                tap = Tap(names)
                cfg = replace(config, follow_speed_scaling=scenario != "unaware")
                executor = Executor(link, forward.robot.limits, cfg, observer=tap)
                link.observer = tap
                actions = []
                if scenario == "scaled":
                    control.set_speed("a1", 0.5)
                    actions = [(0.8 * duration, lambda: control.set_speed("a1", 0.3)),
                               (1.5 * duration, lambda: control.set_speed("a1", 1.0))]
                elif scenario == "hold":
                    actions = [(0.4 * duration, lambda: control.set_speed("a1", 0.0)),
                               (0.4 * duration + 1.0, lambda: control.set_speed("a1", 1.0))]
                elif scenario == "unaware":
                    control.set_speed("a1", 0.1)
                elif scenario == "pstop":
                    actions = [(0.4 * duration, lambda: control.protective_stop("a1", "bench"))]
                time.sleep(0.5 if scenario in ("scaled", "unaware") else 0.0)  # the slider ramps
                thread = _at(tap, actions)
                res = executor.execute(plan)
                thread.join(30)
                link.observer = None
                control.set_speed("a1", 1.0)
                row = {"run": k + 1, "direction": "fwd" if d == 0 else "back", "outcome": res.outcome,
                       "reason": res.reason, "duration_s": res.duration_s, "plan_s": duration,
                       "plan_time_s": res.plan_time_s, "misses": res.deadline_misses, "ticks": res.ticks,
                       "lateness_p99_ms": res.lateness_p99_ms,
                       "tracking_rad": max(res.max_tracking_error or [0.0])}
                measured, commanded = tap.synchronized()
                if len(measured):
                    d_meas = inter_arm_distances(problem, measured)
                    row["distance_error_mm"] = 1e3 * (float(d_meas.min()) - planned_min[d])
                    # the plan as the arms should be now (the command) against where they are
                    lag = np.abs(d_meas - inter_arm_distances(problem, commanded))
                    row["tick_distance_error_mm"] = 1e3 * float(lag.max())
                if scenario == "pstop":
                    fault = tap.first_fault.get("a1")
                    if fault and res.stop_started_ns:
                        row["fault_to_stop_ms"] = (res.stop_started_ns - fault) / 1e6
                        row["stop_to_rest_ms"] = (tap.at_rest_after(res.stop_started_ns)
                                                  - res.stop_started_ns) / 1e6
                    control.unlock("a1")  # the operator clears the stop (on a UR: the pendant)
                if not res.succeeded:  # plan again from where the arms stopped, to the same goal
                    time.sleep(0.3)
                    q_meas, _ = link.measured()
                    recovery = run_planner(with_starts(problem, q_meas))
                    back = Executor(link, forward.robot.limits, config).execute(recovery) \
                        if recovery.success else None
                    row["recovery"] = back.outcome if back is not None else "not solved"
                    if back is None or not back.succeeded or scenario not in ("unaware", "pstop"):
                        status = EXIT_ABORTED
                rows[scenario].append(row)
                k += 1
                _print_run(scenario, row)
                if status != EXIT_OK:
                    break
            if status != EXIT_OK:
                break
        _print_table(rows, len(names), config.rate_hz)
    return status


def _print_run(scenario: str, r: dict) -> None:
    extra = ""
    if "distance_error_mm" in r:
        extra += (f", inter-arm minimum {r['distance_error_mm']:+.2f} mm vs the plan's, distance "
                  f"error vs the command per tick <= {r['tick_distance_error_mm']:.2f} mm")
    if "fault_to_stop_ms" in r:
        extra += (f", fault received -> stop {r['fault_to_stop_ms']:.1f} ms, stop -> at rest "
                  f"{r['stop_to_rest_ms']:.0f} ms")
    if "recovery" in r:
        extra += f", then planned from the measured states: {r['recovery']}"
    print(f"run {r['run']} {scenario:<8} {r['direction']}: {r['outcome']} ({r['reason']}), "
          f"{r['duration_s']:.2f} s for {r['plan_time_s']:.2f} s of plan, {r['misses']}/{r['ticks']} "
          f"misses, lateness p99 {r['lateness_p99_ms']:.3f} ms, tracking {r['tracking_rad']:.4f} rad"
          + extra, flush=True)


def _print_table(rows: dict[str, list[dict]], arms: int, rate_hz: float) -> None:
    def med(rs, key, fmt):
        values = [r[key] for r in rs if r.get(key) is not None]
        return format(float(np.median(values)), fmt) if values else "-"

    print(f"\n{arms} arms at {rate_hz:g} Hz, medians per scenario:")
    print("| scenario | runs | succeeded | duration s (plan s) | deadline misses | lateness p99 ms "
          "| inter-arm min vs plan mm (worst) | per-tick distance error mm (worst) | fault -> stop ms "
          "| stop -> rest ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario, rs in rows.items():
        if not rs:
            continue
        worst = max((abs(r["distance_error_mm"]) for r in rs if "distance_error_mm" in r), default=None)
        misses = sum(r["misses"] for r in rs)
        ticks = sum(r["ticks"] for r in rs)
        print(f"| {scenario} | {len(rs)} | {sum(r['outcome'] == 'succeeded' for r in rs)} | "
              f"{med(rs, 'duration_s', '.2f')} ({med(rs, 'plan_s', '.2f')}) | {misses}/{ticks} | "
              f"{med(rs, 'lateness_p99_ms', '.3f')} | {med(rs, 'distance_error_mm', '+.2f')} "
              f"({'-' if worst is None else f'{worst:.2f}'}) | {med(rs, 'tick_distance_error_mm', '.2f')} "
              f"({max((r['tick_distance_error_mm'] for r in rs if 'tick_distance_error_mm' in r), default=0):.2f}) | "
              f"{med(rs, 'fault_to_stop_ms', '.1f')} | "
              f"{med(rs, 'stop_to_rest_ms', '.0f')} |")

