"""What the machine alone does to a real-time loop: a bare SCHED_FIFO thread that sleeps and
spins to a 2 ms grid (as the executor does, with nothing else: no Zenoh, no GIL contention)
and counts wake-ups more than a period late. Compare with `ilqarm bench-exec`'s misses.

    python tools/rt_probe.py [periods]     # as root (SCHED_FIFO), default 5000 periods (10 s)
"""

from __future__ import annotations

import os
import sys
import time

PERIOD = 0.002  # s: the 500 Hz control period
SPIN = 3e-4  # s: spun instead of slept before each deadline (the executor's default)


def main() -> None:
    periods = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    late, worst = 0, 0.0
    deadline = time.perf_counter() + PERIOD
    for _ in range(periods):
        remaining = deadline - time.perf_counter()
        if remaining > SPIN + 1e-4:
            time.sleep(remaining - SPIN)
        while time.perf_counter() < deadline:
            pass
        lag = time.perf_counter() - deadline
        late += lag > PERIOD
        worst = max(worst, lag)
        deadline += PERIOD
        if time.perf_counter() > deadline:  # skip the periods a stall swallowed
            deadline = time.perf_counter() + PERIOD
    print(f"{late}/{periods} wake-ups more than a period late ({100 * late / periods:.3f} %), "
          f"worst {worst * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
