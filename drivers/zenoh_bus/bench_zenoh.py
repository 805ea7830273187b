"""Benchmark of the Zenoh link on loopback: command latency and CPU per robot.

    .venv/bin/python -m labctl.drivers.zenoh_bus.bench_zenoh --robots 1 3 --rate 200 --duration 10

For each robot count N: one host session listening on ``tcp/127.0.0.1:<free port>`` (scouting
off), N :class:`ZenohLink` objects sharing it, N robot processes connected to it. A 200 Hz
loop on absolute deadlines calls ``send`` then ``health`` for every link, as the daemon's tick
does. Reported:

* latency: ``link.send()`` → the robot process's Zenoh callback (the command's ``t`` is
  CLOCK_MONOTONIC at send, the robot subtracts it from its own CLOCK_MONOTONIC at receipt);
* round trip: send → the robot's acknowledging status back at the link (``health().round_trip_s``);
* cost of one ``send()`` and one ``health()`` call on the tick [µs];
* CPU: host process (the link side; includes the bench loop, minus a loop-only baseline) per
  robot, and each robot process (its own 200 Hz plant, pose and status publishing) [% of a core].
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time

from labctl.runtime.ports import RobotCommand

from .link import ZenohLink
from .options import ZenohLinkOptions


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


async def _ticks(rate: float, duration: float, body) -> None:
    loop = asyncio.get_running_loop()
    period = 1.0 / rate
    start = loop.time()
    k = 0
    while k * period < duration:
        body(k)
        k += 1
        delay = start + k * period - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)


async def _baseline_cpu(rate: float, duration: float) -> float:
    """CPU fraction of the bench loop alone (nothing sent)."""
    cpu0, t0 = time.process_time(), time.monotonic()
    await _ticks(rate, duration, lambda k: None)
    return (time.process_time() - cpu0) / (time.monotonic() - t0)


async def run_case(n: int, rate: float, duration: float, baseline: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    shared: dict = {}
    options = ZenohLinkOptions(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
    names = [f"R{i + 1}" for i in range(n)]
    links = [ZenohLink(name, options, shared) for name in names]
    for link in links:
        await link.open()
    tmp = tempfile.mkdtemp(prefix="bench_zenoh_")
    stats_paths = {name: os.path.join(tmp, f"{name}.json") for name in names}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", name, "--connect", endpoint,
             "--no-scouting", f"--pose={i * 0.5},0,0", "--stats-out", stats_paths[name]],
            stdout=subprocess.DEVNULL,
        )
        for i, name in enumerate(names)
    ]
    send_cost: list[float] = []
    health_cost: list[float] = []
    rtts: list[float] = []
    try:
        deadline = time.monotonic() + 30.0
        while not all(link.health().up for link in links):
            if time.monotonic() > deadline:
                raise RuntimeError("robots did not come up within 30 s")
            await asyncio.sleep(0.01)
        perf = time.perf_counter

        def tick(k: int) -> None:
            cmd = RobotCommand(k, k / rate, 0.05, 0.1, 1.4, 0.8)
            for link in links:
                t0 = perf()
                link.send(cmd)
                t1 = perf()
                health = link.health()
                t2 = perf()
                send_cost.append(t1 - t0)
                health_cost.append(t2 - t1)
                if health.round_trip_s is not None:
                    rtts.append(health.round_trip_s)

        cpu0, t0 = time.process_time(), time.monotonic()
        await _ticks(rate, duration, tick)
        host_cpu = (time.process_time() - cpu0) / (time.monotonic() - t0)
        sent = sum(link.sent for link in links)
        lost = sum(link.lost for link in links)
    finally:
        for link in links:
            await link.close()
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    latencies: list[float] = []
    robot_cpu: list[float] = []
    received = 0
    for path in stats_paths.values():
        with open(path) as f:
            data = json.load(f)
        latencies += data["latencies_s"]
        robot_cpu.append(data["cpu_s"] / data["wall_s"])
        received += data["rx"]
        os.remove(path)
    os.rmdir(tmp)
    return {
        "robots": n,
        "rate_hz": rate,
        "duration_s": duration,
        "sent": sent,
        "received": received,
        "lost_by_seq_ack": lost,
        "latency_median_ms": 1e3 * statistics.median(latencies),
        "latency_p99_ms": 1e3 * _pct(latencies, 0.99),
        "latency_max_ms": 1e3 * max(latencies),
        "round_trip_median_ms": 1e3 * statistics.median(rtts) if rtts else float("nan"),
        "round_trip_p99_ms": 1e3 * _pct(rtts, 0.99),
        "send_us_median": 1e6 * statistics.median(send_cost),
        "send_us_p99": 1e6 * _pct(send_cost, 0.99),
        "health_us_median": 1e6 * statistics.median(health_cost),
        "host_cpu_pct_total": 100 * host_cpu,
        "host_cpu_pct_per_robot": 100 * max(host_cpu - baseline, 0.0) / n,
        "robot_process_cpu_pct_mean": 100 * statistics.mean(robot_cpu),
    }


async def main_async(args: argparse.Namespace) -> list[dict]:
    baseline = await _baseline_cpu(args.rate, min(args.duration, 3.0))
    print(f"bench loop alone: {100 * baseline:.1f} % of a core", flush=True)
    results = []
    for n in args.robots:
        result = await run_case(n, args.rate, args.duration, baseline)
        results.append(result)
        print(json.dumps(result, indent=None), flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m labctl.drivers.zenoh_bus.bench_zenoh", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--rate", type=float, default=200.0)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--json-out", default=None)
    args = parser.parse_args(argv)
    results = asyncio.run(main_async(args))
    print()
    header = ("robots", "lat med", "lat p99", "rtt med", "send us", "host %/robot", "robot proc %")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (6, 8, 8, 8, 8, 12, 12))))
    for r in results:
        print(
            f"{r['robots']:>6} {r['latency_median_ms']:>6.3f}ms {r['latency_p99_ms']:>6.3f}ms "
            f"{r['round_trip_median_ms']:>6.3f}ms {r['send_us_median']:>8.1f} {r['host_cpu_pct_per_robot']:>12.2f} "
            f"{r['robot_process_cpu_pct_mean']:>12.2f}"
        )
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
