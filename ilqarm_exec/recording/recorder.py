"""The recorder: ``RunRecorder`` records one run (plan and/or execution) into its run folder.

Producers never block: every ``on_*`` / ``record_*`` method appends a tuple to a bounded deque
(counting drops when it is full) and returns; the 500 Hz control loop's cost is one ``len``,
one ``append`` and two ``tobytes`` copies per command. The writer (``writer.WriterCore``) runs
in a thread for plans and in a writer process for executions (``writer_process``); closing
finishes the MCAP, writes summary.json and rebuilds run.rrd (``rerun_view``).
"""

from __future__ import annotations

import collections
import datetime as dt
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .messages import portable, problem_message, service_reply_message, service_request_message
from .reader import mcap_statistics
from .rerun_view import make_rrd
from .run_folders import MCAP_NAME, RRD_NAME, SUMMARY_NAME
from .scene import Scene, scene_from_problem
from .summary import write_summary
from .writer import WriterCore
from .writer_process import FRAME, WRITER_START_TIMEOUT, WriterPool, WriterProcess, write_all

FORWARD_PERIOD = 0.01  # s between the forwarder's batches
FORWARD_BATCH = 64  # items pickled per GIL hold (~0.1 ms); a backlog goes out in several writes


class RunRecorder:
    """Records one run (plan and/or execution) into ``run_dir``; see the module docstring.

    Producers (any thread; never block): ``record_problem``,
    ``on_iteration`` (the solver's callback), ``record_plan``, ``begin_execution``,
    ``end_execution``, ``record_service_request`` / ``record_service_reply`` (the remote-control
    service) and the executor's observer methods ``on_event``, ``on_command``, ``on_state``,
    ``on_check``. Each appends one tuple to a bounded deque (drops are counted).

    ``writer="thread"``: a writer thread in this process runs ``WriterCore`` (used for plans:
    nothing time-critical runs next to it). ``writer="process"`` (used for executions): a
    forwarder thread wakes every 10 ms, pickles what is queued and writes it to the stdin of
    a writer process (``WriterProcess``) that runs ``WriterCore``; the encoding then never
    holds this process's GIL (a preempted writer thread holding the GIL would stall the control
    loop), and a SIGKILLed executor leaves a writer that still finishes the MCAP. The writer
    process comes from ``pool`` (a ``WriterPool``: started ahead, so the constructor only waits
    for the run's MCAP to open) or is started by the constructor, which waits for it either way
    (``writer_start_s``). Use as a context manager or call ``close()``."""

    def __init__(self, run_dir: Path, name: str, kind: str, *, command: Sequence[str] | None = None,
                 queue_size: int = 200_000, flush_interval: float = 0.2,
                 chunk_size: int = 256 * 1024, tf_rate_hz: float = 50.0, rrd: bool = True,
                 fast_cdr: bool = True, writer: str = "thread", rt_priority: int = 0,
                 pool: WriterPool | None = None):
        if writer not in ("thread", "process"):
            raise ValueError(f"writer must be 'thread' or 'process', not {writer!r}")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.name, self.kind, self.writer_kind = name, kind, writer
        self.command = list(command) if command is not None else ["ilqarm", *sys.argv[1:]]
        self.mcap_path = self.run_dir / MCAP_NAME
        self.rrd_path = self.run_dir / RRD_NAME
        self.summary_path = self.run_dir / SUMMARY_NAME
        self.make_rrd = rrd
        self.flush_interval = float(flush_interval)
        self.created = dt.datetime.now(dt.UTC)
        self._wall_offset = time.time_ns() - time.monotonic_ns()
        self._t_open = time.monotonic_ns()
        self._queue: collections.deque = collections.deque()  # append / popleft are atomic
        self._capacity = int(queue_size)
        self.dropped = 0
        self.enqueued = 0
        self.max_depth = 0
        self._exec_active = False
        self._closed = False
        self._stop = threading.Event()
        self._stats: dict[str, Any] | None = None
        self._writer_error = ""
        self._rt_priority = int(rt_priority)
        self._writer_process: WriterProcess | None = None
        self.writer_start_s = 0.0  # how long the recorder waited for its writer process
        # a summary from the start, so that a killed run is still listed (outcome "running")
        write_summary(self.summary_path, {
            "name": name, "kind": kind, "outcome": "running",
            "created_utc": self.created.isoformat(timespec="seconds"), "command": self.command,
            "run_dir": str(self.run_dir), "paths": {"mcap": MCAP_NAME}, "recovered": False})
        config = {"mcap_path": str(self.mcap_path), "wall_offset": self._wall_offset,
                  "chunk_size": int(chunk_size), "flush_interval": self.flush_interval,
                  "tf_period_ns": int(1e9 / tf_rate_hz) if tf_rate_hz > 0 else 0,
                  "fast_cdr": bool(fast_cdr)}
        if writer == "thread":
            self._core = WriterCore(**config)
            self._proc = None
            target = self._run_thread
        else:
            # Wait for the writer process's ``ready`` (its MCAP is open, header on disk), so that
            # its start-up never overlaps what is being recorded; from a pool the writer has
            # usually started already and this takes a few ms.
            self._core = None
            t0 = time.monotonic()
            self._writer_process = pool.take() if pool is not None else WriterProcess()
            self._writer_error = self._writer_process.open(config, self.summary_path, WRITER_START_TIMEOUT)
            self.writer_start_s = time.monotonic() - t0
            if pool is not None and pool.refill:
                pool.prestart()  # the next run's writer starts now, at a low priority
            self._proc = self._writer_process.popen
            if self._writer_error:  # nothing can be recorded: every item counts as dropped
                self._writer_process.discard()
                self._closed = True
            target = self._run_forwarder
        self._thread = threading.Thread(target=target, name=f"ilqarm-recorder-{writer}", daemon=True)
        self._thread.start()

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id (None: a writer thread)."""
        return self._proc.pid if self._proc is not None else None

    # ---- producers (never block) --------------------------------------------------------------

    def _put(self, item: tuple) -> None:
        q = self._queue
        n = len(q)
        if n >= self._capacity or self._closed:
            self.dropped += 1
            return
        q.append(item)
        self.enqueued += 1
        if n >= self.max_depth:
            self.max_depth = n + 1

    def set_scene(self, scene: Scene) -> None:
        self._put(("scene", scene))

    def record_problem(self, problem, options=None, source: str = "problem") -> None:
        self.set_scene(scene_from_problem(problem))
        self._put(("problem", time.monotonic_ns(), problem_message(problem, options, source)))

    def on_iteration(self, rec) -> None:
        """The solver's ``on_iteration`` callback (IterationRecord; its arrays are copies)."""
        self._put(("iter", time.monotonic_ns(), rec))

    def record_plan(self, plan) -> None:
        self._put(("plan", time.monotonic_ns(), plan))

    def on_spliced_plan(self, plan) -> None:
        """A re-solved plan the executor has just spliced in (``/ilqarm/plan/spliced``, stamped
        with the execution time; the plan the execution started with stays ``/ilqarm/plan``)."""
        self._put(("spliced", time.monotonic_ns(), plan))

    def on_check(self, report) -> None:
        self._put(("check", time.monotonic_ns(), report))

    def record_service_request(self, request_id: str, service: str, key_expr: str, body: bytes) -> None:
        """A request to the remote-control service (``/ilqarm/service/request``)."""
        self._put(("srv_request", time.monotonic_ns(),
                   service_request_message(request_id, service, key_expr, body)))

    def record_service_reply(self, request_id: str, service: str, reply: dict[str, Any],
                             latency_s: float) -> None:
        """The service's reply to a request (``/ilqarm/service/reply``)."""
        self._put(("srv_reply", time.monotonic_ns(),
                   service_reply_message(request_id, service, reply, latency_s)))

    def begin_execution(self, arm_names: Sequence[str]) -> None:
        self._put(("exec_begin", time.monotonic_ns(), tuple(arm_names)))
        self._exec_active = True

    def end_execution(self, result) -> None:
        self._exec_active = False
        self._put(("exec_end", time.monotonic_ns(), result))

    # ExecutionObserver
    def on_event(self, event) -> None:
        self._put(("event", event.t_ns, event.kind, event.detail, event.arm))

    def on_command(self, t_ns: int, phase: str, q, qd, qdd) -> None:
        # bytes: a copy that pickles as a memcpy (the writer rebuilds the (N, 6) arrays)
        self._put(("cmd", t_ns, phase, q.tobytes(), qd.tobytes()))

    def on_clock(self, t_ns: int, plan_time_s: float, rate: float, target: float, scalings) -> None:
        self._put(("clock", t_ns, float(plan_time_s), float(rate), float(target),
                   tuple(float(x) for x in scalings)))

    def on_state(self, report, recv_ns: int) -> None:
        if self._exec_active:
            self._put(("state", recv_ns, report))

    # ---- writer thread / forwarder ------------------------------------------------------------

    def _run_thread(self) -> None:
        q, core = self._queue, self._core
        while True:
            while q:
                core.handle_safe(portable(q.popleft()))
                if core.flush_due() <= 0:
                    break
            core.maybe_flush()
            if self._stop.is_set() and not q:
                break
            if not q:
                time.sleep(0.004)

    def _run_forwarder(self) -> None:
        q, fd = self._queue, self._proc.stdin.fileno()
        if self._rt_priority > 0:
            # Next to a SCHED_FIFO control loop (priority above this one), this thread runs
            # SCHED_FIFO too, so that no other process preempts it while it holds the GIL the
            # loop may be waiting for (~50 us every 10 ms).
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._rt_priority))
            except (OSError, AttributeError):
                pass
        while True:
            stopping = self._stop.is_set()
            batch = []
            while q and len(batch) < FORWARD_BATCH:
                batch.append(portable(q.popleft()))
            if batch:
                data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                try:
                    write_all(fd, FRAME.pack(len(data)) + data)
                except OSError as exc:  # the writer process is gone: count the rest as dropped
                    self._writer_error = f"writer process: {exc}"
                    self.dropped += len(batch) + len(q)
                    q.clear()
                    self._closed = True
                    return
            elif stopping:
                return
            if not q:
                time.sleep(FORWARD_PERIOD)

    # ---- closing ------------------------------------------------------------------------------

    def close(self, outcome: str | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Drain the queue, finish the MCAP (summary section), write the .rrd and summary.json."""
        if self._stats is not None:
            return json.loads(self.summary_path.read_text()) if self.summary_path.exists() else {}
        self._stop.set()
        self._thread.join()
        self._closed = True
        if self._proc is None:
            stats = self._core.finish()
        else:
            stats = self._finish_process()
        self._stats = stats
        summary = self._summary(stats, outcome, extra, time.monotonic_ns())
        write_summary(self.summary_path, summary)  # before the .rrd: the MCAP part is final
        if self.make_rrd:
            summary["rrd"] = make_rrd(self.mcap_path, self.rrd_path)
            write_summary(self.summary_path, summary)
        return summary

    def _finish_process(self) -> dict[str, Any]:
        proc = self._proc
        if self._writer_error and self._writer_process.popen.stdout.closed:  # discarded at start
            counts = mcap_statistics(self.mcap_path)
            return {"counts": (counts or {}).get("channels", {}), "errors": [self._writer_error]}
        try:
            if not self._writer_error:
                write_all(proc.stdin.fileno(), FRAME.pack(0))  # 0: close
        except OSError as exc:
            self._writer_error = f"writer process: {exc}"
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            self._writer_error = "writer process did not finish within 60 s (killed)"
        try:
            return json.loads(out.decode().strip().splitlines()[-1])
        except (ValueError, IndexError):
            if not self._writer_error:
                self._writer_error = f"writer process exited {proc.returncode} without statistics"
            counts = mcap_statistics(self.mcap_path)
            return {"counts": (counts or {}).get("channels", {}), "errors": [self._writer_error]}

    def _summary(self, stats: dict[str, Any], outcome: str | None, extra: dict[str, Any] | None,
                 t_close: int) -> dict[str, Any]:
        plan_info = stats.get("plan_info") or {}
        result_info = stats.get("result_info") or {}
        exec_s = stats.get("execution_s")
        exec_bytes = stats.get("execution_bytes") or 0
        if outcome is None:
            outcome = result_info.get("outcome") or (
                ("solved" if plan_info.get("success") else "not solved") if plan_info else "unknown")
        counts = stats.get("counts", {})
        errors = list(stats.get("errors", []))
        if self._writer_error and self._writer_error not in errors:
            errors.append(self._writer_error)
        summary: dict[str, Any] = {
            "name": self.name, "kind": self.kind, "outcome": outcome,
            "created_utc": self.created.isoformat(timespec="seconds"),
            "command": self.command, "run_dir": str(self.run_dir),
            "paths": {"mcap": MCAP_NAME, "rrd": RRD_NAME if self.make_rrd else None,
                      "summary": SUMMARY_NAME},
            "durations_s": {"recording": (t_close - self._t_open) * 1e-9,
                            "planning": plan_info.get("planning_time_s"),
                            "execution": exec_s},
            "plan": plan_info or None,
            "execution": result_info or None,
            "checks": stats.get("checks", []),
            "service": stats.get("service") if (stats.get("service") or {}).get("requests") else None,
            "events": stats.get("events", []),
            "tracking_error": stats.get("tracking"),
            "messages": dict(sorted(counts.items())),
            "message_total": int(sum(counts.values())),
            "mcap_bytes": self.mcap_path.stat().st_size if self.mcap_path.exists() else 0,
            "mcap_execution_bytes": exec_bytes,
            "mcap_bytes_per_s_execution": (exec_bytes / exec_s) if exec_s else None,
            "recorder": {"writer": self.writer_kind, "enqueued": self.enqueued,
                         "dropped": self.dropped, "max_queue_depth": self.max_depth,
                         "queue_capacity": self._capacity, "flushes": stats.get("flushes"),
                         "flush_interval_s": self.flush_interval,
                         "commands": stats.get("commands"), "states": stats.get("states"),
                         "iterations": stats.get("iterations"),
                         "writer_cpu_s": stats.get("writer_cpu_s"), "errors": errors,
                         "writer_start_s": (round(self.writer_start_s, 4)
                                            if self._writer_process is not None else None),
                         "writer_spare": (self._writer_process.spare
                                          if self._writer_process is not None else None)},
            "gaps_ms": {"commands": stats.get("max_command_gap_ms"),
                        "states": stats.get("max_state_gap_ms")},
            "recovered": False,
        }
        for name in ("plan.json", "execution.json"):
            if (self.run_dir / name).exists():
                summary["paths"][name.split(".")[0] + "_json"] = name
        if extra:
            summary.update(extra)
        return summary

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._stats is None:
            self.close(outcome="interrupted" if exc_type is not None else None)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While recording outside an execution, SIGTERM raises KeyboardInterrupt like Ctrl-C does,
    so the recorder's ``finally`` finalizes both files (during an execution, the executor's own
    handler turns SIGINT/SIGTERM into a synchronized stop instead)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


