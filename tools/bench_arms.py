"""Planning time against the number of arms (issue 17): ring2, ring3, ring4 (the paper's) and
ring6, ring8 (``planner.scenarios.SCALING_SCENARIOS``: neighbours 0.85 m apart as in ring4).

Every instance is planned by the pure ILQ game (``--planner ilq``, default: its iterations are
the method's) or the strategy, with timers around the solver's parts: the LQ game's recursion,
the cost evaluations (collision distances and their derivatives), the rollouts, the final
validation. ``--compare`` plans each instance a second time, interleaved, with the recursion
that does not split the game by the arms in contact (``LQGame.coupled`` dropped: the dense
recursion above three arms, the compiled one over the whole state up to three): the before /
after of that change in one run. Prints a markdown table, writes it with the per-instance
results (results.jsonl) and a chart (arms.png: time per iteration, iterations, planning time
against the number of arms) into ``--out``.

    python tools/bench_arms.py --arms 2,3,4,6,8 --count 20 --compare --out bench-out/arms
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner import solver as S  # noqa: E402
from planner.baselines.report import plot_panels  # noqa: E402
from planner.scenarios import generate_instance  # noqa: E402
from planner.strategy import StrategyOptions  # noqa: E402
from planner.strategy import plan as strategy_plan  # noqa: E402
from tools.profile_planner import timed  # noqa: E402

PARTS = ("LQ recursion", "cost", "rollouts", "validation")
parts: collections.Counter = collections.Counter()
GROUPED = {"on": True}  # False: every LQ game solved without its arm groups


def _ungrouped(game):
    if not GROUPED["on"]:
        game.coupled = None
    return (game,)


def plan_one(problem, planner: str, time_limit: float, grouped: bool) -> dict:
    GROUPED["on"] = grouped
    parts.clear()
    start = time.perf_counter()
    if planner == "ilq":
        result = S.plan(problem, S.PlannerOptions(time_limit=time_limit))
    else:
        result = strategy_plan(problem, StrategyOptions(time_limit=time_limit))
    elapsed = time.perf_counter() - start
    return {"name": problem.name, "arms": problem.n_arms, "grouped": grouped, "success": bool(result.success),
            "iterations": int(result.iterations), "time_s": elapsed, "route": result.route,
            **{p: parts[p] for p in PARTS}}


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["success"]]
    its = [r for r in rows if r["iterations"] > 0]
    per_it = [r["time_s"] / r["iterations"] * 1e3 for r in its]
    out = {"N": len(rows), "SR": 100.0 * len(ok) / max(1, len(rows)),
           "PT_median_ms": float(np.median([r["time_s"] for r in ok]) * 1e3) if ok else None,
           "iterations": float(np.median([r["iterations"] for r in rows])) if rows else None,
           "ms_per_iteration": float(np.median(per_it)) if per_it else None}
    total_it = sum(r["iterations"] for r in its)
    for p in PARTS:  # per iteration, over all instances
        out[p] = sum(r[p] for r in its) / max(1, total_it) * 1e3
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", default="2,3,4,6,8", help="ring sizes (default 2,3,4,6,8)")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planner", choices=("ilq", "strategy"), default="ilq")
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--compare", action="store_true", help="also without the arm groups, interleaved")
    ap.add_argument("--out", type=Path, default=Path("bench-out/arms"))
    args = ap.parse_args(argv)
    sizes = [int(a) for a in args.arms.split(",")]
    calls: collections.Counter = collections.Counter()
    timed(S, "solve_lq_game", "LQ recursion", parts, calls, before=_ungrouped)
    timed(S.GameCost, "evaluate", "cost", parts, calls)
    timed(S, "_rollout", "rollouts", parts, calls)
    timed(S.ILQGameSolver, "_validate", "validation", parts, calls)
    modes = (True, False) if args.compare else (True,)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[tuple[int, bool], list[dict]] = {(n, g): [] for n in sizes for g in modes}
    with open(args.out / "results.jsonl", "w") as fh:
        for n in sizes:
            problems = [generate_instance(f"ring{n}", i, args.seed) for i in range(args.count)]
            plan_one(problems[0], args.planner, args.time_limit, True)  # kernels loaded, not timed
            for problem in problems:
                for grouped in modes:
                    row = plan_one(problem, args.planner, args.time_limit, grouped)
                    results[(n, grouped)].append(row)
                    fh.write(json.dumps(row) + "\n")
                    print(f"{problem.name} {'groups' if grouped else 'whole '} {row['success']!s:5} "
                          f"{row['iterations']:4d} it {row['time_s'] * 1e3:8.1f} ms "
                          f"(LQ {row['LQ recursion'] * 1e3:7.1f}, cost {row['cost'] * 1e3:7.1f})", flush=True)
    lines = [f"planner `{args.planner}`, {args.count} instances per ring (seed {args.seed}), "
             f"time limit {args.time_limit:g} s; per iteration: medians over the instances "
             f"(ms/it) and totals over all iterations (the parts)", "",
             "| arms | recursion | SR % | PT median ms | iterations (median) | ms / iteration | "
             + " | ".join(f"{p} ms/it" for p in PARTS) + " |",
             "|---:|---|---:|---:|---:|---:|" + "---:|" * len(PARTS)]
    sums = {}
    for n in sizes:
        for grouped in modes:
            s = sums[(n, grouped)] = summary(results[(n, grouped)])
            fmt = lambda v, d=1: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
            lines.append(f"| {n} | {'by arm groups' if grouped else 'whole state'} | {s['SR']:.0f} | "
                         f"{fmt(s['PT_median_ms'])} | {fmt(s['iterations'], 0)} | {fmt(s['ms_per_iteration'], 2)} | "
                         + " | ".join(fmt(s[p], 2) for p in PARTS) + " |")
        if args.compare:
            pairs = [(a, b) for a, b in zip(results[(n, True)], results[(n, False)])
                     if a["success"] and b["success"]]
            ratio = np.median([a["time_s"] / b["time_s"] for a, b in pairs]) if pairs else float("nan")
            lq = (np.median([a["LQ recursion"] / max(1e-9, b["LQ recursion"]) for a, b in pairs])
                  if pairs else float("nan"))
            lines.append(f"| {n} | paired ratio groups / whole | | {ratio:.2f} (PT) | | | {lq:.2f} (LQ) | | | |")
    table = "\n".join(lines)
    print("\n" + table)
    (args.out / "table.md").write_text(table + "\n")
    groups = [f"{n} ARMS" for n in sizes]
    series = ["groups", "whole"] if args.compare else ["groups"]
    names = {"groups": "BY ARM GROUPS", "whole": "WHOLE STATE"}

    def values(key: str, scale: float = 1.0) -> dict:
        return {(f"{n} ARMS", "groups" if g else "whole"):
                (None if sums[(n, g)][key] is None else sums[(n, g)][key] * scale) for n in sizes for g in modes}
    plot_panels(args.out / "arms.png", groups, series,
                [("MS PER ITERATION (MEDIAN)", values("ms_per_iteration"), True),
                 ("ITERATIONS (MEDIAN)", values("iterations"), True),
                 ("PLANNING TIME (MS, MEDIAN)", values("PT_median_ms"), True)],
                title=f"ILQARM: PLANNING TIME AGAINST THE NUMBER OF ARMS ({args.planner.upper()})", names=names)
    print(f"wrote {args.out / 'table.md'}, {args.out / 'results.jsonl'}, {args.out / 'arms.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
