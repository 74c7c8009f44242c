"""What the fine model costs: loading the pieces, and refining the close entries of random states.

    python tools/fine_timing.py                 # 300 dual-cell configurations, entries < 2 cm
    python tools/fine_timing.py --configs 1000 --below 0.01

Prints the first load of the piece tables (JSON + coal hulls, in a fresh process) and the time
``planner.fine.refined`` takes for every entry the capsules put closer than ``--below`` in
``--configs`` random configurations of the default dual cell (joints uniform in [-pi, pi]).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner.collision import CellCollision  # noqa: E402
from planner.fine import refined  # noqa: E402
from planner.problem import ArmSpec, Problem  # noqa: E402
from planner.robot import DOF  # noqa: E402

LOAD = ("import time; import planner.fine as f; t = time.perf_counter(); f._arm_piece_table(); "
        "print(f'{(time.perf_counter() - t) * 1e3:.0f}')")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", type=int, default=300)
    ap.add_argument("--below", type=float, default=0.02, help="m: refine entries closer than this")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    load_ms = subprocess.run([sys.executable, "-c", LOAD], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
    print(f"piece tables, first load in a fresh process (after the imports): {load_ms} ms")
    bases = (np.array([-0.4, 0, 0, 0]), np.array([0.4, 0, 0, np.pi]))
    problem = Problem("timing", 0.1, 1.0, tuple(ArmSpec(f"a{k}", b, np.zeros(DOF), np.zeros(DOF))
                                                for k, b in enumerate(bases)))
    cell = CellCollision(problem)
    cell.fine.pieces  # noqa: B018 - loaded before timing
    q = np.random.default_rng(args.seed).uniform(-np.pi, np.pi, (args.configs, 2, DOF))
    dist = cell.evaluate(q, gradients=False)
    entries = sum(int((pd.d < args.below).sum()) for pd in dist.groups().values())
    t = time.perf_counter()
    refined(cell.fine, dist, q, args.below)
    elapsed = time.perf_counter() - t
    print(f"refined {entries} entries < {args.below * 1e3:g} mm in {args.configs} configurations: "
          f"{elapsed * 1e3:.0f} ms ({elapsed / max(entries, 1) * 1e6:.0f} us per entry)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
