"""Helpers shared by the tests that drive real processes: waiting for a condition with a bound,
ending the subprocesses they start (adapter nodes, services, runs)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path


def end_process(proc: subprocess.Popen, timeout: float = 5.0, resume: bool = False) -> None:
    """SIGTERM ``proc`` (first SIGCONT if ``resume``: a test may have stopped it), wait up to
    ``timeout`` s, then SIGKILL. No-op if it already exited."""
    if proc.poll() is not None:
        return
    if resume:
        try:
            os.kill(proc.pid, signal.SIGCONT)
        except ProcessLookupError:
            return
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def wait_for(predicate, timeout: float, what: str):
    """Poll ``predicate`` every 2 ms until it returns something truthy (returned) or ``timeout``
    s have passed (AssertionError naming ``what``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def rrd_rows(path: Path) -> dict[str, dict]:
    """entity -> {"rows": temporal rows, "static": static rows, "timelines": {name: [values]},
    "columns": set of component columns}, read back with rerun.chunk.RrdReader."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, dict] = defaultdict(lambda: {"rows": 0, "static": 0, "timelines": defaultdict(list),
                                                "columns": set()})
    for chunk in RrdReader(path).stream().to_chunks():
        e = out[chunk.entity_path]
        batch = chunk.to_record_batch()
        e["columns"] |= set(batch.schema.names)
        if chunk.is_static:
            e["static"] += chunk.num_rows
            continue
        e["rows"] += chunk.num_rows
        for name in chunk.timeline_names:
            col = batch.column(name)  # sequence: int64; duration / timestamp: int64 ns
            e["timelines"][name] += col.cast(pa.int64()).to_pylist()
    return out
