"""Tick lateness of the TickEngine next to plain asyncio loops, measured in the same run.

    .venv/bin/python benchmarks/bench_tick.py                 # 20 s per variant, quick
    .venv/bin/python benchmarks/bench_tick.py --seconds 60    # the README figure
    .venv/bin/python benchmarks/bench_tick.py --seconds 60 --load

Variants, each doing the same small pure-Python computation per tick:

- ``engine+fifo``: TickEngine on RealTimeClock (timerfd + spin), the loop thread under
  SCHED_FIFO during its slices (only if the OS permits it);
- ``engine``: the same without SCHED_FIFO;
- ``asyncio.sleep``: ``await asyncio.sleep(h)`` after the work; it has no deadline grid, so its
  lateness is how much later than asked it woke, and "missed" counts the grid ticks lost to
  drift (expected ticks minus ticks run);
- ``call_at``: absolute deadlines ``t0 + k·h`` with ``loop.call_at`` and no spin, overruns
  skipped like the engine's default policy.

``--seconds`` is the measured time *per variant*; the variants alternate in slices of
``--slice`` seconds, rotating the order every round, so machine noise hits them alike. CPU is
the loop thread's CPU time over wall time (100 % = one core).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import sys
import threading
import time
import zlib
from array import array
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import numpy as np

from labctl.runtime.clock import RealTimeClock, restore_normal_priority, try_realtime_priority
from labctl.runtime.keepawake import KeepAwakeMode, start_if_wanted
from labctl.runtime.tick_engine import TickEngine


@dataclass
class Result:
    """Accumulated figures of one variant over all its slices; times in seconds."""

    name: str
    lateness: array = field(default_factory=lambda: array("d"))
    missed: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    expected_ticks: int = 0

    def row(self) -> dict[str, float]:
        lat = np.frombuffer(self.lateness, dtype=np.float64) if len(self.lateness) else None
        n = len(self.lateness)
        if lat is None:
            med = p99 = mx = math.nan
            over = 0
        else:
            med, p99 = (float(x) for x in np.quantile(lat, (0.5, 0.99)))
            mx = float(lat.max())
            over = int(np.count_nonzero(lat > 1e-3))
        return {
            "ticks": n,
            "rate_hz": n / self.wall_s if self.wall_s else math.nan,
            "median_us": med * 1e6,
            "p99_us": p99 * 1e6,
            "max_us": mx * 1e6,
            "over_1ms": over,
            "missed": self.missed,
            "cpu_pct": 100.0 * self.cpu_s / self.wall_s if self.wall_s else math.nan,
        }


def make_work() -> Callable[[], float]:
    """A controller-sized pure-Python computation (a few 2x2 solves), ~10-20 µs."""
    state = [0.3, -0.2, 1.1, 0.05, 0.7, -0.4]

    def work() -> float:
        acc = 0.0
        for i in range(4):
            d, a = 1.0 + state[i % 6], state[(i + 1) % 6]
            c, s = math.cos(a), math.sin(a)
            b11, b12, b21, b22 = c, -d * s, s, d * c
            det = b11 * b22 - b12 * b21
            u1 = (b22 * 0.1 - b12 * 0.2) / det
            u2 = (-b21 * 0.1 + b11 * 0.2) / det
            acc += max(-1.0, min(1.0, u1)) + max(-1.0, min(1.0, u2))
        return acc

    return work


async def slice_engine(clock: RealTimeClock, h: float, seconds: float, res: Result) -> None:
    work = make_work()
    record = res.lateness.append

    def on_tick(k: int, lateness_s: float) -> None:
        record(lateness_s)
        work()

    n = int(round(seconds / h))
    engine = TickEngine(clock, h, on_tick)
    stats = await engine.run(n_ticks=n)
    res.missed += stats.missed
    res.expected_ticks += n


async def slice_sleep(h: float, seconds: float, res: Result) -> None:
    work = make_work()
    record = res.lateness.append
    now = time.monotonic
    t_end = now() + seconds
    ticks = 0
    while now() < t_end:
        work()
        asked = now()
        await asyncio.sleep(h)
        record(now() - (asked + h))
        ticks += 1
    n = int(round(seconds / h))
    res.expected_ticks += n
    res.missed += max(0, n - ticks)


async def slice_call_at(h: float, seconds: float, res: Result) -> None:
    loop = asyncio.get_running_loop()
    work = make_work()
    record = res.lateness.append
    now = time.monotonic
    offset = loop.time() - now()
    n = int(round(seconds / h))
    t0 = now()
    k = 0
    while k < n:
        deadline = t0 + k * h
        fut: asyncio.Future[None] = loop.create_future()
        loop.call_at(deadline + offset, fut.set_result, None)
        await fut
        start = now()
        record(start - deadline)
        work()
        nxt = max(k + 1, math.ceil((now() - t0) / h))
        res.missed += min(nxt, n) - (k + 1)
        k = nxt
    res.expected_ticks += n


class TelemetryLoad:
    """A background thread that encodes and compresses telemetry-like batches (holds the GIL)."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telemetry-load", daemon=True)
        self.cpu_s = 0.0
        self.batches = 0

    def _run(self) -> None:
        c0 = time.thread_time()
        k = 0
        while not self._stop.is_set():
            batch = [
                {"tick": k + i, "t": time.monotonic(), "x": [math.sin(k + j) for j in range(24)]}
                for i in range(20)
            ]
            zlib.compress(json.dumps(batch).encode(), 1)
            k += 20
            self.batches += 1
            self.cpu_s = time.thread_time() - c0
            time.sleep(0.002)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


async def bench(args: argparse.Namespace) -> tuple[list[Result], bool, bool]:
    h = args.period
    fifo_ok = try_realtime_priority()
    if fifo_ok:
        restore_normal_priority()
    clock = RealTimeClock()
    results: dict[str, Result] = {}
    runners: list[tuple[str, Callable[[Result], Awaitable[None]], bool]] = []
    if fifo_ok:
        runners.append(("engine+fifo", lambda r: slice_engine(clock, h, args.slice, r), True))
    runners += [
        ("engine", lambda r: slice_engine(clock, h, args.slice, r), False),
        ("asyncio.sleep", lambda r: slice_sleep(h, args.slice, r), False),
        ("call_at", lambda r: slice_call_at(h, args.slice, r), False),
    ]
    for name, _, _ in runners:
        results[name] = Result(name)
    rounds = max(1, math.ceil(args.seconds / args.slice))
    try:
        for r in range(rounds):
            order = runners[r % len(runners) :] + runners[: r % len(runners)]
            for name, runner, fifo in order:
                if fifo:
                    try_realtime_priority()
                w0, c0 = time.monotonic(), time.thread_time()
                try:
                    await runner(results[name])
                finally:
                    if fifo:
                        restore_normal_priority()
                results[name].wall_s += time.monotonic() - w0
                results[name].cpu_s += time.thread_time() - c0
            print(f"  round {r + 1}/{rounds} done", file=sys.stderr, flush=True)
    finally:
        uses_timerfd = clock.uses_timerfd
        clock.close()
    return [results[name] for name, _, _ in runners], fifo_ok, uses_timerfd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured s per variant")
    parser.add_argument("--period", type=float, default=0.005, help="tick period h [s]")
    parser.add_argument("--slice", type=float, default=5.0, help="slice length [s]")
    parser.add_argument("--load", action="store_true", help="run a telemetry-like thread")
    parser.add_argument(
        "--switch-interval", type=float, default=None, help="sys.setswitchinterval [s]"
    )
    parser.add_argument("--keep-cpu-awake", choices=[m.value for m in KeepAwakeMode], default="auto",
                        help="SCHED_IDLE spinners as `labctl run` starts them (auto: in a VM), for every variant")
    args = parser.parse_args()
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    load = TelemetryLoad() if args.load else None
    t_start = time.monotonic()
    if load is not None:
        load.start()
    awake = start_if_wanted(args.keep_cpu_awake)
    try:
        results, fifo_ok, uses_timerfd = asyncio.run(bench(args))
    finally:
        if awake is not None:
            awake.stop()
        if load is not None:
            load.stop()
    wall = time.monotonic() - t_start
    print(
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, h = {args.period * 1e3:g} ms, "
        f"{args.seconds:g} s per variant in {args.slice:g} s slices, "
        f"switch interval {sys.getswitchinterval() * 1e3:g} ms"
    )
    print(
        f"SCHED_FIFO: {'permitted, used by engine+fifo' if fifo_ok else 'not permitted'}; "
        f"waiter: {'timerfd + spin' if uses_timerfd else 'call_at + spin (no timerfd)'}; "
        f"CPUs kept awake: {'yes' if awake is not None else 'no'} (--keep-cpu-awake {args.keep_cpu_awake})"
    )
    if load is not None:
        share = 100 * load.cpu_s / wall
        print(f"load: telemetry thread, {share:.0f} % of a core")
    else:
        print("load: none")
    header = (
        f"{'variant':<14}{'ticks':>8}{'rate Hz':>9}{'median µs':>11}{'p99 µs':>9}"
        f"{'max µs':>9}{'>1 ms':>7}{'missed':>8}{'CPU %':>7}"
    )
    print(header)
    rows = {res.name: res.row() for res in results}
    for name, row in rows.items():
        print(
            f"{name:<14}{row['ticks']:>8}{row['rate_hz']:>9.1f}{row['median_us']:>11.0f}"
            f"{row['p99_us']:>9.0f}{row['max_us']:>9.0f}{row['over_1ms']:>7}"
            f"{row['missed']:>8}{row['cpu_pct']:>7.1f}"
        )
    base = rows["asyncio.sleep"]["p99_us"]
    for name in ("engine+fifo", "engine"):
        if name in rows:
            print(f"p99 ratio asyncio.sleep / {name}: {base / rows[name]['p99_us']:.1f}x")


if __name__ == "__main__":
    main()
