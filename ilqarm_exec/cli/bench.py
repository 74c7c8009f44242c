"""``ilqarm scenarios`` (benchmark problem files) and ``ilqarm bench`` (the paper's benchmark and
its table)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TextIO

from .common import (
    EXIT_BAD_INPUT,
    EXIT_ERROR,
    EXIT_OK,
    csv_list,
    err,
    non_negative_int,
    positive_float,
    positive_int,
)
from .inputs import arm_model
from .planning import (
    LARGER_SCENARIO_NAMES,
    PLANNER_NAMES,
    SCENARIO_NAMES,
    VARIANT_NAMES,
    add_clearance_argument,
    add_planner_arguments,
    add_shorten_argument,
    planner_options,
)


class ProgressBar:
    """A one-line text progress bar on a stream: ``[####....] 37/250 ring2 full SR 97.3%``.

    On a terminal the line is redrawn in place; otherwise (logs, pipes) a line is written at
    every 10 % and at the end, so logs stay readable.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30):
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1
        self._open = False

    def update(self, done: int, total: int, label: str) -> None:
        frac = done / total if total else 1.0
        filled = int(round(frac * self.width))
        line = f"[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} {label}"
        if self.tty:
            self.stream.write("\r" + line + "\033[K")
            self._open = True
            if done >= total:
                self.stream.write("\n")
                self._open = False
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= total:
                self.stream.write(line + "\n")
                self._last_decile = decile
        self.stream.flush()
        if done >= total:
            self._last_decile = -1

    def close(self) -> None:
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False


def add_scenarios(subparsers) -> None:
    names = SCENARIO_NAMES
    p = subparsers.add_parser(
        "scenarios", help="generate benchmark problem files",
        description="Generate random instances of the paper's scenarios as problem TOML files "
                    "(ring2/3/4: 2/3/4 arms on a 0.6 m circle; ring2_obs: ring2 with 3-5 "
                    "obstacles; cell: the real cell, two UR5e 0.8 m apart; cell_obs: with "
                    "obstacles). Starts and goals are collision-free; the straight-line motion "
                    "collides.")
    p.add_argument("scenario", type=csv_list(names + LARGER_SCENARIO_NAMES, "scenario", names),
                   help=f"scenario name ({', '.join(names)}; or the larger rings "
                        f"{', '.join(LARGER_SCENARIO_NAMES)}), a comma-separated list or 'all' (the six)")
    p.add_argument("--count", "-n", type=positive_int, default=10, help="instances (default 10)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--out", "-o", type=Path, required=True,
                   help="output directory (for several scenarios: one sub-directory each)")
    _add_generator_arguments(p)
    add_clearance_argument(p)
    p.set_defaults(func=cmd_scenarios)


def _add_generator_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--line-collision", choices=("any", "inter"), default="any",
                   help="keep instances whose straight-line motion has any contact (default, the "
                        "paper's criterion) or an arm-arm contact ('inter')")
    p.add_argument("--joint-range", choices=("paper", "full"), default="paper",
                   help="draw starts and goals with every joint in [-pi, pi] and shoulder_lift in "
                        "[-pi, 0] (paper, default) or over every joint's whole range (full)")
    p.add_argument("--draw-model", choices=("fine", "capsules"), default="fine",
                   help="judge the starts' and goals' clearance and the straight line's contact on "
                        "the validator's model (fine: capsules, and UR's convex pieces where the "
                        "capsules are closer; default) or on the capsules alone (the instances "
                        "of the tables before the fine model)")


def _generator_settings(args):
    from planner.scenarios import GeneratorSettings

    clearance = getattr(args, "clearance", None)
    extra = {}
    if clearance is not None:  # the instances' clearance; starts and goals keep 1 cm more
        extra = {"problem_clearance": clearance, "clearance": max(0.02, clearance + 0.01)}
    return GeneratorSettings(line_collision=args.line_collision, joint_range=args.joint_range,
                             model=args.draw_model, **extra)


def cmd_scenarios(args) -> int:
    from planner.scenarios import GenerationError, write_instances

    arm_model()  # a broken model file: one line, exit 2
    bar = ProgressBar()
    for name in args.scenario:
        out = args.out if len(args.scenario) == 1 else args.out / name
        try:
            paths = write_instances(
                name, args.count, out, seed=args.seed, settings=_generator_settings(args),
                on_instance=lambda done, total, _p, name=name: bar.update(
                    done, total, f"generating {name}"))
        except GenerationError as exc:
            bar.close()
            err(str(exc))
            return EXIT_ERROR
        except OSError as exc:
            bar.close()
            err(f"{out}: cannot write: {exc.strerror or exc}")
            return EXIT_ERROR
        print(f"{name}: wrote {len(paths)} problem(s) to {out}", flush=True)
    return EXIT_OK


def add_bench(subparsers) -> None:
    names = SCENARIO_NAMES
    p = subparsers.add_parser(
        "bench", help="run the paper's benchmark and print its table",
        description="Generate N instances per scenario (the same for every variant), plan them "
                    "with every variant and report SR, PT, PL, PL/straight-line, iterations and "
                    "#CL. Writes table.md, results.csv, results.json, instances.jsonl and the "
                    "instances (instances/<scenario>/*.toml) into --out.")
    p.add_argument("--scenarios", type=csv_list(names + LARGER_SCENARIO_NAMES, "scenario", names),
                   default=list(names),
                   help=f"comma-separated scenarios (default: all: {','.join(names)}; also the larger "
                        f"rings {', '.join(LARGER_SCENARIO_NAMES)}: 6 and 8 arms)")
    p.add_argument("--count", "-n", type=positive_int, default=250,
                   help="instances per scenario (default 250, the paper's)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--variants", type=csv_list(VARIANT_NAMES, "variant"), default=None,
                   help="benchmark the pure ILQ game's variants (the paper's ablations) instead "
                        f"of planners: comma-separated from {','.join(VARIANT_NAMES)} or 'all'")
    p.add_argument("--planners", type=csv_list(PLANNER_NAMES, "planner"), default=None,
                   help="planners to compare (the paper's Table I; default: strategy): "
                        f"comma-separated from {','.join(PLANNER_NAMES)} or 'all'; every planner "
                        "runs on the same instances with the same --time-limit and is judged by "
                        "the same validator. Also writes baselines.md, routes.md (the share of "
                        "plans from each route), instances.csv and baselines.png")
    p.add_argument("--rrtstar-time", type=positive_float, default=5.0, metavar="SECONDS",
                   help="RRT* planning time (anytime; the paper used 15 s; default 5)")
    p.add_argument("--out", "-o", type=Path, default=Path("bench-out"),
                   help="output directory (default bench-out/)")
    p.add_argument("--save-plans", action="store_true",
                   help="also write every plan to <out>/plans/<scenario>/<planner or variant>/<name>.json")
    add_planner_arguments(p, variant=False)
    add_shorten_argument(p)
    _add_generator_arguments(p)
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from planner import bench
    from planner.scenarios import GenerationError, generate, write_problems

    from ..recording.machine import machine_info

    arm_model()  # a broken model file: one line, exit 2
    out: Path = args.out
    if out.exists() and not out.is_dir():
        err(f"{out}: exists and is not a directory")
        return EXIT_BAD_INPUT
    _, overrides = planner_options(argparse.Namespace(
        variant="full", max_iterations=args.max_iterations, time_limit=args.time_limit))
    bar = ProgressBar()
    started = time.perf_counter()

    # 1. Instances: generated once, shared by every variant, kept next to the results.
    instances = {}
    for name in args.scenarios:
        try:
            problems = generate(name, args.count, seed=args.seed,
                                settings=_generator_settings(args),
                                on_instance=lambda d, t, _p, name=name: bar.update(
                                    d, t, f"generating {name}"))
        except GenerationError as exc:
            bar.close()
            err(str(exc))
            return EXIT_ERROR
        write_problems(problems, out / "instances" / name)
        instances[name] = problems

    # 2. Plan, streaming every instance's result to instances.jsonl.
    counts: dict[tuple[str, str], list[int]] = {}

    def on_result(scenario, variant, index, total, plan):
        if args.save_plans and plan is not None:  # for tools/mesh_check.py and later looks
            plan.save(out / "plans" / scenario / variant / f"{plan.problem}.json")
        c = counts.setdefault((scenario, variant), [0, 0])
        c[0] += 1
        c[1] += int(plan is not None and plan.success)
        bar.update(index + 1, total, f"{scenario} {variant} SR {100.0 * c[1] / c[0]:.1f}%")

    out.mkdir(parents=True, exist_ok=True)
    planners = getattr(args, "planners", None)
    if not planners and not args.variants:
        planners = ["strategy"]  # the default planner
    with (out / "instances.jsonl").open("w") as jsonl:
        if planners:
            planner_settings = {"time_limit": args.time_limit or 120.0,
                                "rrtstar_time": args.rrtstar_time}
            if args.max_iterations is not None:
                planner_settings["max_iterations"] = args.max_iterations
            if args.no_shorten:
                planner_settings["shorten"] = False
            results = bench.run_planners(instances, planners, planner_settings,
                                         on_result=on_result,
                                         on_record=lambda r: bench.append_jsonl(r, jsonl))
        else:
            results = bench.run_benchmark(
                instances, args.variants, overrides, on_result=on_result,
                on_record=lambda r: bench.append_jsonl(r, jsonl))
    bar.close()

    # 3. The table.
    rows = bench.summarize(results)
    table = bench.format_markdown(rows)
    info = machine_info()
    info["wall_time_s"] = round(time.perf_counter() - started, 1)
    settings = {"scenarios": args.scenarios, "variants": args.variants, "count": args.count,
                "seed": args.seed, "line_collision": args.line_collision,
                "joint_range": args.joint_range, "draw_model": args.draw_model, **overrides}
    if planners:
        settings.update(planners=planners, variants=None, rrtstar_time=args.rrtstar_time,
                        time_limit=args.time_limit or 120.0, shorten=not args.no_shorten)
    header = (f"ilqarm bench: {args.count} instance(s) per scenario, seed {args.seed}, "
              f"{info['date']}, {info['cpu']} ({info['cpu_count']} CPUs), "
              f"commit {info.get('commit', '?')}{' (dirty)' if info.get('dirty') else ''}\n\n")
    legend = ("\nSR: success rate. #CL: final trajectories not collision-free (#SCL: of them, "
              "with a self-collision contact). PT: planning "
              "time, mean and median over successes, median over all. PL: path length (rad, "
              "all arms) over successes. PL/SL: mean ratio of path length to the straight-line "
              "joint distance. iters: mean iterations.\n")
    written = "table.md, results.csv, results.json, instances.jsonl"
    if planners:
        from planner.baselines import report

        baseline = report.format_baseline_table(rows)
        routes = bench.format_routes(rows)
        print(baseline, flush=True)
        print(routes, flush=True)
        (out / "routes.md").write_text(
            header + routes + "\nShare (%) of instances solved by each route (Plan.route; "
            "unsolved: not solved).\n")
        (out / "baselines.md").write_text(
            header + baseline + "\nSR: success rate (judged by the shared validator). PT: mean "
            "planning time over successes. PL: mean joint-space path length (rad, all arms) over "
            f"successes. Time limit {settings['time_limit']:g} s for every planner; RRT* plans for "
            f"{args.rrtstar_time:g} s.\n")
        report.write_instances_csv(results, out / "instances.csv")
        report.plot_sr_pt(rows, out / "baselines.png",
                          title=f"{args.count} INSTANCES PER SCENARIO, SEED {args.seed}")
        written += ", baselines.md, routes.md, instances.csv, baselines.png"
    print(table, end="", flush=True)
    (out / "table.md").write_text(header + table + legend)
    bench.write_csv(rows, out / "results.csv")
    bench.write_json({"settings": settings, "machine": info, "rows": rows}, out / "results.json")
    print(f"results in {out}/ ({written})", file=sys.stderr, flush=True)
    return EXIT_OK
