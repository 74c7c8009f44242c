"""Helpers shared by the tests that drive real processes: waiting for a condition with a bound,
ending the subprocesses they start (adapter nodes, services, runs)."""

from __future__ import annotations

import os
import signal
import subprocess
import time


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
