"""Outcomes of a bench run split by how close its instances' starts and goals are on the capsules.

    ilqarm bench --count 50 --planners strategy,rrtconnect --time-limit 10 --out bench-out/
    python tools/tight_ends.py bench-out/                 # ends within 2 cm on the capsules or not
    python tools/tight_ends.py bench-out/ --within 0.012

For every planner of the run: how many instances whose start or goal the capsules put within
``--within`` (m) of contact it solved, and how many of the others (instances drawn on the
verdicts' model may have such ends: the pieces clear them by the generator's 2 cm).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner.collision import CellCollision  # noqa: E402
from planner.problem import load_problem  # noqa: E402
from planner.scenarios import min_distances  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bench", type=Path, help="an `ilqarm bench` output directory")
    ap.add_argument("--within", type=float, default=0.02, help="m on the capsules (default 0.02)")
    args = ap.parse_args(argv)
    tight: dict[str, bool] = {}
    counts: dict[tuple[str, bool], list[int]] = {}
    for line in (args.bench / "instances.jsonl").read_text().splitlines():
        row = json.loads(line)
        name = row["problem"]
        if name not in tight:
            problem = load_problem(args.bench / "instances" / row["scenario"] / f"{name}.toml")
            q = np.array([[a.start for a in problem.arms], [a.goal for a in problem.arms]])
            tight[name] = bool(min_distances(CellCollision(problem), q).min() < args.within)
        solved = counts.setdefault((row["variant"], tight[name]), [0, 0])
        solved[0] += bool(row["success"])
        solved[1] += 1
    print(f"| planner | ends within {args.within * 100:g} cm on the capsules: solved / instances | others |")
    print("|---|---:|---:|")
    for planner in dict.fromkeys(v for v, _ in counts):
        cells = [counts.get((planner, flag), [0, 0]) for flag in (True, False)]
        print(f"| {planner} | " + " | ".join(f"{s} / {n}" for s, n in cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
