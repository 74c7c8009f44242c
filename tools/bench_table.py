"""Print the benchmark table (Markdown) from one or more per-instance JSONL files of `ilqarm bench`.

    python tools/bench_table.py bench-out/instances.jsonl [more.jsonl ...]

Rows are (scenario, variant) groups, in the order they first appear; groups that are still
incomplete (a benchmark that was stopped) are marked with their instance count N.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner.bench import InstanceResult, format_markdown, summarize  # noqa: E402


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
    results = [r for path in sys.argv[1:] for r in load(path)]
    print(format_markdown(summarize(results)), end="")
