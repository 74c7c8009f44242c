"""What the machine alone does to a real-time loop: a bare SCHED_FIFO thread that sleeps and
spins to a 2 ms grid (as the executor does, with nothing else: no Zenoh, no GIL contention)
and counts wake-ups more than a period late. Compare with `ilqarm bench-exec`'s misses.

It also reads the hypervisor's *steal* time of the probe's CPU (``/proc/stat``, 8th field:
time the vCPU was runnable but the host ran something else) before the run, after every late
wake-up and after the run: a late wake-up during which the steal counter advanced was the
host's doing, not the guest's. The counter has the kernel's USER_HZ resolution (10 ms), so a
shorter stall may not move it.

    python tools/rt_probe.py [periods] [cpu]   # as root (SCHED_FIFO); default 5000 periods (10 s), CPU 1
"""

from __future__ import annotations

import os
import sys
import time

PERIOD = 0.002  # s: the 500 Hz control period
SPIN = 3e-4  # s: spun instead of slept before each deadline (the executor's default)
USER_HZ = os.sysconf("SC_CLK_TCK")


def steal_seconds(cpu: int) -> float:
    """Cumulative steal time of one CPU (s), from /proc/stat."""
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(f"cpu{cpu} "):
                fields = line.split()
                return int(fields[8]) / USER_HZ if len(fields) > 8 else 0.0
    raise RuntimeError(f"cpu{cpu} not in /proc/stat")


def main() -> None:
    periods = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    cpu = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    late, late_with_steal, worst, late_time = 0, 0, 0.0, 0.0
    steal_start = steal_last = steal_seconds(cpu)
    start = time.perf_counter()
    deadline = start + PERIOD
    for _ in range(periods):
        remaining = deadline - time.perf_counter()
        if remaining > SPIN + 1e-4:
            time.sleep(remaining - SPIN)
        while time.perf_counter() < deadline:
            pass
        lag = time.perf_counter() - deadline
        if lag > PERIOD:
            late += 1
            late_time += lag
            steal_now = steal_seconds(cpu)  # ~30 us, only after a late wake-up
            late_with_steal += steal_now > steal_last
            steal_last = steal_now
        worst = max(worst, lag)
        deadline += PERIOD
        if time.perf_counter() > deadline:  # skip the periods a stall swallowed
            deadline = time.perf_counter() + PERIOD
    wall = time.perf_counter() - start
    stolen = steal_seconds(cpu) - steal_start
    print(f"{late}/{periods} wake-ups more than a period late ({100 * late / periods:.3f} %), "
          f"worst {worst * 1e3:.1f} ms, {late_time * 1e3:.0f} ms late in total")
    print(f"cpu{cpu} steal during the run: {stolen * 1e3:.0f} ms of {wall:.1f} s "
          f"({100 * stolen / wall:.2f} %); late wake-ups with steal since the previous one: "
          f"{late_with_steal}/{late}")


if __name__ == "__main__":
    main()
