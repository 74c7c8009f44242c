"""``ilqarm sim``, ``ilqarm execute`` and ``ilqarm run``: motion on a (simulated or real) cell.

Exit codes (besides the planner's 0 / 2 / 3): 4 the plan was rejected before any motion
(limits, start state, adapters not ready), 5 the execution was aborted (every arm was brought
to a synchronized stop; the summary says why).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import err, non_negative_float, port_number
from .executing import (
    EXIT_REJECTED,
    add_executor_arguments,
    add_recording_arguments,
    execute_and_report,
    executor_config,
    recording,
    run_dir_for,
    serve_updates,
)
from .inputs import (
    arm_model,
    bad_input,
    check_executor_config,
    check_problem_file,
    read_cell,
    read_plan,
    read_problem,
    read_setup,
    run_folder,
)
from .planning import add_shorten_argument, planner_for

EXIT_UNSOLVED = 3


def add_sim(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="run the PyBullet-simulated UR5e cell's adapters (until Ctrl-C)",
        description="Start the simulated cell's adapters; they connect to the executor's port "
                    "(ilqarm execute / run --no-sim).")
    p.add_argument("--cell", type=Path, default=None, help="cell file (default configs/cells/dual_ur5e.toml)")
    p.add_argument("--problem", type=Path, default=None,
                   help="problem file: the arms start at its start states, with its obstacles")
    p.add_argument("--port", type=port_number, default=None, help="executor's port on 127.0.0.1 (default 7447)")
    p.add_argument("--speed", action="append", default=None, metavar="ARM=FRACTION",
                   help="an arm's speed slider at start, 0..1 (repeatable; default 1; at run time: "
                        "ilqarm sim-control)")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    from hw_adapters import node, zenoh_session

    from ..execution.cell import DEFAULT_CELL
    from .inputs import check_speed

    setup = read_setup(args.cell, args.problem)  # a bad file: one line, exit 2 (the node would say it too)
    argv = ["--cell", str(args.cell or DEFAULT_CELL)]
    if args.problem is not None:
        argv += ["--problem", str(args.problem)]
    for item in args.speed or ():
        check_speed(item, [a.name for a in setup.arms])
        argv += ["--speed", item]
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
    p.add_argument("--result-out", type=Path, default=None,
                   help="write the execution result JSON here (default: execution.json in the run folder)")
    add_recording_arguments(p)
    add_executor_arguments(p)
    p.set_defaults(func=cmd_execute)


def cmd_execute(args) -> int:
    from ..execution.on_cell import forwarder_priority, record_plan_in_cell

    plan = read_plan(args.plan)
    cell = read_cell(args.cell)
    check_executor_config(args)
    limits = arm_model().limits
    run_dir = run_dir_for(args, plan.problem or Path(args.plan).stem)
    if run_dir is not None and args.result_out is None:
        args.result_out = run_dir / "execution.json"
    with recording(run_dir, plan.problem, "execute",
                   rt_priority=forwarder_priority(executor_config(args))) as recorder:
        if recorder is not None:
            record_plan_in_cell(recorder, run_dir, cell, plan)
        return execute_and_report(plan, plan.goal, limits, cell.name, args, args.port, recorder)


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
                   help="the run folder: plan.json, execution.json, run.mcap, run.rrd, summary.json "
                        "(default <log dir>/<UTC time>-<name>/)")
    p.add_argument("--planner", choices=("strategy", "ilq"), default="strategy",
                   help="strategy (default): the ILQ game, then a game warm-started from an "
                        "RRT-Connect path, then that path; ilq: the ILQ game alone")
    add_shorten_argument(p)
    p.add_argument("--clearance", type=non_negative_float, default=None, metavar="M",
                   help="how close (m) capsules may come: the cost, the validator and the "
                        "start/goal check (default: the problem file's, else 0.01)")
    p.add_argument("--from-measured", action="store_true",
                   help="plan from the arms' measured states instead of the file's starts (after "
                        "a stop: never resume the old plan); needs the running cell (--no-sim)")
    p.add_argument("--replan", action="store_true",
                   help="accept world updates while moving (ilqarm/<cell>/srv/update, `ilqarm "
                        "remote update`): re-solved from the running plan and spliced in")
    add_recording_arguments(p, out=False)
    add_executor_arguments(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    from ..execution.cell import DEFAULT_CELL, DEFAULT_PROBLEM, SIM_CELL_NAME
    from .warmup import compile_before_planning
    problem_path = args.problem or DEFAULT_PROBLEM
    check_problem_file(problem_path, args.clearance)  # bad files refused before any compile wait
    cell_path = args.cell or (DEFAULT_CELL if args.no_sim else None)
    cell_name = read_cell(cell_path).name if cell_path is not None else SIM_CELL_NAME
    check_executor_config(args)
    compile_before_planning()  # issue 17: a cold numba cache compiles here, once, and says so
    problem = read_problem(problem_path, args.clearance)
    if cell_path is not None and not args.no_sim:
        read_setup(cell_path, problem_path)  # the embedded cell is built from both
    if args.from_measured:
        problem = problem_from_measured(problem, problem_path, cell_name, args)
        if problem is None:
            return EXIT_REJECTED
    out_dir = run_folder(problem.name, args.log_dir, args.out)
    args.result_out = out_dir / "execution.json"
    worker = None
    if args.replan:  # started now: it loads the kernels while the plan is made
        from ..execution.solve_worker import SolveWorker
        worker = SolveWorker()
    try:
        return _plan_and_execute(args, problem, problem_path, cell_path, cell_name, out_dir, worker)
    finally:
        if worker is not None:
            worker.close()


def _plan_and_execute(args, problem, problem_path, cell_path, cell_name, out_dir, worker) -> int:
    from hw_adapters import zenoh_session

    from ..execution.cell import embedded_cell
    from ..execution.on_cell import forwarder_priority

    run_planner, options = planner_for(argparse.Namespace(variant="full", planner=args.planner,
                                                        no_shorten=args.no_shorten))
    with recording(None if args.no_record else out_dir, problem.name, "run",
                   rt_priority=forwarder_priority(executor_config(args))) as recorder:
        print(f"planning {problem.name!r}: {problem.n_arms} arms, {problem.horizon:g} s ...", flush=True)
        if recorder is not None:
            recorder.record_problem(problem, options)
        result = run_planner(problem, options,
                             on_iteration=recorder.on_iteration if recorder is not None else None)
        result.save(out_dir / "plan.json")
        if recorder is not None:
            recorder.record_plan(result)
        print(f"  {'solved' if result.success else 'NOT SOLVED'} in {result.planning_time_s:.3f} s, "
              f"{result.iterations} iterations, path {result.path_length():.2f} rad "
              f"-> {out_dir / 'plan.json'}", flush=True)
        if not result.success:
            err(f"not executing an unsolved plan: {result.message}")
            return EXIT_UNSOLVED
        limits = problem.robot.limits
        if args.no_sim:
            attach = serve_updates(problem, worker) if worker is not None else None
            return execute_and_report(result, result.goal, limits, cell_name, args, args.port, recorder,
                                      attach)
        port = args.port or zenoh_session.free_port()
        attach = (serve_updates(problem, worker, zenoh_session.loopback_endpoint(port))
                  if worker is not None else None)
        with embedded_cell(problem=problem_path, cell=cell_path, cell_name=cell_name, port=port):
            print(f"started the PyBullet cell {cell_name!r} (tcp/127.0.0.1:{port})", flush=True)
            return execute_and_report(result, result.goal, limits, cell_name, args, port, recorder, attach)


def problem_from_measured(problem, problem_path: Path, cell_name: str, args):
    """``problem`` starting where the running cell's arms are (None: the cell did not report,
    said on stderr); a measured start that touches is bad input like a file's."""
    from planner.fields import ProblemError
    from planner.states import with_starts

    from ..execution.on_cell import CellNotReady, measured_states

    if not args.no_sim:
        raise bad_input(None, "--from-measured plans from the arms' measured states: it needs the "
                              "running cell (add --no-sim)")
    names = [a.name for a in problem.arms]
    try:
        starts = measured_states(cell_name, names, port=args.port, zenoh_config=args.zenoh_config,
                                 timeout=executor_config(args).ready_timeout)
    except CellNotReady as exc:
        err(f"cannot plan from the measured states: {exc}")
        return None
    try:
        problem = with_starts(problem, starts)
    except ProblemError as exc:
        raise bad_input(problem_path, exc, "bad problem (measured start)") from None
    for warning in problem.warnings:
        err(f"warning: {warning}")
    print("planning from the measured states: " + "; ".join(
        f"{n} [{', '.join(f'{v:.3f}' for v in q)}]" for n, q in zip(names, starts)), flush=True)
    return problem

