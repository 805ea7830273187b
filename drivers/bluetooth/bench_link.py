"""Benchmark of the Bluetooth link over socat pty pairs against emulator processes.

    python -m labctl.drivers.bluetooth.bench_link [--robots 1 3] [--rate 200] [--duration 10] [--json FILE]

For each robot count N: N pty pairs, N emulator processes, N :class:`BluetoothLink` on one
asyncio loop ticking at ``--rate`` on absolute deadlines, one ``send()`` per robot per tick.
Reports, per N:

* command latency from ``send()`` to the emulator's receipt (the COMMAND's sender time is
  CLOCK_MONOTONIC µs, which the emulator on the same machine reads too): median, p99, max;
* commands applied by the emulators / commands sent;
* the cost of one ``send()`` call (median, p99) and the host process CPU per robot
  (process time over wall time, divided by N: tick loop, links, STATUS decoding);
* the emulators' CPU (each a separate process, for reference).

A pty is not a Bluetooth radio: these figures bound the software's share of the latency.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labctl.core.control import WheelGeometry
from labctl.drivers.bluetooth.link import BluetoothLink, BluetoothLinkOptions
from labctl.runtime.ports import RobotCommand


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.01)


async def _ticks(links: list[BluetoothLink], rate: float, duration: float) -> tuple[list[float], int]:
    geometry = WheelGeometry(0.045, 0.25, 30.0)
    h = 1.0 / rate
    n_ticks = int(duration * rate)
    costs: list[float] = []
    right, left = geometry.to_wheels(0.05, 0.1)
    start = time.monotonic() + 0.05
    for k in range(n_ticks):
        delay = start + k * h - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        command = RobotCommand(k, k * h, 0.05, 0.1, right, left)
        for link in links:
            t0 = time.perf_counter()
            link.send(command)
            costs.append(time.perf_counter() - t0)
    return costs, n_ticks


async def _run_links(ports: list[Path], rate: float, duration: float) -> dict:
    links = [BluetoothLink(f"R{i + 1}", BluetoothLinkOptions(port=str(p), robot_id=i + 1)) for i, p in enumerate(ports)]
    for link in links:
        await link.open()
    try:
        deadline = time.monotonic() + 20
        while not all(link.health().up for link in links):
            if time.monotonic() > deadline:
                raise RuntimeError("links did not come up: " + "; ".join(link.health().detail for link in links))
            await asyncio.sleep(0.02)
        cpu0, wall0 = time.process_time(), time.monotonic()
        costs, n_ticks = await _ticks(links, rate, duration)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        deadline = time.monotonic() + 2.0  # let the last commands arrive before closing
        while time.monotonic() < deadline and any(link.seq_ack != link.last_seq for link in links):
            await asyncio.sleep(0.01)
        healths = [link.health() for link in links]
    finally:
        for link in links:
            await link.close()
    return {
        "ticks": n_ticks,
        "wall_s": wall,
        "host_cpu_per_robot_pct": 100.0 * cpu / wall / len(links),
        "send_median_us": statistics.median(costs) * 1e6,
        "send_p99_us": _percentile(costs, 0.99) * 1e6,
        "round_trip_ms": [round((h.round_trip_s or float("nan")) * 1e3, 3) for h in healths],
        "lost": [h.lost for h in healths],
    }


def bench(n_robots: int, rate: float, duration: float, socat: str) -> dict:
    procs: list[subprocess.Popen] = []
    emulators: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="bench_link_") as tmp:
        d = Path(tmp)
        try:
            hosts = []
            for i in range(n_robots):
                host, robot = d / f"host{i}", d / f"robot{i}"
                procs.append(
                    subprocess.Popen(
                        [socat, f"pty,raw,echo=0,link={host}", f"pty,raw,echo=0,link={robot}"],
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
                _wait(lambda: host.exists() and robot.exists(), 10, "socat")
                emulators.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "labctl.drivers.bluetooth.emulator", "--port", str(robot),
                         "--robot-id", str(i + 1), "--receipt-log", str(d / f"receipts{i}.txt")],
                        stdout=subprocess.DEVNULL,
                    )
                )
                hosts.append(host)
            cpu_before = [_proc_cpu_s(e.pid) for e in emulators]
            result = asyncio.run(_run_links(hosts, rate, duration))
            emulator_cpu = [
                100.0 * (_proc_cpu_s(e.pid) - c) / result["wall_s"] for e, c in zip(emulators, cpu_before)
            ]
        finally:
            for p in emulators + procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in emulators + procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
        latencies: list[float] = []
        applied = 0
        for i in range(n_robots):
            for line in (d / f"receipts{i}.txt").read_text().splitlines():
                _, sent_us, received_us = map(int, line.split())
                latencies.append(((received_us - sent_us) & 0xFFFFFFFF) / 1000.0)
                applied += 1
    sent = result["ticks"] * n_robots
    return {
        "robots": n_robots,
        "rate_hz": rate,
        "duration_s": duration,
        "commands_sent": sent,
        "commands_applied": applied,
        "latency_median_ms": statistics.median(latencies),
        "latency_p99_ms": _percentile(latencies, 0.99),
        "latency_max_ms": max(latencies),
        **{k: v for k, v in result.items() if k not in ("ticks", "wall_s")},
        "emulator_cpu_pct": [round(c, 1) for c in emulator_cpu],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--rate", type=float, default=200.0, help="ticks per second")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per robot count")
    parser.add_argument("--json", default="", help="also write the results to this file")
    args = parser.parse_args(argv)
    socat = shutil.which("socat")
    if socat is None:
        print("socat is not installed (Debian package socat); nothing to measure", file=sys.stderr)
        return 2
    results = []
    for n in args.robots:
        r = bench(n, args.rate, args.duration, socat)
        results.append(r)
        print(
            f"{n} robot(s) at {r['rate_hz']:g} Hz for {r['duration_s']:g} s: "
            f"latency send()->robot median {r['latency_median_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms, "
            f"max {r['latency_max_ms']:.3f} ms; applied {r['commands_applied']}/{r['commands_sent']}; "
            f"send() median {r['send_median_us']:.1f} us, p99 {r['send_p99_us']:.1f} us; "
            f"host CPU {r['host_cpu_per_robot_pct']:.2f} % of a core per robot; "
            f"emulator CPU {r['emulator_cpu_pct']} %; round trip {r['round_trip_ms']} ms; lost {r['lost']}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
