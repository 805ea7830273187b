"""Tick lateness with Rerun off, streaming to a gRPC server (``serve``) and saving an ``.rrd``
(``save``), side by side in interleaved rounds of the same run.

    .venv/bin/python benchmarks/bench_rerun_lateness.py                  # 8 rounds of 5 s slices
    .venv/bin/python benchmarks/bench_rerun_lateness.py --rounds 12 --slice 5

Each round runs one fresh real-time daemon slice per variant (``bench_telemetry.run_slice``:
RealTimeClock, the sim drivers of paper-exp1-adrc, h = 5 ms, SCHED_FIFO when the OS permits),
the order rotating every round (off, serve, save; serve, save, off; …) so the machine's noise
hits every variant alike. Per variant: the median over rounds of each slice's p99 and max
lateness, missed ticks (total), drops, and the ratio of its median p99 to off's, plus the
median of the per-round ratios (each on-slice against the off-slice of its own round). The
issue's target: ratio ≤ 1.10. The machine's load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_telemetry import Result, run_slice

from labctl.runtime.clock import restore_normal_priority, try_realtime_priority
from labctl.runtime.keepawake import KeepAwakeMode, start_if_wanted

VARIANTS = ("off", "serve", "save")


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


async def bench(args: argparse.Namespace, workdir: Path) -> dict[str, list[dict]]:
    """variant → per-round {p99_us, max_us, missed, drops}."""
    rounds: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for r in range(args.rounds):
        order = VARIANTS[r % 3:] + VARIANTS[: r % 3]
        for v in order:
            res = Result(v)
            slice_args = copy.copy(args)
            slice_args.target = "save" if v == "save" else "serve"
            await run_slice("off" if v == "off" else "rerun", slice_args, res, workdir, r)
            lat = np.frombuffer(res.lateness, dtype=np.float64)
            rounds[v].append({"p99_us": float(np.quantile(lat, 0.99)) * 1e6 if len(lat) else math.nan,
                              "max_us": float(lat.max()) * 1e6 if len(lat) else math.nan,
                              "missed": res.missed, "drops": res.hub_drops + res.send_drops,
                              "failures": res.failures})
        print(f"  round {r + 1}/{args.rounds} ({', '.join(order)}), load {_loadavg()}", file=sys.stderr, flush=True)
    return rounds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--slice", type=float, default=5.0, help="slice length [s]")
    parser.add_argument("--port", type=int, default=9877, help="gRPC port of the serve variant")
    parser.add_argument("--warmup", type=float, default=1.5, help="s between starting the writer and the slice")
    parser.add_argument("--no-fifo", dest="fifo", action="store_false", help="do not try SCHED_FIFO")
    parser.add_argument("--keep-cpu-awake", choices=[m.value for m in KeepAwakeMode], default="auto")
    args = parser.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    fifo_ok = try_realtime_priority()
    if fifo_ok:
        restore_normal_priority()
    awake = start_if_wanted(args.keep_cpu_awake)
    load_before = _loadavg()
    try:
        with tempfile.TemporaryDirectory(prefix="bench-rerun-lateness-") as tmp:
            rounds = asyncio.run(bench(args, Path(tmp)))
    finally:
        if awake is not None:
            awake.stop()
    print(f"{args.rounds} rounds × {args.slice:g} s slices per variant, h = 5 ms, {os.cpu_count()} CPUs; "
          f"SCHED_FIFO {'used' if fifo_ok and args.fifo else 'not used'}; load average {load_before} → {_loadavg()}")
    print(f"{'variant':<8}{'median p99 µs':>15}{'median max µs':>15}{'missed':>8}{'drops':>7}"
          f"{'p99 / off':>11}{'median of round ratios':>24}")
    off = np.array([x["p99_us"] for x in rounds["off"]])
    for v in VARIANTS:
        p99 = np.array([x["p99_us"] for x in rounds[v]])
        mx = np.array([x["max_us"] for x in rounds[v]])
        ratio = np.median(p99) / np.median(off)
        paired = np.median(p99 / off)
        verdict = "" if v == "off" else (" within 10 %" if ratio <= 1.10 else " NOT within 10 %")
        print(f"{v:<8}{np.median(p99):>15.0f}{np.median(mx):>15.0f}{sum(x['missed'] for x in rounds[v]):>8}"
              f"{sum(x['drops'] for x in rounds[v]):>7}{ratio:>11.2f}{paired:>24.2f}{verdict}")
        for x in rounds[v]:
            for failure in x["failures"]:
                print(f"  {v}: {failure}")
    print("p99 per round [µs]: " + "; ".join(f"{v} " + " ".join(f"{x['p99_us']:.0f}" for x in rounds[v])
                                           for v in VARIANTS))
    print("max per round [µs]: " + "; ".join(f"{v} " + " ".join(f"{x['max_us']:.0f}" for x in rounds[v])
                                           for v in VARIANTS))


if __name__ == "__main__":
    main()
