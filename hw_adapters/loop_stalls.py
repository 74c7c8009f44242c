"""Silence measured in a control loop's own running time.

A loop that waits for another process's messages (an adapter for the executor's commands, the
executor for the adapters' state reports) judges the other side silent when nothing arrived for
a timeout. When the loop itself was not running (its host did not schedule it: two of its cycles
further apart than ``max_gap_ns``), it cannot tell a silent sender from its own stall: the
messages sent meanwhile sit with its receive thread, which was not scheduled either, and land a
moment later. So the part of such a gap beyond ``max_gap_ns`` does not count as silence. A sender
that really went silent is still found, later by at most the loop's own stalls since its last
message; the executor's missing-state check and the UR controller's own watchdog bound the other
side.
"""

from __future__ import annotations


class LoopStalls:
    """The total time a periodic loop was not running: call ``cycle(now_ns)`` once per cycle."""

    def __init__(self, max_gap_ns: int):
        if not max_gap_ns > 0:
            raise ValueError("max_gap_ns must be positive")
        self.max_gap_ns = int(max_gap_ns)
        self.total_ns = 0  # every gap's part beyond max_gap_ns so far
        self.worst_ns = 0  # the longest single gap seen
        self._last_cycle_ns: int | None = None

    def cycle(self, now_ns: int) -> None:
        if self._last_cycle_ns is not None:
            gap = int(now_ns) - self._last_cycle_ns
            self.worst_ns = max(self.worst_ns, gap)
            self.total_ns += max(0, gap - self.max_gap_ns)
        self._last_cycle_ns = int(now_ns)

    def restart(self) -> None:
        """The loop starts again (a new connection): the pause before it is not a stall."""
        self._last_cycle_ns = None

    def silence_ns(self, since_ns: int, stalled_then_ns: int, now_ns: int) -> int:
        """The loop's running time from ``since_ns`` (when ``total_ns`` was ``stalled_then_ns``)
        to ``now_ns``: the wall time less the stalls in between."""
        return max(0, int(now_ns) - int(since_ns) - (self.total_ns - int(stalled_then_ns)))
