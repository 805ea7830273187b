"""Benchmark of the mocap pose source's transport: ``python -m labctl.drivers.mocap.bench_mocap``.

Runs motioncapture's ``mock`` backend in the real child process for ``--seconds`` (10) at
``--hz`` (200, the paper's VICON rate) with ``--bodies`` (4) bodies, while an asyncio loop
plays the daemon's tick: ``latest()`` every 5 ms on absolute deadlines. Reports

* child → parent latency: the child's ``time.monotonic()`` right after ``waitForNextFrame``
  returned, to the parent's right after ``os.read`` returned (one CLOCK_MONOTONIC on Linux);
  this is encoding + pipe + thread wake-up + GIL acquisition;
* frame → tick age: how old the newest frame is when the tick takes it (bounded by the tick);
* CPU of the child process, the parent's reader thread, and the whole parent process
  (the last includes the emulated tick loop), as % of one core;
* the cost of one ``latest()`` call.

Measured on the 2-vCPU VM with other work running (load average 1.6-3.4)::

    4 bodies, tick loop        latency median 0.135 ms  p99 1.8 ms   child 3.1 %  reader 1.9 %  parent 12.2 %
    4 bodies, idle parent      latency median 0.15 ms   p99 1.2 ms   child 3.3 %  reader 2.2 %  parent 2.6 %
    20 bodies, tick loop       latency median 0.47 ms   p99 4.5 ms   child 4.8 %  reader 2.8 %  parent 12.8 %

"parent" with the tick loop is dominated by RealTimeClock's final spin, not by this driver.
The mock at 200 Hz gives ~185 frames/s (it sleeps 1/f after each frame's work).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import resource
import statistics
import time

from labctl.drivers.mocap.source import MocapPoseSource, MocapSourceOptions
from labctl.runtime.clock import RealTimeClock

_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_of(path: str) -> float:
    """utime + stime [s] from a /proc/.../stat file."""
    with open(path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


async def bench(seconds: float, hz: int, n_bodies: int, tick_s: float) -> dict[str, float]:
    bodies = {
        f"robot{i}": (0.1 * i, -0.2 * i, 0.05, math.cos(0.1 * i), 0.0, 0.0, math.sin(0.1 * i)) for i in range(n_bodies)
    }
    clock = RealTimeClock()
    source = MocapPoseSource(MocapSourceOptions(system="mock", mock_bodies=bodies, mock_frequency_hz=hz), clock)
    await source.start()
    try:
        deadline = time.monotonic() + 10.0
        while source.state != "streaming":
            if time.monotonic() > deadline:
                raise RuntimeError(f"no frames: {source.status}")
            await asyncio.sleep(0.01)
        source.latencies.clear()
        pid = source.child_pid
        tid = source._thread.native_id
        child0 = _cpu_of(f"/proc/{pid}/stat")
        thread0 = _cpu_of(f"/proc/self/task/{tid}/stat")
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        frames0 = source.frames_received
        wall0 = time.monotonic()
        ages: list[float] = []
        calls: list[float] = []
        k = 0
        t_next = clock.now()
        while tick_s <= 0.0 and time.monotonic() - wall0 < seconds:  # idle parent: transport alone
            await asyncio.sleep(0.05)
        while tick_s > 0.0 and time.monotonic() - wall0 < seconds:
            k += 1
            t_next += tick_s
            await clock.sleep_until(t_next)
            a = time.perf_counter()
            frame = source.latest()
            calls.append(time.perf_counter() - a)
            if frame is not None:
                ages.append(clock.now() - frame.receive_time)
        wall = time.monotonic() - wall0
        child_cpu = _cpu_of(f"/proc/{pid}/stat") - child0
        thread_cpu = _cpu_of(f"/proc/self/task/{tid}/stat") - thread0
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        parent_cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        lat = list(source.latencies)
        frames = source.frames_received - frames0
        return {
            "seconds": wall,
            "frames": frames,
            "frame_rate_hz": frames / wall,
            "dropped_in_child": source.frames_dropped,
            "restarts": source.restarts,
            "ticks": k,
            "latency_median_ms": statistics.median(lat) * 1e3,
            "latency_p99_ms": _pct(lat, 0.99) * 1e3,
            "latency_max_ms": max(lat) * 1e3,
            "age_at_tick_median_ms": statistics.median(ages) * 1e3 if ages else math.nan,
            "age_at_tick_p99_ms": _pct(ages, 0.99) * 1e3,
            "child_cpu_pct": 100.0 * child_cpu / wall,
            "reader_thread_cpu_pct": 100.0 * thread_cpu / wall,
            "parent_process_cpu_pct_incl_tick_loop": 100.0 * parent_cpu / wall,
            "latest_call_median_us": statistics.median(calls) * 1e6 if calls else math.nan,
            "latest_call_p99_us": _pct(calls, 0.99) * 1e6,
        }
    finally:
        await source.close()
        clock.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--hz", type=int, default=200)
    parser.add_argument("--bodies", type=int, default=4)
    parser.add_argument("--tick-ms", type=float, default=5.0, help="0: no tick loop (idle parent)")
    args = parser.parse_args()
    result = asyncio.run(bench(args.seconds, args.hz, args.bodies, args.tick_ms / 1e3))
    print(f"mocap mock backend, {args.hz} Hz, {args.bodies} bodies, tick {args.tick_ms:g} ms, {args.seconds:g} s")
    for key, value in result.items():
        print(f"  {key:40s} {value:10.3f}" if isinstance(value, float) else f"  {key:40s} {value:10d}")


if __name__ == "__main__":
    main()
