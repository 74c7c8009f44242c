"""Two compiled kernels timed side by side in several checkouts (issue 17, session 12).

    git worktree add /tmp/before 19f9502
    python tools/bench_kernels.py /tmp/before .

For each checkout, in its own process (its own code and numba cache):

* ``capsule_pairs``: 60 cell instances (seed 0) planned by the strategy, with the planner's
  calls to the pair kernel timed: us per call and ms per plan, and the median plan time;
* the Riccati recursion (``kernels.double_integrator_riccati``) on a synthetic two-arm game of
  45 steps (random positive-definite costs, seed 0), the arms coupled at every step and at
  none: us per step, fastest of 15 x 20 solves, the checkouts interleaved by round.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

PAIRS = textwrap.dedent('''
    import json, sys, time
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    from planner import collision
    from planner.scenarios import generate
    from planner.strategy import StrategyPlanner
    problems = generate("cell", 60, seed=0)
    for p in problems[:3]:
        StrategyPlanner(p).plan()
    kernel, spent = collision.capsule_pairs, [0.0, 0]
    def timed(*args):
        t = time.perf_counter()
        n = kernel(*args)
        spent[0] += time.perf_counter() - t
        spent[1] += 1
        return n
    collision.capsule_pairs = timed
    plans = []
    for p in problems:
        t = time.perf_counter()
        StrategyPlanner(p).plan()
        plans.append(time.perf_counter() - t)
    print(json.dumps({"us_per_call": spent[0] / spent[1] * 1e6, "ms_per_plan": spent[0] / 60 * 1e3,
                      "median_plan_ms": float(np.median(plans)) * 1e3}))
''')

RICCATI = textwrap.dedent('''
    import json, sys, time
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    from planner.kernels import double_integrator_riccati as riccati
    rng = np.random.default_rng(0)
    T, N, n = 45, 2, 24
    def spd(k):
        A = rng.normal(size=(k, k))
        return A @ A.T / k + np.eye(k)
    Q = np.stack([np.stack([spd(n) for _ in range(N)]) for _ in range(T + 1)])
    l = rng.normal(size=(T + 1, N, n))
    R, r = np.zeros((T, N, N, 6, 6)), np.zeros((T, N, N, 6))
    for i in range(N):
        R[:, i, i], r[:, i, i] = np.eye(6) * 0.1, rng.normal(size=(T, 6))
    out = {}
    for label, value in (("coupled", True), ("uncoupled", False)):
        coupled = np.full((T + 1, N, N), value)
        P, a = np.empty((T, N * 6, n)), np.empty((T, N * 6))
        Z, z = np.empty((N, n, n)), np.empty((N, n))
        riccati(0.1, Q, l, R, r, False, coupled, P, a, Z, z)
        t = time.perf_counter()
        for _ in range(20):
            riccati(0.1, Q, l, R, r, False, coupled, P, a, Z, z)
        out[label] = (time.perf_counter() - t) / 20 / T * 1e6
    print(json.dumps(out))
''')


def run(code: str, checkout: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", code, str(checkout.resolve())], capture_output=True,
                          text=True, check=True, cwd=checkout)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    checkouts = [Path(p) for p in (sys.argv[1:] or ["."])]
    for c in checkouts:
        pairs = run(PAIRS, c)
        print(f"{c}: capsule_pairs {pairs['us_per_call']:.1f} us per call, {pairs['ms_per_plan']:.2f} ms "
              f"per cell plan (mean); median cell plan {pairs['median_plan_ms']:.2f} ms")
    best: dict[Path, dict[str, float]] = {c: {} for c in checkouts}
    for _ in range(15):  # rounds, the checkouts interleaved: the same machine load for each
        for c in checkouts:
            for label, us in run(RICCATI, c).items():
                best[c][label] = min(best[c].get(label, float("inf")), us)
    for c in checkouts:
        print(f"{c}: Riccati step {best[c]['coupled']:.2f} us coupled, {best[c]['uncoupled']:.2f} us "
              "as two one-arm games (fastest of 15 rounds)")


if __name__ == "__main__":
    main()
