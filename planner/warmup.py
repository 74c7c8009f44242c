"""Compile the planner's numba kernels once, ahead of the first plan, and know whether that is done.

Every kernel is ``@kernel(signature)`` (planner/compiled.py): numba compiles it on its first call
and caches the machine code per function (``planner/__pycache__``, or ``$NUMBA_CACHE_DIR``), so
a cold cache costs the first plan several seconds of compiling. ``warm_up`` compiles every
kernel for its recorded signature (or loads it from the cache), split over worker processes
(numba writes one cache file per function, so two processes compile two kernels at once), and
writes a marker next to the cache; ``is_warm`` reads that marker back (a file read and a few
stats: no numba compile, no cache load).

The marker holds what the cache's validity depends on: numba's and Python's versions, the host
CPU, the sources of the kernel modules (hash, and numba's own stamp: modification time and
size) and of the modules they take constants and options from (``DEPENDENCIES``). numba checks
only the kernel's own file: when a dependency changed since the marker was written, ``warm_up``
drops the kernels' cache indexes first, so that nothing stale is loaded.

    python -m planner.warmup            # compile (2 processes), print the time per worker
    python -m planner.warmup --check    # exit 0 when warm, 1 when not
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .compiled import DISPATCHERS, KERNELS, Kernel

KERNEL_MODULES = ("planner.kinematics", "planner.geometry", "planner.collision", "planner.kernels",
                  "planner.validate", "planner.feasibility")
DEPENDENCIES = ("compiled.py", "robot.py")  # constants (DOF) and kernel options, in planner/
MARKER = "ilqarm-warmup.json"
WORKERS = 2
# Cold compile seconds per kernel on the 2-vCPU benchmark machine (BENCHMARKS.md, issue 17):
# what the split over workers balances, and what the expected time says. Unlisted: 0.5 s.
COSTS = {
    "planner.kernels.double_integrator_riccati": 4.8,  # with _riccati_step, lu_solve_inplace
    "planner.geometry.capsule_pairs": 1.8,  # with capsule_distance, segment_closest
    "planner.kernels.add_joint_terms": 1.1,
    "planner.feasibility._reachable": 0.8,
    "planner.validate._levers": 0.75,
    "planner.kernels.double_integrator_rollout": 0.6,
    "planner.feasibility._axis_distances": 0.6,
    "planner.kernels.add_pair_penalties": 0.55,
    "planner.kinematics._chain": 0.45,
    "planner.kinematics._point_rates_at": 0.3,
    "planner.collision._capsule_world_kernel": 0.4,
    "planner.geometry._capsule_capsule_batch": 0.3,
    "planner.geometry._closest_batch": 0.2,
    "planner.geometry.floor_and_static": 0.3,
}
# A worker's imports and numba's first compile in a process, and loading the other worker's
# kernels at the end. Measured total on that machine: 9-10 s quiet, 13-16 s when its host is busy.
STARTUP_S = 2.5
# Kernels that call the same compiled helpers go to one worker (else both would compile them).
_UNITS = {"planner.geometry.capsule_pairs": "geometry", "planner.geometry._capsule_capsule_batch": "geometry",
          "planner.geometry._closest_batch": "geometry"}


def kernels() -> list[Kernel]:
    """Every kernel with a recorded signature (importing the modules that define them)."""
    for name in KERNEL_MODULES:
        importlib.import_module(name)
    return list(KERNELS)


def _package_dir() -> Path:
    return Path(__file__).resolve().parent


def cache_dir() -> Path:
    """Where numba caches the planner's kernels (all of them: one package directory)."""
    kernels()
    return Path(KERNELS[0].dispatcher.stats.cache_path)


def _file_stamp(path: Path) -> dict:
    st = path.stat()
    return {"sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "mtime": st.st_mtime,
            "size": st.st_size}


def stamp() -> dict:
    """What the compiled cache depends on (the marker's content, without the timings)."""
    import llvmlite.binding as llvm
    import numba

    pkg = _package_dir()
    files = [f"{m.rsplit('.', 1)[1]}.py" for m in KERNEL_MODULES] + list(DEPENDENCIES)
    return {"numba": numba.__version__, "python": sys.version, "cpu": llvm.get_host_cpu_name(),
            "package": str(pkg), "sources": {f: _file_stamp(pkg / f) for f in files}}


def _read_marker(directory: Path) -> dict | None:
    try:
        return json.loads((directory / MARKER).read_text())
    except (OSError, ValueError):
        return None


def _index_files_exist() -> bool:
    try:
        return all(os.path.exists(k.dispatcher._cache._cache_file._index_path) for k in KERNELS)
    except AttributeError:  # another numba's internals: rely on the marker alone
        return True


def is_warm() -> bool:
    """Has ``warm_up`` compiled every kernel for the current sources, numba and CPU?"""
    directory = cache_dir()
    marker = _read_marker(directory)
    return (marker is not None and marker.get("stamp") == stamp()
            and sorted(marker.get("kernels", [])) == sorted(k.name for k in KERNELS)
            and _index_files_exist())


def expected_seconds(workers: int = WORKERS) -> float:
    """The cold warm-up's expected wall time (the slowest worker's share)."""
    return STARTUP_S + max(sum(COSTS.get(k, 0.5) for k in share)
                           for share in _split([k.name for k in kernels()], workers))


def _split(names: list[str], workers: int) -> list[list[str]]:
    """Kernels per worker, longest units first onto the least loaded worker."""
    units: dict[str, list[str]] = {}
    for name in names:
        units.setdefault(_UNITS.get(name, name), []).append(name)
    order = sorted(units.values(), key=lambda u: -sum(COSTS.get(k, 0.5) for k in u))
    shares: list[list[str]] = [[] for _ in range(max(1, workers))]
    for unit in order:
        min(shares, key=lambda s: sum(COSTS.get(k, 0.5) for k in s)).extend(unit)
    return [s for s in shares if s]


def compile_kernels(names: list[str] | None = None) -> dict[str, float]:
    """Compile (or load from the cache) the named kernels (all: None) in this process; seconds
    per kernel."""
    seconds = {}
    for k in kernels():
        if names is None or k.name in names:
            started = time.perf_counter()
            k.dispatcher.compile(k.args)
            seconds[k.name] = time.perf_counter() - started
    return seconds


@dataclass
class WarmupReport:
    seconds: float  # wall time
    was_warm: bool  # the marker matched before (nothing to compile)
    workers: int
    kernel_seconds: dict[str, float] = field(default_factory=dict)  # per kernel, in its process
    worker_seconds: list[float] = field(default_factory=list)  # per worker process, wall
    flushed: bool = False  # stale indexes dropped (a dependency changed since the marker)


def _dependencies_changed(marker: dict | None, current: dict) -> bool:
    if marker is None:
        return False
    old = marker.get("stamp", {}).get("sources", {})
    return any(old.get(f, {}).get("sha256") != current["sources"][f]["sha256"] for f in DEPENDENCIES)


def _start_worker(names: list[str]) -> subprocess.Popen:
    env = dict(os.environ)
    root = str(_package_dir().parent)  # the same planner package, whatever the caller's sys.path
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return subprocess.Popen([sys.executable, "-m", "planner.warmup", "--worker", ",".join(names)],
                            env=env, stdout=subprocess.PIPE, text=True)


def warm_up(workers: int = WORKERS) -> WarmupReport:
    """Compile every kernel (``workers`` processes: this one and workers - 1 others) and write the
    marker. On a warm cache this only checks (milliseconds)."""
    started = time.perf_counter()
    if is_warm():
        return WarmupReport(time.perf_counter() - started, True, 0)
    directory, current = cache_dir(), stamp()
    flushed = _dependencies_changed(_read_marker(directory), current)
    if flushed:
        for dispatcher in DISPATCHERS:
            dispatcher._cache.flush()
    shares = _split([k.name for k in KERNELS], workers)
    procs = [_start_worker(share) for share in shares[1:]]
    report = WarmupReport(0.0, False, len(shares), flushed=flushed)
    report.kernel_seconds.update(compile_kernels(shares[0]))
    report.worker_seconds.append(time.perf_counter() - started)
    for proc in procs:
        out, _ = proc.communicate()
        try:
            done = json.loads(out.strip().splitlines()[-1]) if proc.returncode == 0 else {}
        except (ValueError, IndexError):
            done = {}
        report.kernel_seconds.update(done.get("kernels", {}))
        report.worker_seconds.append(time.perf_counter() - started)
    # load what the workers compiled (and compile what a failed worker did not)
    for name, s in compile_kernels([k.name for k in KERNELS if k.name not in shares[0]]).items():
        report.kernel_seconds.setdefault(name, s)
    report.seconds = time.perf_counter() - started
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f"{MARKER}.{os.getpid()}"
    tmp.write_text(json.dumps({"stamp": current, "kernels": [k.name for k in KERNELS],
                               "seconds": report.seconds, "workers": report.workers}, indent=1))
    os.replace(tmp, directory / MARKER)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m planner.warmup", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 0 when warm, 1 when not")
    parser.add_argument("--workers", type=int, default=WORKERS)
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # internal: compile these kernels
    args = parser.parse_args(argv)
    if args.worker is not None:
        started = time.perf_counter()
        done = compile_kernels(args.worker.split(","))
        print(json.dumps({"kernels": done, "seconds": time.perf_counter() - started}), flush=True)
        return 0
    if args.check:
        warm = is_warm()
        print("warm" if warm else "cold")
        return 0 if warm else 1
    report = warm_up(args.workers)
    if report.was_warm:
        print(f"the planner's kernels are compiled (cache {cache_dir()})")
    else:
        print(f"compiled {len(report.kernel_seconds)} kernels in {report.seconds:.1f} s "
              f"({report.workers} processes; cache {cache_dir()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
