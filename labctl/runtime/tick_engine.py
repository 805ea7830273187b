"""The tick engine: a fixed-period loop on absolute deadlines ``t0 + k·h`` of an injected clock.

The tick index ``k`` is the control time ``k·h`` [s]. Tick ``k`` is due at deadline
``d(k) = t0 + k·h``, where ``t0`` is the clock's time when :meth:`TickEngine.run` starts.
Ticks are never repeated and never burst to catch up; a deadline the engine could not serve is
counted as *missed* and its index is skipped, so ``k`` stays tied to the clock:
``k == round((d(k) - t0) / h)`` for every tick that runs.

Overrun policies (``overrun=``), with ``t`` the clock time at the decision point:

``"skip"`` (default)
    After tick ``k`` finishes at ``t``, the next tick is the first index ``j > k`` with
    ``d(j) >= t``; indices ``k+1 .. j-1`` are missed. When the engine wakes for tick ``k`` at
    ``t >= d(k+1)`` (a wake-up a period or more late), indices ``k .. j-1`` are missed, with
    ``j`` the first index with ``d(j) >= t``, and it waits for ``d(j)``. A wake-up less than a
    period late runs tick ``k`` late, with its lateness recorded.
``"latest"``
    Instead of waiting for the next future deadline, run at once the newest index whose
    deadline has passed (``j`` the last index with ``d(j) <= t``, never below ``k+1`` after a
    tick); the indices in between are missed. A late tick then runs sooner, by up to a period,
    at a lateness below ``h``.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from labctl.errors import ConfigurationError
from labctl.runtime.clock import Clock

__all__ = ["OverrunPolicy", "TickEngine", "TickStats", "TickStatsSnapshot"]

OverrunPolicy = Literal["skip", "latest"]

LATE_THRESHOLD_S = 1e-3
"""A tick whose lateness exceeds this [s] is counted in ``late_over_threshold``."""


@dataclass(frozen=True, slots=True)
class TickStatsSnapshot:
    """Tick timing at one instant. Times in seconds; quantiles NaN before the first tick.

    Counts and maxima cover the whole run; median and p99 cover the last ``window`` ticks.
    Quantiles use numpy's default linear interpolation.
    """

    ticks: int
    missed: int
    late_over_threshold: int
    late_threshold_s: float
    window: int
    lateness_median_s: float
    lateness_p99_s: float
    lateness_max_s: float
    compute_median_s: float
    compute_p99_s: float
    compute_max_s: float


class TickStats:
    """Running statistics of per-tick lateness and compute time [s] over a bounded window.

    ``record`` is O(1) and allocation-free (fits the tick path); ``snapshot`` sorts the window
    and is meant for status lines and reports, not for every tick.
    """

    def __init__(self, capacity: int = 65536, late_threshold_s: float = LATE_THRESHOLD_S) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ConfigurationError(f"TickStats capacity must be an int >= 1, got {capacity!r}")
        if not (math.isfinite(late_threshold_s) and late_threshold_s >= 0.0):
            raise ConfigurationError(
                f"TickStats late_threshold_s must be finite and >= 0 s, got {late_threshold_s!r}"
            )
        self._capacity = capacity
        self._late_threshold_s = float(late_threshold_s)
        self._lateness = np.zeros(capacity, dtype=np.float64)
        self._compute = np.zeros(capacity, dtype=np.float64)
        self._ticks = 0
        self._missed = 0
        self._late = 0
        self._lateness_max = -math.inf
        self._compute_max = -math.inf

    @property
    def ticks(self) -> int:
        """Ticks recorded (ticks that ran)."""
        return self._ticks

    @property
    def missed(self) -> int:
        """Deadlines skipped without running a tick."""
        return self._missed

    def record(self, lateness_s: float, compute_s: float) -> None:
        """Add one tick that started ``lateness_s`` after its deadline and took ``compute_s``."""
        i = self._ticks % self._capacity
        self._lateness[i] = lateness_s
        self._compute[i] = compute_s
        self._ticks += 1
        if lateness_s > self._late_threshold_s:
            self._late += 1
        if lateness_s > self._lateness_max:
            self._lateness_max = lateness_s
        if compute_s > self._compute_max:
            self._compute_max = compute_s

    def add_missed(self, n: int) -> None:
        """Count ``n`` >= 0 skipped deadlines."""
        if n < 0:
            raise ConfigurationError(f"missed tick count must be >= 0, got {n!r}")
        self._missed += n

    def snapshot(self) -> TickStatsSnapshot:
        """Freeze the current figures."""
        n = min(self._ticks, self._capacity)
        if n == 0:
            nan = math.nan
            return TickStatsSnapshot(
                0, self._missed, 0, self._late_threshold_s, 0, nan, nan, nan, nan, nan, nan
            )
        late_q = np.quantile(self._lateness[:n], (0.5, 0.99))
        comp_q = np.quantile(self._compute[:n], (0.5, 0.99))
        return TickStatsSnapshot(
            ticks=self._ticks,
            missed=self._missed,
            late_over_threshold=self._late,
            late_threshold_s=self._late_threshold_s,
            window=n,
            lateness_median_s=float(late_q[0]),
            lateness_p99_s=float(late_q[1]),
            lateness_max_s=float(self._lateness_max),
            compute_median_s=float(comp_q[0]),
            compute_p99_s=float(comp_q[1]),
            compute_max_s=float(self._compute_max),
        )


class TickEngine:
    """Calls ``on_tick(k, lateness_s)`` at each deadline ``t0 + k·h`` of ``clock``.

    ``on_tick`` is synchronous and must not do I/O; it gets the tick index ``k`` (control time
    ``k·h`` [s]) and how late the tick started [s]. Compute time is the clock time spent in
    ``on_tick``. Missed deadlines follow the module's overrun policy. An exception from
    ``on_tick`` ends :meth:`run` and propagates to the caller.
    """

    def __init__(
        self,
        clock: Clock,
        period_s: float,
        on_tick: Callable[[int, float], None],
        *,
        overrun: OverrunPolicy = "skip",
        stats_capacity: int = 65536,
    ) -> None:
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)):
            raise ConfigurationError(f"tick period must be a number of seconds, got {period_s!r}")
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ConfigurationError(
                f"tick period must be a finite number of seconds > 0, got {period_s!r}"
            )
        if overrun not in ("skip", "latest"):
            raise ConfigurationError(f"overrun must be 'skip' or 'latest', got {overrun!r}")
        self._clock = clock
        self._h = float(period_s)
        self._on_tick = on_tick
        self._overrun: OverrunPolicy = overrun
        self._stats_capacity = stats_capacity
        self._stats = TickStats(stats_capacity)
        self._t0 = 0.0
        self._running = False

    @property
    def period_s(self) -> float:
        """Tick period h [s]."""
        return self._h

    @property
    def stats(self) -> TickStats:
        """Statistics of the current (or last) run, live while it runs."""
        return self._stats

    def deadline(self, k: int) -> float:
        """Deadline of tick ``k`` in the current (or last) run [s, clock time]."""
        return self._t0 + k * self._h

    async def run(
        self, n_ticks: int | None = None, stop: asyncio.Event | None = None, t0: float | None = None
    ) -> TickStats:
        """Tick until index ``n_ticks`` is reached or ``stop`` is set; return the statistics.

        ``n_ticks`` bounds the tick *index*: the run covers indices ``0 .. n_ticks-1``, i.e.
        control time ``[0, n_ticks·h)``, missed indices included, so at most ``n_ticks`` calls.
        ``None`` runs until ``stop``. ``stop`` is checked at every tick boundary (before
        sleeping and after waking); a tick that has begun always completes. ``t0`` [s, clock
        time] fixes the deadline of tick 0 (e.g. an experiment start agreed between processes);
        default: now.
        """
        if n_ticks is not None and (
            isinstance(n_ticks, bool) or not isinstance(n_ticks, int) or n_ticks < 0
        ):
            raise ConfigurationError(f"n_ticks must be an int >= 0 or None, got {n_ticks!r}")
        if self._running:
            raise RuntimeError("TickEngine.run is already running")
        self._running = True
        try:
            return await self._run(n_ticks, stop, t0)
        finally:
            self._running = False

    async def _run(self, n_ticks: int | None, stop: asyncio.Event | None, t0: float | None = None) -> TickStats:
        clock = self._clock
        on_tick = self._on_tick
        stats = self._stats = TickStats(self._stats_capacity)
        latest = self._overrun == "latest"
        end = math.inf if n_ticks is None else n_ticks
        self._t0 = clock.now() if t0 is None else float(t0)
        k = 0
        while k < end:
            if stop is not None and stop.is_set():
                break
            await clock.sleep_until(self.deadline(k))
            if stop is not None and stop.is_set():
                break
            start = clock.now()
            if start >= self.deadline(k + 1):
                j = self._last_at_or_before(start) if latest else self._first_at_or_after(start)
                stats.add_missed(int(min(j, end)) - k)
                k = j
                if not latest or k >= end:
                    continue
            lateness = start - self.deadline(k)
            on_tick(k, lateness)
            finish = clock.now()
            stats.record(lateness, finish - start)
            if latest:
                nxt = max(k + 1, self._last_at_or_before(finish))
            else:
                nxt = max(k + 1, self._first_at_or_after(finish))
            stats.add_missed(int(min(nxt, end)) - (k + 1))
            k = nxt
        return stats

    def _last_at_or_before(self, t: float) -> int:
        """Largest index ``j`` with ``d(j) <= t``, using the same arithmetic as ``deadline``."""
        j = math.floor((t - self._t0) / self._h)
        while self.deadline(j + 1) <= t:
            j += 1
        while self.deadline(j) > t:
            j -= 1
        return j

    def _first_at_or_after(self, t: float) -> int:
        """Smallest index ``j`` with ``d(j) >= t``."""
        j = self._last_at_or_before(t)
        return j if self.deadline(j) == t else j + 1
