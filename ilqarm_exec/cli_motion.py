"""``ilqarm sim``, ``ilqarm execute`` and ``ilqarm run``: motion on a (simulated or real) cell.

Exit codes (besides the planner's 0 / 2 / 3): 4 the plan was rejected before any motion
(limits, start state, adapters not ready), 5 the execution was aborted (every arm was brought
to a synchronized stop; the summary says why).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_UNSOLVED, EXIT_REJECTED, EXIT_ABORTED = 0, 1, 2, 3, 4, 5


def _err(message: str) -> None:
    print(f"ilqarm: {message}", file=sys.stderr, flush=True)


def _add_executor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=500.0, choices=(500.0, 125.0),
                   help="control rate, Hz (500: UR e-Series, 125: CB-series; default 500)")
    p.add_argument("--retime", action="store_true",
                   help="slow a plan that violates the limits down uniformly until it passes")
    p.add_argument("--path-tolerance", type=float, default=None, metavar="RAD",
                   help="abort when an arm is further than this from its command (default 0.2)")
    p.add_argument("--goal-time-tolerance", type=float, default=None, metavar="S",
                   help="time allowed after the motion to settle on the goal (default 2)")
    p.add_argument("--start-tolerance", type=float, default=None, metavar="RAD",
                   help="largest start offset from the measured state (default 0.01)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority of the control loop where permitted (default 20; 0: off)")
    p.add_argument("--port", type=int, default=None,
                   help="executor's Zenoh port on 127.0.0.1 (default: configs/zenoh/executor.json5)")
    p.add_argument("--zenoh-config", type=Path, default=None, help="executor's Zenoh config")


def _executor_config(args):
    from .executor import ExecutorConfig

    kw = {"rate_hz": args.rate, "retime": args.retime}
    if getattr(args, "rt_priority", None) is not None:
        kw["realtime_priority"] = args.rt_priority
    for name in ("path_tolerance", "goal_time_tolerance", "start_tolerance"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return ExecutorConfig(**kw)


def _execute(plan, goal, limits, cell_name: str, args, port: int | None) -> int:
    from .executor import Executor
    from .motion import cancel_on_signals, executor_link

    with executor_link(cell_name, plan.arm_names, port, args.zenoh_config) as link:
        executor = Executor(link, limits, _executor_config(args))
        print(f"executing {plan.problem!r} on cell {cell_name!r} ({len(plan.arm_names)} arms, "
              f"{plan.duration:.1f} s) ...", flush=True)
        with cancel_on_signals(executor):
            result = executor.execute(plan, goal=goal)
    print(result.summary(), flush=True)
    out = getattr(args, "result_out", None)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result.to_dict(), indent=1))
    if result.outcome == "succeeded":
        return EXIT_OK
    return EXIT_REJECTED if result.outcome == "rejected" else EXIT_ABORTED


# ---------------------------------------------------------------------------------------------

def add_sim(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="run the PyBullet-simulated UR5e cell's adapters (until Ctrl-C)",
        description="Start the simulated cell's adapters; they connect to the executor's port "
                    "(ilqarm execute / run --no-sim).")
    p.add_argument("--cell", type=Path, default=None, help="cell file (default configs/cells/dual_ur5e.toml)")
    p.add_argument("--problem", type=Path, default=None,
                   help="problem file: the arms start at its start states, with its obstacles")
    p.add_argument("--port", type=int, default=None, help="executor's port on 127.0.0.1 (default 7447)")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    from hw_adapters import node, zenoh_session
    from .motion import DEFAULT_CELL

    argv = ["--cell", str(args.cell or DEFAULT_CELL)]
    if args.problem is not None:
        argv += ["--problem", str(args.problem)]
    if args.port is not None:
        argv += ["--connect", zenoh_session.loopback_endpoint(args.port)]
    return node.main(argv)


def add_execute(subparsers) -> None:
    p = subparsers.add_parser(
        "execute", help="check a plan with Ruckig and stream it to running adapters",
        description="Check plan.json against the limits and the measured state, then execute it "
                    "on the adapters connected to this executor (e.g. `ilqarm sim`). Exit 0 "
                    "done, 2 bad input, 4 rejected, 5 aborted.")
    p.add_argument("plan", type=Path, help="plan JSON (from ilqarm plan)")
    p.add_argument("--cell", type=Path, default=None,
                   help="cell file giving the key namespace (default configs/cells/dual_ur5e.toml)")
    p.add_argument("--result-out", type=Path, default=None, help="write the execution result JSON here")
    _add_executor_arguments(p)
    p.set_defaults(func=cmd_execute)


def cmd_execute(args) -> int:
    from planner.plan import Plan
    from planner.robot import load_arm_model
    from planner.scenarios import load_cell
    from .motion import DEFAULT_CELL

    try:
        plan = Plan.load(args.plan)
    except (OSError, ValueError) as exc:
        _err(f"{args.plan}: not a plan: {exc}")
        return EXIT_BAD_INPUT
    try:
        cell = load_cell(args.cell or DEFAULT_CELL)
    except Exception as exc:  # noqa: BLE001 - a bad cell file is bad input
        _err(f"{args.cell}: bad cell file: {exc}")
        return EXIT_BAD_INPUT
    return _execute(plan, plan.goal, load_arm_model().limits, cell.name, args, args.port)


def add_run(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="plan + check + execute (default: the dual-UR5e cell on an embedded PyBullet sim)",
        description="Plan the problem, check the plan with Ruckig and execute it. Without "
                    "--no-sim a PyBullet cell is started for it. Exit 0 done, 2 bad input, 3 not "
                    "solved, 4 rejected, 5 aborted.")
    p.add_argument("problem", type=Path, nargs="?", default=None,
                   help="problem file (default configs/problems/dual_ur5e_cross.toml)")
    p.add_argument("--cell", type=Path, default=None,
                   help="cell file (default: the cell is the problem's arms; with --no-sim, "
                        "configs/cells/dual_ur5e.toml)")
    p.add_argument("--no-sim", action="store_true", help="use adapters that are already running")
    p.add_argument("--out", type=Path, default=None,
                   help="where to write plan.json and execution.json (default logs/<UTC time>-<name>/)")
    _add_executor_arguments(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    import datetime as dt

    from hw_adapters import zenoh_session
    from planner.problem import ProblemError, load_problem
    from planner.scenarios import load_cell
    from planner.solver import plan as run_planner
    from .motion import DEFAULT_CELL, DEFAULT_PROBLEM, ROOT, SIM_CELL_NAME, embedded_cell

    problem_path = args.problem or DEFAULT_PROBLEM
    try:
        problem = load_problem(problem_path)
    except ProblemError as exc:
        _err(f"{problem_path}: bad problem: {exc}")
        return EXIT_BAD_INPUT
    cell_path = args.cell or (DEFAULT_CELL if args.no_sim else None)
    try:
        cell_name = load_cell(cell_path).name if cell_path is not None else SIM_CELL_NAME
    except Exception as exc:  # noqa: BLE001
        _err(f"{cell_path}: bad cell file: {exc}")
        return EXIT_BAD_INPUT
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out_dir = args.out or ROOT / "logs" / f"{stamp}-{problem.name}"
    out_dir.mkdir(parents=True, exist_ok=True)
    args.result_out = out_dir / "execution.json"

    print(f"planning {problem.name!r}: {problem.n_arms} arms, {problem.horizon:g} s ...", flush=True)
    result = run_planner(problem, on_iteration=None)
    result.save(out_dir / "plan.json")
    print(f"  {'solved' if result.success else 'NOT SOLVED'} in {result.planning_time_s:.3f} s, "
          f"{result.iterations} iterations, path {result.path_length():.2f} rad "
          f"-> {out_dir / 'plan.json'}", flush=True)
    if not result.success:
        _err(f"not executing an unsolved plan: {result.message}")
        return EXIT_UNSOLVED
    limits = problem.robot.limits
    if args.no_sim:
        return _execute(result, result.goal, limits, cell_name, args, args.port)
    port = args.port or zenoh_session.free_port()
    with embedded_cell(problem=problem_path, cell=cell_path, cell_name=cell_name, port=port):
        print(f"started the PyBullet cell {cell_name!r} (tcp/127.0.0.1:{port})", flush=True)
        return _execute(result, result.goal, limits, cell_name, args, port)


def add_bench_exec(subparsers) -> None:
    p = subparsers.add_parser(
        "bench-exec", help="benchmark execution: deadline misses, command latency, tracking error",
        description="Plan the default problem and its reverse, then execute them back and forth "
                    "on an embedded PyBullet cell and print the control-loop figures.")
    p.add_argument("--runs", type=int, default=4, help="executions (alternating directions, default 4)")
    p.add_argument("--problem", type=Path, default=None, help="problem (default: the dual-UR5e cross)")
    _add_executor_arguments(p)
    p.set_defaults(func=cmd_bench_exec)


def cmd_bench_exec(args) -> int:
    import numpy as np

    from hw_adapters import zenoh_session
    from planner.problem import load_problem, parse_problem
    from planner.solver import plan as run_planner
    from .executor import Executor
    from .motion import DEFAULT_PROBLEM, SIM_CELL_NAME, embedded_cell, executor_link

    path = args.problem or DEFAULT_PROBLEM
    forward = load_problem(path)
    raw = forward.to_dict()
    for arm in raw["arms"]:
        arm["start"], arm["goal"] = arm["goal"], arm["start"]
    backward = parse_problem(raw)
    plans = [run_planner(forward), run_planner(backward)]
    if not all(p.success for p in plans):
        _err("the benchmark problem (or its reverse) is not solved")
        return EXIT_UNSOLVED
    port = args.port or zenoh_session.free_port()
    results = []
    with embedded_cell(problem=path, cell=None, cell_name=SIM_CELL_NAME, port=port), \
            executor_link(SIM_CELL_NAME, plans[0].arm_names, port, args.zenoh_config) as link:
        executor = Executor(link, forward.robot.limits, _executor_config(args))
        for run in range(args.runs):
            plan = plans[run % 2]
            res = executor.execute(plan, goal=plan.goal)
            results.append(res)
            if res.outcome != "succeeded":
                print(f"run {run + 1}/{args.runs}: {res.summary()}", flush=True)
                return EXIT_ABORTED if res.outcome == "aborted" else EXIT_REJECTED
            print(f"run {run + 1}/{args.runs}: {res.outcome}, {res.deadline_misses}/{res.ticks} "
                  f"misses, latency p50 {res.latency_p50_ms:.3f} p99 {res.latency_p99_ms:.3f} ms, "
                  f"max tracking {max(res.max_tracking_error):.4f} rad", flush=True)
    ticks = sum(r.ticks for r in results)
    misses = sum(r.deadline_misses for r in results)
    lat50 = np.median([r.latency_p50_ms for r in results])
    lat99 = max(r.latency_p99_ms for r in results)
    late99 = max(r.lateness_p99_ms for r in results)
    track = max(max(r.max_tracking_error) for r in results)
    final = max(max(r.final_error) for r in results)
    print(f"\n{len(results)} executions at {args.rate:g} Hz, {len(plans[0].arm_names)} arms:")
    print(f"| deadline misses | {misses}/{ticks} ({100.0 * misses / max(ticks, 1):.3f} %) |")
    print(f"| tick lateness p99 (worst run) | {late99:.3f} ms |")
    print(f"| command latency executor -> adapter p50 (median run) / p99 (worst run) | "
          f"{lat50:.3f} / {lat99:.3f} ms |")
    print(f"| max tracking error (commanded vs measured) | {track:.4f} rad |")
    print(f"| max final error | {final:.5f} rad |")
    return EXIT_OK
