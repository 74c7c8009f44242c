"""The re-solve worker: a child process that runs ``planner.replan.ReplanSession.replan`` for
the executor (one session: the collision models are kept between re-solves).

The planner's numba kernels hold the GIL for milliseconds at a time; in the executor's process
they would delay the 500 Hz control loop. So re-solves run in a child process (``python -m
ilqarm_exec.execution.solve_worker``), started and warmed up (every kernel loaded) before the
motion starts. Requests and replies are length-prefixed pickles over the child's stdin / stdout,
each with a sequence number, so a reply that comes after its caller gave up is recognised and
dropped. The child ignores SIGINT / SIGTERM (a Ctrl-C reaches the whole process group; the
executor decides) and exits when its stdin closes (the parent ended, however it ended).

Fault injection (``SolveWorker(faults=...)``, for tests of what the executor does when a re-solve
goes wrong, in the real process): ``delay_s`` sleeps before answering (a late re-solve),
``error`` makes the solve raise (a failed worker), ``corrupt`` returns the spliced plan with a
knot velocity 10 rad/s over what it was, after the splice (a plan the executor's check must
refuse).
"""

from __future__ import annotations

import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from planner.fields import ProblemError
from planner.plan import Plan
from planner.problem import Problem
from planner.replan import ReplanOptions, Splice

ROOT = Path(__file__).resolve().parents[2]
FRAME = struct.Struct("<I")
START_TIMEOUT_S = 120.0  # a cold numba cache compiles every kernel first


class WorkerError(RuntimeError):
    """The worker process failed (ended, or a reply that is not one)."""


def _read_exact(stream, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = stream.read(n - len(data))
        if not chunk:
            raise EOFError
        data += chunk
    return data


def _write(stream, obj) -> None:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(FRAME.pack(len(payload)) + payload)
    while view:  # an unbuffered pipe may take part of it
        written = stream.write(view)
        view = view[written if written is not None else len(view):]
    stream.flush()


class SolveWorker:
    """The parent's end: ``solve(...)`` sends one re-solve and waits for its reply."""

    def __init__(self, faults: dict | None = None):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.popen = subprocess.Popen([sys.executable, "-m", "ilqarm_exec.execution.solve_worker"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=ROOT,
                                      bufsize=0)  # unbuffered: select() sees every byte
        self._lock = threading.Lock()  # one request-and-reply at a time
        self._write_lock = threading.Lock()  # one writer on the pipe (``prepare`` does not wait)
        self._seq = 0
        self._ready = False
        self.faults = dict(faults or {})

    def _reply(self, seq: int, deadline: float):
        """The reply to request ``seq`` (older replies are dropped); TimeoutError at the deadline."""
        out = self.popen.stdout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            ready, _, _ = select.select([out], [], [], left)
            if not ready:
                raise TimeoutError
            try:
                size = FRAME.unpack(_read_exact(out, FRAME.size))[0]
                got, kind, value = pickle.loads(_read_exact(out, size))
            except (EOFError, pickle.UnpicklingError, ValueError) as exc:
                raise WorkerError(f"the solve worker ended (exit code {self.popen.poll()})") from exc
            if got == seq:
                return kind, value

    def _post(self, request: tuple) -> int:
        """Send a request; its sequence number."""
        with self._write_lock:
            self._seq += 1
            try:
                _write(self.popen.stdin, (self._seq, *request))
            except (BrokenPipeError, OSError) as exc:
                raise WorkerError(f"the solve worker ended (exit code {self.popen.poll()})") from exc
            return self._seq

    def _call(self, request: tuple, timeout: float):
        with self._lock:
            seq = self._post(request)
            kind, value = self._reply(seq, time.monotonic() + timeout)
        if kind == "problem":
            raise ProblemError(*value)
        if kind == "error":
            raise WorkerError(value)
        return value

    @property
    def ready(self) -> bool:
        """Every kernel loaded (``wait_ready`` has returned once)."""
        return self._ready

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> None:
        """Until the worker has loaded every kernel (compiling them on a cold cache)."""
        if not self._ready:
            self._call(("warm",), timeout)
            self._ready = True

    def prepare(self, world: Problem) -> None:
        """Have the worker build ``world``'s collision models now, without waiting for it: the
        first re-solve of an execution then finds them (a changed goal keeps the cell's)."""
        self._post(("prepare", world))

    def solve(self, running: Plan, world: Problem, knot: int, options: ReplanOptions,
              timeout: float) -> Splice:
        """``ReplanSession.replan(running, world, knot, options)`` in the worker. TimeoutError
        when no reply within ``timeout`` (the worker goes on; its late reply is dropped)."""
        self.wait_ready()
        faults = dict(self.faults)
        if "delay_once_s" in faults:  # (tests) a delay for the first solve only
            faults["delay_s"] = self.faults.pop("delay_once_s")
            del faults["delay_once_s"]
        return self._call(("solve", running, world, knot, options, faults), timeout)

    def close(self) -> None:
        try:
            self.popen.stdin.close()
        except OSError:
            pass
        try:
            self.popen.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()


def _solve_with_faults(replan, args, faults: dict):
    if faults.get("delay_s"):
        time.sleep(float(faults["delay_s"]))
    if faults.get("error"):
        raise RuntimeError(str(faults["error"]))
    splice = replan(*args)
    if faults.get("corrupt"):  # a knot velocity far over the limit, after the splice
        plan = splice.plan
        k = min(splice.knot + 3, plan.steps - 1)
        plan.qd = plan.qd.copy()
        plan.qd[k, 0, 0] += 10.0
    return splice


def main() -> int:
    """The child: read requests until stdin closes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from planner import warmup
    from planner.replan import ReplanSession

    session = ReplanSession()  # the execution's collision models, kept between its re-solves

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing but replies on the pipe
    while True:
        try:
            size = FRAME.unpack(_read_exact(stdin, FRAME.size))[0]
            seq, kind, *args = pickle.loads(_read_exact(stdin, size))
        except EOFError:
            return 0
        try:
            if kind == "warm":
                warmup.compile_kernels()
                reply = ("ok", True)
            elif kind == "prepare":
                cell = session.models.get(args[0])
                cell.fine.pieces  # noqa: B018 - the fine model loaded now, not by the first re-solve
                reply = ("ok", True)
            elif kind == "solve":
                *solve_args, faults = args
                reply = ("ok", _solve_with_faults(session.replan, solve_args, faults))
            else:
                reply = ("error", f"unknown request {kind!r}")
        except ProblemError as exc:
            reply = ("problem", (exc.field, exc.reason))
        except Exception as exc:  # noqa: BLE001 - reported to the parent, the worker goes on
            reply = ("error", f"{type(exc).__name__}: {exc}")
        _write(stdout, (seq, *reply))


if __name__ == "__main__":
    sys.exit(main())
