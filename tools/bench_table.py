"""Print the benchmark table (Markdown) from one or more per-instance JSONL files of `ilqarm bench`.

    python tools/bench_table.py bench-out/instances.jsonl [more.jsonl ...]
    python tools/bench_table.py --planners a.jsonl b.jsonl   # also the planner and route tables

Rows are (scenario, variant) groups, in the order they first appear; groups that are still
incomplete (a benchmark that was stopped) are marked with their instance count N.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner.bench import InstanceResult, format_markdown, format_routes, summarize  # noqa: E402


def load(path: str) -> list[InstanceResult]:
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            raw = json.loads(line)
            raw = {k: (float("nan") if v is None and k in ("pl_ratio", "min_distance") else v)
                   for k, v in raw.items()}
            out.append(InstanceResult(**{k: raw[k] for k in InstanceResult.__dataclass_fields__ if k in raw}))
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    planners = "--planners" in args
    results = [r for path in args if path != "--planners" for r in load(path)]
    rows = summarize(results)
    print(format_markdown(rows), end="")
    if planners:
        from planner.baselines.report import format_baseline_table

        print("\n" + format_baseline_table(rows) + "\n" + format_routes(rows), end="")
