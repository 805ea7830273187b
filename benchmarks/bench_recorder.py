"""Tick lateness of the real-time daemon with the session recorder on and off (issue 14.3).

    .venv/bin/python benchmarks/bench_recorder.py                  # 6 rounds of 10 s slices
    .venv/bin/python benchmarks/bench_recorder.py --rounds 10 --slice 20

The daemon runs in-process on ``RealTimeClock`` with the sim drivers of
``profiles/paper-exp1-adrc.yaml`` at its 5 ms tick, as `labctl run` runs it (slices as in
``bench_telemetry.py``, whose slice runner this reuses). Each round runs one slice with the
recorder off and one with it on, the order alternating between rounds, so machine noise hits
both alike. Printed: per variant the median over rounds of the slice's p99 and max lateness,
missed ticks and recorder drops; then the median of the per-round ratio p99(on) / p99(off)
(the issue's target: ≤ 1.2).

``--sim-rounds N`` also runs `labctl sim paper-exp1-adrc --json` (the 30 s experiment) N times
with the session log on and off, interleaved, each a child process, and prints the median
real-time factor of the simulation (its ``realtime_factor``: the loop, the log handed over
included) and the median end-to-end wall time of the command (the issue's targets: ≥ 100×
with the log on; ≤ 0.5 s end to end).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import time
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_telemetry import Result, run_slice  # noqa: E402  (the shared slice runner)

from labctl.runtime.clock import restore_normal_priority, try_realtime_priority  # noqa: E402
from labctl.runtime.keepawake import KeepAwakeMode, start_if_wanted  # noqa: E402

VARIANTS = ("off", "recorder")


async def bench(args: argparse.Namespace, workdir: Path) -> dict[str, list[dict[str, float]]]:
    per_round: dict[str, list[dict[str, float]]] = {v: [] for v in VARIANTS}
    results = {v: Result(v) for v in VARIANTS}
    for r in range(args.rounds):
        for v in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):
            res = results[v]
            first, missed, drops = len(res.lateness), res.missed, res.hub_drops
            await run_slice(v, args, res, workdir, r)
            lat = np.array(res.lateness[first:], dtype=np.float64)  # a copy: the array grows on
            for failure in res.failures:
                print(f"  {v}: {failure}", file=sys.stderr)
            res.failures.clear()
            if not len(lat):
                continue
            per_round[v].append({"p99": float(np.quantile(lat, 0.99)), "max": float(np.max(lat)),
                                 "median": float(np.median(lat)), "missed": res.missed - missed,
                                 "drops": res.hub_drops - drops, "ticks": len(lat)})
        print(f"  round {r + 1}/{args.rounds}: p99 off {per_round['off'][-1]['p99'] * 1e6:.0f} µs, "
              f"on {per_round['recorder'][-1]['p99'] * 1e6:.0f} µs", file=sys.stderr, flush=True)
    return per_round


def sim_rounds(rounds: int, workdir: Path) -> None:
    """`labctl sim` of the 30 s experiment with the log on and off, interleaved child processes."""
    rtf: dict[str, list[float]] = {"on": [], "off": []}
    wall: dict[str, list[float]] = {"on": [], "off": []}
    cpu: dict[str, list[float]] = {"on": [], "off": []}
    for r in range(rounds):
        for v in (("on", "off") if r % 2 == 0 else ("off", "on")):
            out = workdir / f"sim-{v}-{r}"
            t0 = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "labctl", "sim", "paper-exp1-adrc", "--out", str(out), "-q",
                                     "--json", "--record" if v == "on" else "--no-record"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            stdout, stderr = proc.stdout.read(), proc.stderr.read()  # type: ignore[union-attr]
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            wall[v].append(time.perf_counter() - t0)
            cpu[v].append(usage.ru_utime + usage.ru_stime)
            if proc.returncode != 0:
                print(f"  sim {v}: exit {proc.returncode}: {stderr.strip()[-200:]}", file=sys.stderr)
                continue
            rtf[v].append(float(json.loads(stdout)["sessions"][0]["realtime_factor"]))
    print(f"labctl sim paper-exp1-adrc (30 s), {rounds} interleaved rounds (medians):")
    for v in ("off", "on"):
        print(f"  session log {v:<4} simulation {np.median(rtf[v]):6.0f}x real time   "
              f"end to end {np.median(wall[v]):6.2f} s   CPU {np.median(cpu[v]):6.2f} s (the writer process included)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--slice", type=float, default=10.0, help="slice length [s]")
    parser.add_argument("--no-fifo", dest="fifo", action="store_false", help="do not try SCHED_FIFO")
    parser.add_argument("--keep-cpu-awake", choices=[m.value for m in KeepAwakeMode], default="auto")
    parser.add_argument("--sim-rounds", type=int, default=0, help="also time `labctl sim` with the log on/off")
    args = parser.parse_args()
    args.target, args.port, args.warmup = "save", 0, 0.0  # what run_slice reads (no Rerun here)
    if args.sim_rounds:
        with tempfile.TemporaryDirectory(prefix="bench-recorder-sim-") as tmp:
            sim_rounds(args.sim_rounds, Path(tmp))
    if args.rounds <= 0:
        return
    fifo_ok = try_realtime_priority()
    if fifo_ok:
        restore_normal_priority()
    awake = start_if_wanted(args.keep_cpu_awake)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
            per_round = asyncio.run(bench(args, Path(tmp)))
    finally:
        if awake is not None:
            awake.stop()
    print(f"python {platform.python_version()}, {os.cpu_count()} CPUs (shared: noisy), h = 5 ms, "
          f"{args.rounds} rounds x {args.slice:g} s per variant; SCHED_FIFO "
          f"{'used' if fifo_ok and args.fifo else 'not used'}; CPUs kept awake: {'yes' if awake else 'no'}")
    print(f"{'variant':<10}{'ticks':>8}{'median µs':>11}{'p99 µs':>9}{'max µs':>9}{'missed':>8}{'drops':>7}"
          "   (medians over rounds)")
    for v in VARIANTS:
        rows = per_round[v]

        def med(key: str, rows=rows) -> float:
            return float(np.median([row[key] for row in rows]))

        print(f"{v:<10}{sum(row['ticks'] for row in rows):>8}{med('median') * 1e6:>11.1f}{med('p99') * 1e6:>9.1f}"
              f"{med('max') * 1e6:>9.0f}{med('missed'):>8.0f}{med('drops'):>7.0f}")
    ratios = [on["p99"] / off["p99"] for on, off in zip(per_round["recorder"], per_round["off"])]
    verdict = "within 1.2x" if np.median(ratios) <= 1.2 else "NOT within 1.2x"
    print(f"p99 on / off: median of per-round ratios {np.median(ratios):.2f} ({verdict}); per round "
          + " ".join(f"{x:.2f}" for x in ratios))


if __name__ == "__main__":
    main()
