"""Plan the same problem files with two checkouts of ilqarm, interleaved, and compare.

    git worktree add /tmp/old <commit>
    python tools/compare_checkouts.py /tmp/old . problems/*.toml --out compare.jsonl
    python tools/compare_checkouts.py /tmp/old . problems/ --planner ilq --time-limit 10
    python tools/compare_checkouts.py /tmp/old . inst/* --repeat 3   # fastest of 3 per checkout
    python tools/compare_checkouts.py /tmp/old . inst/cell --planner rrtconnect  # the baseline's kernels

Each checkout runs in its own long-lived worker process (its own code, its own compiled
kernels, warmed up on the first problem before timing starts); the problems are handed to the
two workers alternately, one at a time, so both see the same machine load. For each problem
and checkout: whether the problem loads (a model may refuse a start or goal the other accepts),
success, planning time, iterations, path length. Prints the paired per-problem ratio of
planning times (new / old) over the problems both solve, the medians and the success rates,
in all and per directory of problems (a scenario). With ``--repeat K`` each checkout plans each
problem K times, the two alternating, and its fastest time counts (the plans are deterministic:
the same plan every time; short noise on a shared machine hits single runs, rarely all K).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

WORKER = textwrap.dedent('''
    import json, sys, time
    sys.path.insert(0, sys.argv[1])
    from planner.problem import ProblemError, load_problem
    planner, time_limit = sys.argv[2], float(sys.argv[3])
    if planner == "ilq":
        from planner.solver import PlannerOptions, plan
        options = PlannerOptions(time_limit=time_limit)
    elif planner == "rrtconnect":  # the baseline (it shares the collision kernels)
        from planner.baselines import get_planner
        rrt = get_planner("rrtconnect")
        plan, options = (lambda problem, limit: rrt(problem, time_limit=limit)), time_limit
    else:
        from dataclasses import replace
        from planner.strategy import StrategyOptions, plan
        options = replace(StrategyOptions(), time_limit=time_limit)
    for line in sys.stdin:
        path = line.strip()
        try:
            problem = load_problem(path)
        except ProblemError as exc:
            print(json.dumps({"problem": path, "loaded": False, "error": str(exc)}), flush=True)
            continue
        t0 = time.perf_counter()
        result = plan(problem, options)
        print(json.dumps({"problem": path, "loaded": True, "success": bool(result.success),
                          "planning_time_s": time.perf_counter() - t0,
                          "iterations": int(result.iterations), "path_length": result.path_length(),
                          "route": str(result.route)}), flush=True)
''')


class Worker:
    def __init__(self, checkout: Path, planner: str, time_limit: float):
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(checkout.resolve()), planner,
                                      str(time_limit)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, cwd=checkout)

    def plan(self, path: Path) -> dict:
        self.proc.stdin.write(f"{path.resolve()}\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path, help="checkout A (e.g. a worktree of an older commit)")
    ap.add_argument("new", type=Path, help="checkout B")
    ap.add_argument("problems", nargs="+", type=Path, help="problem files or directories of them")
    ap.add_argument("--planner", choices=("strategy", "ilq", "rrtconnect"), default="strategy")
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--out", type=Path, help="per-problem results (JSON lines)")
    ap.add_argument("--repeat", type=int, default=1, help="plans per problem and checkout; the fastest counts")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    files = []
    for p in args.problems:
        files += sorted(p.glob("*.toml")) if p.is_dir() else [p]
    if not files:
        ap.error("no problem files")
    workers = {"old": Worker(args.old, args.planner, args.time_limit),
               "new": Worker(args.new, args.planner, args.time_limit)}
    for w in workers.values():  # warm-up: compile / load the kernels, not timed
        w.plan(files[0])
    rows = []
    out = args.out.open("w") if args.out else None
    for k, f in enumerate(files):
        order = ("old", "new") if k % 2 == 0 else ("new", "old")
        row = {"problem": str(f)}
        for _ in range(args.repeat):
            for name in order:
                result = workers[name].plan(f)
                kept = row.get(name)
                if kept is None or result.get("planning_time_s", 0.0) < kept.get("planning_time_s", 0.0):
                    row[name] = result
        rows.append(row)
        if out:
            out.write(json.dumps(row) + "\n")
            out.flush()
    for w in workers.values():
        w.close()
    both = [r for r in rows if r["old"].get("success") and r["new"].get("success")]
    for name in ("old", "new"):
        loaded = [r[name] for r in rows if r[name]["loaded"]]
        solved = [x for x in loaded if x["success"]]
        pt = [x["planning_time_s"] for x in solved]
        print(f"{name}: {len(loaded)}/{len(rows)} loaded, {len(solved)} solved "
              f"({100 * len(solved) / max(len(loaded), 1):.1f} % of loaded), median PT "
              f"{np.median(pt) * 1e3 if pt else float('nan'):.1f} ms")
    if both:
        ratio = np.array([r["new"]["planning_time_s"] / r["old"]["planning_time_s"] for r in both])
        old_pt = np.median([r["old"]["planning_time_s"] for r in both])
        new_pt = np.median([r["new"]["planning_time_s"] for r in both])
        print(f"both solve {len(both)}: median PT old {old_pt * 1e3:.1f} ms, new {new_pt * 1e3:.1f} ms; "
              f"paired ratio new/old median {np.median(ratio):.3f} (p25 {np.percentile(ratio, 25):.3f}, "
              f"p75 {np.percentile(ratio, 75):.3f})")
    print(scenario_table(rows))
    return 0


def scenario_table(rows: list[dict]) -> str:
    """Per directory of problems (a scenario), a markdown table: solved old / new, median and
    mean PT, the paired ratio (p25-p75), mean iterations and mean path length over the problems
    both solve."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(Path(r["problem"]).parent.name, []).append(r)
    lines = ["| problems | solved old / new | PT median old / new (ms) | PT mean old / new (ms) | "
             "paired ratio new / old (p25-p75) | iterations old / new | path length old / new (rad) |",
             "|---|---|---:|---:|---:|---|---|"]
    for name, rs in groups.items():
        solved = [sum(bool(r[k].get("success")) for r in rs) for k in ("old", "new")]
        both = [r for r in rs if r["old"].get("success") and r["new"].get("success")]
        if not both:
            lines.append(f"| {name} | {solved[0]} / {solved[1]} | - | - | - | - | - |")
            continue
        col = {k: {f: np.array([r[k][f] for r in both], float)
                   for f in ("planning_time_s", "iterations", "path_length")} for k in ("old", "new")}
        o, n = col["old"]["planning_time_s"] * 1e3, col["new"]["planning_time_s"] * 1e3
        ratio = n / o
        lo, hi = col["old"]["path_length"].mean(), col["new"]["path_length"].mean()
        lines.append(f"| {name} | {solved[0]} / {solved[1]} | {np.median(o):.1f} / {np.median(n):.1f} | "
                     f"{o.mean():.1f} / {n.mean():.1f} | {np.median(ratio):.2f} ({np.percentile(ratio, 25):.2f}-"
                     f"{np.percentile(ratio, 75):.2f}) | {col['old']['iterations'].mean():.1f} / "
                     f"{col['new']['iterations'].mean():.1f} | {lo:.2f} / {hi:.2f} ({(hi / lo - 1) * 100:+.1f} %) |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
