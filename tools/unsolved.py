"""What a benchmark left unsolved: re-plan it with more time, and try to prove it infeasible.

Reads a bench's ``instances.jsonl`` (``ilqarm bench --planners ...``), takes every instance
that no planner in it solved, regenerates it from its scenario, index and seed, and

* ``--replan PLANNERS --time-limit S``: plans it again (judged as in the bench), one JSON
  record per instance and planner, like the bench's;
* ``--certify``: runs ``planner.feasibility.certify_problem`` (a proof that some arm cannot
  reach its goal; see that module), one record per instance.

    python tools/unsolved.py out/instances.jsonl --certify --out certificates.jsonl
    python tools/unsolved.py out/instances.jsonl --replan strategy --time-limit 120 --out replan.jsonl
    python tools/unsolved.py out/instances.jsonl --planner strategy --skip-proven certificates.jsonl \
        --replan strategy --shard 1/2 --out replan-1.jsonl      # and --shard 2/2 beside it

``tools/bench_table.py --certificates`` adds the certified instances to the bench's table.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner import bench  # noqa: E402
from planner.feasibility import CertificateSettings, certify_problem  # noqa: E402
from planner.problem import load_problem  # noqa: E402
from planner.scenarios import generate_instance  # noqa: E402


def read_jsonl(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def unsolved(records: list[dict], planner: str | None = None) -> list[tuple[str, int]]:
    """(scenario, index) of the instances no planner solved (``planner``: that planner did
    not solve), in file order."""
    solved, seen = set(), []
    for r in records:
        if planner is not None and r.get("variant") != planner:
            continue
        key = (r["scenario"], int(r["index"]))
        if key not in seen:
            seen.append(key)
        if r["success"]:
            solved.add(key)
    return [k for k in seen if k not in solved]


def proven_infeasible(paths: list[Path]) -> set[tuple[str, int]]:
    """(scenario, index) of the instances certified infeasible in ``--certify`` outputs."""
    return {(r["scenario"], int(r["index"])) for p in paths for r in read_jsonl(p)
            if r.get("kind") == "certificate" and r.get("infeasible")}


def shard(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N) with 1 <= K <= N: this process takes every N-th instance from the K-th."""
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not K/N: {text!r}") from None
    if not 1 <= k <= n:
        raise argparse.ArgumentTypeError(f"need 1 <= K <= N, got {text}")
    return k, n


def instance(results: Path, scenario: str, index: int, seed: int):
    """The instance the bench ran: its file beside the results (``ilqarm bench`` writes
    ``instances/<scenario>/<name>.toml``), else generated again from the scenario and seed."""
    path = Path(results).parent / "instances" / scenario / f"{scenario}-{index:04d}.toml"
    if path.is_file():
        return load_problem(path)
    return generate_instance(scenario, index, seed=seed)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="a bench's instances.jsonl (or .jsonl.gz)")
    ap.add_argument("--scenarios", default=None, help="comma-separated: only these scenarios")
    ap.add_argument("--seed", type=int, default=0, help="the bench's --seed (default 0)")
    ap.add_argument("--certify", action="store_true", help="try to prove each one infeasible")
    ap.add_argument("--cells", type=int, default=256, help="certificate cubes per 2 pi (default 256)")
    ap.add_argument("--replan", default=None, help="comma-separated planners to run again")
    ap.add_argument("--time-limit", type=float, default=120.0, help="for --replan (s, default 120)")
    ap.add_argument("--planner", default=None,
                    help="take the instances this planner did not solve (default: no planner did)")
    ap.add_argument("--skip-proven", type=Path, action="append", default=[], metavar="CERTS",
                    help="leave out the instances proven infeasible in this --certify output "
                         "(repeatable)")
    ap.add_argument("--shard", type=shard, default=(1, 1), metavar="K/N",
                    help="take every N-th instance from the K-th (to split the work between "
                         "processes)")
    ap.add_argument("--out", type=Path, required=True, help="JSON lines written here")
    args = ap.parse_args(argv)
    if not args.certify and not args.replan:
        ap.error("nothing to do: give --certify and/or --replan")
    todo = unsolved(read_jsonl(args.results), args.planner)
    if args.scenarios:
        keep = set(args.scenarios.split(","))
        todo = [k for k in todo if k[0] in keep]
    proven = proven_infeasible(args.skip_proven)
    todo = [k for k in todo if k not in proven]
    k, n = args.shard
    todo = todo[k - 1::n]
    print(f"{len(todo)} unsolved instances", flush=True)
    settings = CertificateSettings(cells=args.cells)
    planners = args.replan.split(",") if args.replan else []
    with args.out.open("w") as out:
        for n, (scenario, index) in enumerate(todo, 1):
            problem = instance(args.results, scenario, index, args.seed)
            if args.certify:
                t0 = time.perf_counter()
                certs = certify_problem(problem, settings)
                record = {"scenario": scenario, "index": index, "problem": problem.name,
                          "kind": "certificate", "infeasible": any(c.infeasible for c in certs),
                          "arms": [c.to_dict() for c in certs],
                          "seconds": round(time.perf_counter() - t0, 2)}
                out.write(json.dumps(record) + "\n")
                out.flush()
                print(f"[{n}/{len(todo)}] {problem.name} certificate: "
                      f"{'infeasible' if record['infeasible'] else 'not proven'} "
                      f"({record['seconds']:.1f} s)", flush=True)
            if planners:
                results = []
                for name in planners:
                    results += bench.run_planners({scenario: [problem]}, [name],
                                                  {"time_limit": args.time_limit})
                for res in results:
                    res.index = index
                    out.write(json.dumps(res.to_dict()) + "\n")
                    out.flush()
                    print(f"[{n}/{len(todo)}] {problem.name} {res.variant}: "
                          f"{'solved' if res.success else 'unsolved'} in "
                          f"{res.planning_time_s:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
