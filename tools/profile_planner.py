"""Where a plan's time goes: the pure ILQ game on generated benchmark instances, with timers
around its parts (set-up, cost values, LQ solves, rollouts, validation; the rest is the
quadratization and the solver's own work). The table "Where the time goes" in BENCHMARKS.md.

    python tools/profile_planner.py [SCENARIO] [COUNT]     # default ring2 250 (seed 0)
"""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner import solver as S  # noqa: E402
from planner.scenarios import generate  # noqa: E402

totals: collections.Counter = collections.Counter()
calls: collections.Counter = collections.Counter()


def timed(owner, name: str, label: str, into: collections.Counter = totals,
          counts: collections.Counter = calls, before=None) -> None:
    """Replace owner.name by a wrapper that adds its wall time to into[label] and its calls to
    counts[label]; ``before``, when given, maps the call's positional arguments first."""
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        if before is not None:
            args = before(*args)
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            into[label] += time.perf_counter() - start
            counts[label] += 1

    setattr(owner, name, wrapper)


def main() -> None:
    scenario = sys.argv[1] if len(sys.argv) > 1 else "ring2"
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 250
    problems = generate(scenario, count, seed=0)
    timed(S.ILQGameSolver, "__init__", "set-up")
    timed(S.GameCost, "evaluate", "cost values")
    timed(S, "solve_lq_game", "LQ solve")
    timed(S, "_rollout", "rollouts")
    timed(S.ILQGameSolver, "_validate", "validation")
    S.plan(problems[0])  # compile / load the kernels outside the figures
    totals.clear()
    calls.clear()
    start = time.perf_counter()
    for problem in problems:
        S.plan(problem)
    per_plan = (time.perf_counter() - start) / len(problems) * 1e3
    print(f"{scenario}: {len(problems)} plans, {per_plan:.2f} ms per plan (mean)")
    for label, seconds in totals.items():
        print(f"  {label:12s} {seconds / len(problems) * 1e3:6.2f} ms per plan "
              f"({calls[label] / len(problems):.1f} calls x {seconds / calls[label] * 1e3:.3f} ms)")
    rest = per_plan - sum(totals.values()) / len(problems) * 1e3
    print(f"  {'the rest':12s} {rest:6.2f} ms per plan")


if __name__ == "__main__":
    main()
