"""Does this machine itself keep a 5 ms beat? A bare busy-wait loop, no daemon, no timer, no I/O.

    .venv/bin/python benchmarks/probe_stalls.py [--seconds 60]

The loop is pinned to the highest-numbered CPU, runs at the normal policy (SCHED_OTHER; a busy
SCHED_FIFO loop would be throttled by the kernel), spins on ``time.monotonic`` to each deadline
``t0 + k·h``, does a few µs of arithmetic and counts deadlines it reaches a period or more late
(missed), as the tick engine does. Misses here come from the machine (the host not running the
vCPU), so no daemon design can avoid them: compare with ``bench_missed.py`` in the same hour.
"""

from __future__ import annotations

import argparse
import os
import time


def probe(seconds: float, h: float = 0.005) -> str:
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    n = int(seconds / h)
    clock = time.monotonic
    t0 = clock() + 0.01
    missed, k, lateness = 0, 0, []
    while k < n:
        deadline = t0 + k * h
        now = clock()
        while now < deadline:
            now = clock()
        if now >= deadline + h:
            j = int((now - t0) / h)
            missed += j - k
            k = j
            continue
        lateness.append(now - deadline)
        x = 0.0
        for i in range(300):  # a few µs of work, like a small tick
            x += i * 0.5
        k += 1
    lateness.sort()
    p99 = lateness[int(0.99 * (len(lateness) - 1))] if lateness else float("nan")
    over = sum(1 for v in lateness if v > 1e-3)
    return (f"busy-wait, SCHED_OTHER, pinned: ticks {len(lateness)}  missed {missed}  late>1ms {over}  "
            f"p99 {p99 * 1e6:.0f} us  max {lateness[-1] * 1e6 if lateness else float('nan'):.0f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    print(probe(args.seconds), flush=True)


if __name__ == "__main__":
    main()
