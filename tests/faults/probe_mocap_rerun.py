"""An event-loop beat probe for the mocap and Rerun fault tests.

A task sleeps ``period_s`` over and over and records, per wake-up, how much longer than asked
the loop took to come back. Time the process's threads spent runnable but waiting for a CPU
(the kernel's run-queue delay, field 2 of ``/proc/self/task/*/schedstat``) is subtracted:
that is the busy machine, not the daemon — including a thread descheduled while it holds the
GIL the loop waits for. What remains is the loop being held (a blocking call, a thread busy
with the GIL, a long callback) — the stall the tests bound. ``max_gap_s`` keeps the raw figure.
"""

from __future__ import annotations

import asyncio
import os
import time

STALL_S = 0.020
"""The issue's bound on an event-loop stall [s]."""
BUSY_MARGIN = 5.0
"""On a CPU-saturated machine (``/proc/pressure/cpu`` "some" avg10 over 25 %) the tests allow
this multiple of ``STALL_S``: the run-queue correction cannot see every effect of a saturated
host. The stalls this bounds (a loop blocked on a stopped peer) last the peer's whole silence."""


def cpu_pressure() -> float:
    """Share of the last 10 s some task waited for a CPU [%] (0 where PSI is unavailable)."""
    try:
        with open("/proc/pressure/cpu") as f:
            return float(f.readline().split()[1].split("=")[1])
    except (OSError, IndexError, ValueError):
        return 0.0


def busy_margin() -> float:
    """``BUSY_MARGIN`` while the machine is CPU-saturated, else 1."""
    return BUSY_MARGIN if cpu_pressure() > 25.0 else 1.0


def stall_bound_s() -> float:
    """``STALL_S``, times ``BUSY_MARGIN`` while the machine is CPU-saturated."""
    return STALL_S * busy_margin()


def runqueue_wait_s() -> float:
    """Time this process's threads have spent runnable but waiting for a CPU, in total [s]."""
    total = 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return 0.0
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as f:
                total += int(f.read().split()[1])
        except (OSError, IndexError, ValueError):
            continue  # a thread that just ended
    return total * 1e-9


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
        self.stalls: list[tuple[float, float]] = []  # (stall [s], when [s]) of wake-ups over 5 ms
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
            if stall > 0.005 and len(self.stalls) < 1000:
                self.stalls.append((stall, now - t0))
            if stall > self.max_stall_s:
                self.max_stall_s, self.worst_at_s = stall, now - t0
            self.wakeups += 1
            last, last_rq = now, rq

    def __repr__(self) -> str:
        return (f"LoopProbe(max_stall={self.max_stall_s * 1e3:.2f} ms, max_gap={self.max_gap_s * 1e3:.2f} ms, "
                f"at {self.worst_at_s:.3f} s, wakeups={self.wakeups}, over 5 ms: "
                + ", ".join(f"{st * 1e3:.1f} ms at {at:.3f} s" for st, at in self.stalls[:12]) + ")")
