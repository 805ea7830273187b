"""Tick engine and clocks: deadlines, overrun policy, statistics, lifecycle.

All but the last tests run on the VirtualClock (no real sleeps). The real-clock tests check
correctness only, never timing figures: the machine is shared and noisy.
"""

from __future__ import annotations

import asyncio
import math
import os
import select
import time

import numpy as np
import pytest

from labctl.errors import ConfigurationError
from labctl.runtime.clock import Clock, RealTimeClock, VirtualClock
from labctl.runtime.tick_engine import OverrunPolicy, TickEngine, TickStats

H = 1.0 / 64.0  # exact in binary, so virtual deadlines compare exactly


class Recorder:
    """An on_tick that records (k, clock time, lateness) and can run a hook per tick."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.ks: list[int] = []
        self.times: list[float] = []
        self.lateness: list[float] = []
        self.hooks: dict[int, float] = {}

    def __call__(self, k: int, lateness_s: float) -> None:
        self.ks.append(k)
        self.times.append(self.clock.now())
        self.lateness.append(lateness_s)
        if k in self.hooks and isinstance(self.clock, VirtualClock):
            self.clock.advance(self.hooks[k])


class OversleepingClock(VirtualClock):
    """A virtual clock whose wake-up for chosen deadlines comes late by a set amount [s]."""

    def __init__(self, late_at: dict[float, float]) -> None:
        super().__init__()
        self.late_at = late_at

    async def sleep_until(self, deadline: float) -> None:
        await super().sleep_until(deadline)
        self.advance(self.late_at.pop(deadline, 0.0))


def run(engine: TickEngine, n_ticks: int | None = None) -> TickStats:
    return asyncio.run(engine.run(n_ticks))


def test_tick_k_runs_at_control_time_k_h() -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    stats = run(TickEngine(clock, H, rec), n_ticks=100)
    assert rec.ks == list(range(100))
    assert rec.times == [k * H for k in range(100)]
    assert rec.lateness == [0.0] * 100
    snap = stats.snapshot()
    assert (snap.ticks, snap.missed, snap.late_over_threshold) == (100, 0, 0)


def test_deadlines_are_absolute_from_a_nonzero_start() -> None:
    clock = VirtualClock(start=1000.0)
    rec = Recorder(clock)
    engine = TickEngine(clock, 0.005, rec)
    run(engine, n_ticks=2000)
    assert rec.times[-1] == 1000.0 + 1999 * 0.005
    assert engine.deadline(1999) == rec.times[-1]


@pytest.mark.parametrize("n", [0, 1, 7])
def test_n_ticks_bounds_the_tick_index(n: int) -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    stats = run(TickEngine(clock, H, rec), n_ticks=n)
    assert rec.ks == list(range(n))
    assert stats.ticks == n
    assert clock.now() == max(n - 1, 0) * H


def test_late_tick_is_counted_missed_not_repeated_and_k_jumps() -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    rec.hooks[3] = 2.5 * H  # tick 3 computes for 2.5 periods: deadlines 4 and 5 pass
    stats = run(TickEngine(clock, H, rec), n_ticks=10)
    assert rec.ks == [0, 1, 2, 3, 6, 7, 8, 9]
    assert rec.times[4] == 6 * H
    assert [round(t / H) for t in rec.times] == rec.ks
    snap = stats.snapshot()
    assert snap.missed == 2
    assert snap.ticks == 8
    assert snap.compute_max_s == pytest.approx(2.5 * H)


def test_latest_policy_runs_the_newest_passed_index_at_once() -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    rec.hooks[3] = 2.5 * H
    stats = run(TickEngine(clock, H, rec, overrun="latest"), n_ticks=10)
    assert rec.ks == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert rec.lateness[4] == pytest.approx(0.5 * H)
    assert rec.times[5] == 6 * H
    assert stats.missed == 1


@pytest.mark.parametrize(
    ("overrun", "compute", "expected_ks", "missed"),
    [
        ("skip", 0.5 * H, [0, 1, 2, 3, 4, 5, 6, 7], 0),
        ("skip", 1.0 * H, [0, 1, 2, 3, 4, 5, 6, 7], 0),
        ("skip", 1.5 * H, [0, 1, 2, 3, 5, 6, 7], 1),
        ("latest", 1.5 * H, [0, 1, 2, 3, 4, 5, 6, 7], 0),
        ("skip", 3.0 * H, [0, 1, 2, 3, 6, 7], 2),
        ("latest", 3.0 * H, [0, 1, 2, 3, 6, 7], 2),
    ],
)
def test_overrun_boundaries(
    overrun: OverrunPolicy, compute: float, expected_ks: list[int], missed: int
) -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    rec.hooks[3] = compute
    stats = run(TickEngine(clock, H, rec, overrun=overrun), n_ticks=8)
    assert rec.ks == expected_ks
    assert stats.missed == missed
    assert len(set(rec.ks)) == len(rec.ks)


def test_skip_beyond_the_end_counts_only_indices_inside_the_run() -> None:
    clock = VirtualClock()
    rec = Recorder(clock)
    rec.hooks[3] = 10 * H
    stats = run(TickEngine(clock, H, rec), n_ticks=6)
    assert rec.ks == [0, 1, 2, 3]
    assert stats.missed == 2


@pytest.mark.parametrize(
    ("overrun", "oversleep", "expected_ks", "missed", "late"),
    [
        ("skip", 0.4 * H, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], 0, 0.4 * H),
        ("skip", 2.2 * H, [0, 1, 2, 3, 4, 8, 9], 3, 0.0),
        ("latest", 2.2 * H, [0, 1, 2, 3, 4, 7, 8, 9], 2, 0.2 * H),
    ],
)
def test_late_wake_up(
    overrun: OverrunPolicy, oversleep: float, expected_ks: list[int], missed: int, late: float
) -> None:
    clock = OversleepingClock({5 * H: oversleep})
    rec = Recorder(clock)
    stats = run(TickEngine(clock, H, rec, overrun=overrun), n_ticks=10)
    assert rec.ks == expected_ks
    assert stats.missed == missed
    assert rec.lateness[5] == pytest.approx(late, abs=1e-12)
    assert stats.snapshot().lateness_max_s == pytest.approx(late, abs=1e-12)


def test_stats_quantiles_on_known_samples() -> None:
    stats = TickStats()
    samples = np.arange(1, 101) * 1e-3  # 1 ms .. 100 ms
    for s in samples:
        stats.record(float(s), float(s) / 10)
    stats.add_missed(3)
    snap = stats.snapshot()
    assert snap.ticks == snap.window == 100
    assert snap.missed == 3
    assert snap.lateness_median_s == pytest.approx(50.5e-3)
    assert snap.lateness_p99_s == pytest.approx(99.01e-3)
    assert snap.lateness_max_s == pytest.approx(100e-3)
    assert snap.late_over_threshold == 99  # exactly 1 ms is not later than 1 ms
    assert snap.compute_median_s == pytest.approx(5.05e-3)
    assert snap.compute_p99_s == pytest.approx(9.901e-3)
    assert snap.compute_max_s == pytest.approx(10e-3)


def test_stats_window_is_bounded_but_counts_and_max_cover_everything() -> None:
    stats = TickStats(capacity=10)
    stats.record(1.0, 0.0)
    for _ in range(24):
        stats.record(2e-3, 0.0)
    snap = stats.snapshot()
    assert (snap.ticks, snap.window) == (25, 10)
    assert snap.lateness_median_s == snap.lateness_p99_s == pytest.approx(2e-3)
    assert snap.lateness_max_s == 1.0
    assert snap.late_over_threshold == 25


def test_empty_stats_snapshot_is_nan() -> None:
    snap = TickStats().snapshot()
    assert snap.ticks == 0
    assert math.isnan(snap.lateness_median_s) and math.isnan(snap.lateness_p99_s)


def test_exception_in_on_tick_propagates_and_engine_can_run_again() -> None:
    clock = VirtualClock()
    seen: list[int] = []

    def on_tick(k: int, lateness_s: float) -> None:
        seen.append(k)
        if k == 5:
            raise RuntimeError("controller blew up")

    engine = TickEngine(clock, H, on_tick)
    with pytest.raises(RuntimeError, match="controller blew up"):
        run(engine, n_ticks=100)
    assert seen == list(range(6))
    seen.clear()
    with pytest.raises(RuntimeError):
        run(engine, n_ticks=100)
    assert seen == list(range(6))


def test_stop_event_ends_at_the_next_tick_boundary() -> None:
    clock = VirtualClock()

    async def main() -> tuple[list[int], TickStats]:
        stop = asyncio.Event()
        seen: list[int] = []

        def on_tick(k: int, lateness_s: float) -> None:
            seen.append(k)
            if k == 4:
                stop.set()

        stats = await TickEngine(clock, H, on_tick).run(stop=stop)
        return seen, stats

    seen, stats = asyncio.run(main())
    assert seen == [0, 1, 2, 3, 4]
    assert stats.ticks == 5


def test_stop_set_by_another_task_and_before_start() -> None:
    clock = VirtualClock()

    async def main() -> tuple[int, int]:
        stop = asyncio.Event()
        engine = TickEngine(clock, H, lambda k, lat: None)

        async def stopper() -> None:
            while clock.now() < 20 * H:
                await asyncio.sleep(0)
            stop.set()

        task = asyncio.create_task(stopper())
        ran = (await engine.run(stop=stop)).ticks
        await task
        again = (await engine.run(stop=stop)).ticks
        return ran, again

    ran, again = asyncio.run(main())
    assert 20 <= ran <= 22
    assert again == 0


@pytest.mark.parametrize(
    "period", [0, 0.0, -0.005, math.nan, math.inf, -math.inf, "5ms", None, True]
)
def test_bad_period_is_rejected(period: object) -> None:
    with pytest.raises(ConfigurationError, match="period"):
        TickEngine(VirtualClock(), period, lambda k, lat: None)  # type: ignore[arg-type]
    assert issubclass(ConfigurationError, ValueError)


def test_bad_arguments_are_rejected() -> None:
    engine = TickEngine(VirtualClock(), H, lambda k, lat: None)
    with pytest.raises(ConfigurationError):
        run(engine, n_ticks=-1)
    with pytest.raises(ConfigurationError):
        TickEngine(
            VirtualClock(), H, lambda k, lat: None, overrun="burst"  # type: ignore[arg-type]
        )
    with pytest.raises(ConfigurationError):
        VirtualClock().advance(-1.0)
    with pytest.raises(ConfigurationError):
        VirtualClock().advance(math.nan)


def test_concurrent_run_is_refused() -> None:
    engine = TickEngine(VirtualClock(), H, lambda k, lat: None)

    async def main() -> None:
        first = asyncio.create_task(engine.run(n_ticks=50))
        await asyncio.sleep(0)
        with pytest.raises(RuntimeError, match="already running"):
            await engine.run(n_ticks=1)
        await first

    asyncio.run(main())


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.parametrize("use_timerfd", [True, False])
def test_real_clock_ticks_in_order_and_releases_its_fd(use_timerfd: bool) -> None:
    before = open_fds()
    n = 200 if use_timerfd else 50
    with RealTimeClock(use_timerfd=use_timerfd) as clock:
        assert clock.uses_timerfd is use_timerfd
        assert open_fds() == before + (1 if use_timerfd else 0)
        assert isinstance(clock, Clock)
        rec = Recorder(clock)
        engine = TickEngine(clock, 0.005, rec)
        stats = run(engine, n_ticks=n)
    assert open_fds() == before
    assert rec.ks == sorted(set(rec.ks))
    assert all(0 <= k < n for k in rec.ks)
    assert stats.ticks == len(rec.ks)
    assert stats.ticks + stats.missed <= n
    assert all(t >= engine.deadline(k) for k, t in zip(rec.ks, rec.times))
    assert all(lat >= 0.0 for lat in rec.lateness)


def test_real_clock_close_wakes_a_pending_sleeper() -> None:
    before = open_fds()

    async def main() -> None:
        clock = RealTimeClock()
        asyncio.get_running_loop().call_later(0.01, clock.close)
        with pytest.raises(RuntimeError, match="closed"):
            await clock.sleep_until(clock.now() + 5.0)
        with pytest.raises(RuntimeError, match="closed"):
            await clock.sleep_until(clock.now())

    asyncio.run(main())
    assert open_fds() == before


def test_real_clock_past_deadline_returns_at_once() -> None:
    async def main() -> float:
        with RealTimeClock() as clock:
            t = clock.now()
            await clock.sleep_until(t - 1.0)
            return clock.now() - t

    assert asyncio.run(main()) < 1.0


def test_cancelled_real_sleep_leaves_the_timer_disarmed() -> None:
    async def main() -> list[int]:
        with RealTimeClock() as clock:
            # cancelled right after its first step armed the timer (no sleep between: on a busy
            # machine a 10 ms sleep can outlast the deadline, and the task ends uncancelled)
            task = asyncio.create_task(clock.sleep_until(clock.now() + 0.5))
            await asyncio.sleep(0)
            assert not task.done()
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            time.sleep(0.6)  # past the cancelled deadline: an armed timer would now be readable
            fd = clock._timer.fd if clock._timer is not None else -1
            readable, _, _ = select.select([fd], [], [], 0)
            await clock.sleep_until(clock.now() + 0.002)
            return readable

    assert asyncio.run(main()) == []
