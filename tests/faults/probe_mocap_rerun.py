"""An event-loop beat probe for the mocap and Rerun fault tests.

A task sleeps ``period_s`` over and over and records, per wake-up, how much longer than asked
the loop took to come back. Time the main thread spent runnable but waiting for a CPU (the
kernel's run-queue delay, ``/proc/thread-self/schedstat`` field 2) is subtracted: that is the
busy machine, not the daemon. What remains is the loop being held (a blocking call, a thread
holding the GIL, a long callback) — the stall the tests bound.
"""

from __future__ import annotations

import asyncio
import time


def runqueue_wait_s() -> float:
    """Time this thread has spent runnable but waiting for a CPU, since it started [s]."""
    try:
        with open("/proc/thread-self/schedstat") as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return 0.0


class LoopProbe:
    """``LoopProbe().start()`` inside a running loop, ``await stop()``, then read ``max_stall_s``.

    ``window=(t0, t1)`` counts only wake-ups between t0 and t1 s after ``start`` (e.g. leave
    out the daemon's own open and close, which are not under test).
    """

    def __init__(self, period_s: float = 0.001, window: tuple[float, float] = (0.0, float("inf"))) -> None:
        self.period_s = period_s
        self.window = window
        self.max_stall_s = 0.0  # longest extra delay of one wake-up, run-queue wait removed [s]
        self.max_gap_s = 0.0  # the same, as seen on the wall clock [s]
        self.wakeups = 0
        self.worst_at_s = 0.0  # when the longest stall ended, since start [s]
        self._running = True
        self._task: asyncio.Task | None = None

    def start(self) -> "LoopProbe":
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def stop(self) -> None:
        self._running = False
        if self._task is not None:
            await self._task

    async def _run(self) -> None:
        last, last_rq = time.monotonic(), runqueue_wait_s()
        t0 = last
        while self._running:
            await asyncio.sleep(self.period_s)
            now, rq = time.monotonic(), runqueue_wait_s()
            extra = now - last - self.period_s
            if not (self.window[0] <= last - t0 and now - t0 <= self.window[1]):
                last, last_rq = now, rq
                continue
            self.max_gap_s = max(self.max_gap_s, extra)
            stall = extra - (rq - last_rq)
            if stall > self.max_stall_s:
                self.max_stall_s, self.worst_at_s = stall, now - t0
            self.wakeups += 1
            last, last_rq = now, rq

    def __repr__(self) -> str:
        return (f"LoopProbe(max_stall={self.max_stall_s * 1e3:.2f} ms, max_gap={self.max_gap_s * 1e3:.2f} ms, "
                f"at {self.worst_at_s:.3f} s, wakeups={self.wakeups})")
