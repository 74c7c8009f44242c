"""Ending the subprocesses that tests start (adapter nodes, services, runs)."""

from __future__ import annotations

import os
import signal
import subprocess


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
