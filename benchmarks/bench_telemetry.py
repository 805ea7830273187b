"""Tick lateness of the real-time daemon with telemetry off, with Rerun streaming, and with the
session recorder + Rerun, measured side by side in one run.

    .venv/bin/python benchmarks/bench_telemetry.py                    # 20 s per variant
    .venv/bin/python benchmarks/bench_telemetry.py --seconds 60 --target save

Each variant runs the daemon on ``RealTimeClock`` (timerfd + spin; the loop under SCHED_FIFO
when the OS permits) with the sim drivers of ``profiles/paper-exp1-adrc.yaml``, at the
profile's 5 ms tick. Variants alternate in slices of ``--slice`` seconds, rotating the order
every round, so machine noise hits them alike. Each slice is a fresh daemon run; a Rerun
writer is started ``--warmup`` seconds before its slice (its process imports rerun meanwhile)
and is waited for after it. Rerun streams at full rate (every tick, every series):

- ``serve``: a gRPC server on 127.0.0.1 (no viewer attached; the server buffers);
- ``save``: an ``.rrd`` file in a temporary folder.

Printed per variant: ticks, lateness median / p99 / max, ticks over 1 ms late, missed ticks,
telemetry drops (hub queue + Rerun send buffer), the Rerun writer's CPU during the slices (% of
one core, start-up and shutdown excluded), and the ratio of p99
with Rerun over p99 with telemetry off (the issue's target: within 10 %, i.e. ≤ 1.10).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import platform
import sys
import tempfile
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from labctl.profile import Profile, parse_profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import RealTimeClock, restore_normal_priority, try_realtime_priority
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.runtime.keepawake import KeepAwakeMode, start_if_wanted
from labctl.session.recorder import SessionRecorder
from labctl.telemetry.rerun import RerunTarget, RerunTelemetry

PROFILE = Path(__file__).resolve().parent.parent / "profiles" / "paper-exp1-adrc.yaml"


@dataclass
class Result:
    """All slices of one variant; times in seconds."""

    name: str
    lateness: array = field(default_factory=lambda: array("d"))
    missed: int = 0
    hub_drops: int = 0
    send_drops: int = 0
    writer_cpu_s: float = 0.0
    wall_s: float = 0.0
    slice_p99_s: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    def row(self) -> dict[str, float]:
        lat = np.frombuffer(self.lateness, dtype=np.float64) if len(self.lateness) else np.array([math.nan])
        med, p99 = (float(x) for x in np.quantile(lat, (0.5, 0.99)))
        return {
            "ticks": len(self.lateness),
            "median_us": med * 1e6,
            "p99_us": p99 * 1e6,
            "max_us": float(np.max(lat)) * 1e6,
            "over_1ms": int(np.count_nonzero(lat > 1e-3)),
            "missed": self.missed,
            "drops": self.hub_drops + self.send_drops,
            "writer_cpu_pct": 100.0 * self.writer_cpu_s / self.wall_s if self.wall_s else math.nan,
        }


def load_profile(seconds: float) -> Profile:
    data = yaml.safe_load(PROFILE.read_text())
    data["duration_s"] = seconds
    return parse_profile(data, PROFILE.stem)


def process_cpu_s(pid: int) -> float:
    """CPU time [s] of a live process (all its threads), from /proc; NaN if unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def run_slice(variant: str, args: argparse.Namespace, res: Result, workdir: Path, k: int) -> None:
    profile = load_profile(args.slice)
    consumers = []
    sink = None
    if variant in ("rerun", "recorder+rerun"):
        path = workdir / f"{variant}-{k}.rrd" if args.target == "save" else None
        target = (RerunTarget(mode="save", path=path) if args.target == "save"
                  else RerunTarget(mode="serve", host="127.0.0.1", port=args.port))
        sink = RerunTelemetry(profile, target, recording_name=f"bench {variant} {k}")
        sink.start()
        await asyncio.sleep(args.warmup)
        consumers.append(sink)
    if variant in ("recorder", "recorder+rerun"):
        consumers.append(SessionRecorder(workdir / f"session-{variant}-{k}", profile, "bench"))
    clock = RealTimeClock()
    first = len(res.lateness)
    pid = sink._proc.pid if sink is not None and sink._proc is not None else None
    cpu = [process_cpu_s(pid) if pid is not None else math.nan, math.nan]
    if sink is not None:
        close = sink.close

        def close_after_reading_cpu() -> None:
            cpu[1] = process_cpu_s(pid) if pid is not None else math.nan
            close()

        sink.close = close_after_reading_cpu  # type: ignore[method-assign]
    try:
        source, links, _ = build_drivers(profile, clock)
        daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=consumers)
        record = res.lateness.append
        on_tick = daemon._on_tick

        def probe(tick: int, lateness_s: float) -> None:
            record(lateness_s)
            on_tick(tick, lateness_s)

        daemon._on_tick = probe  # type: ignore[method-assign]
        fifo = args.fifo and try_realtime_priority()
        w0 = time.monotonic()
        try:
            outcome = await daemon.run()
        finally:
            if fifo:
                restore_normal_priority()
        res.wall_s += time.monotonic() - w0
    finally:
        clock.close()
    lat = np.frombuffer(res.lateness, dtype=np.float64)[first:]
    res.slice_p99_s.append(float(np.quantile(lat, 0.99)) if len(lat) else math.nan)
    if outcome.exit_code != EXIT_OK:
        res.failures.append(outcome.reason)
    if outcome.stats is not None:
        res.missed += outcome.stats.missed
    res.hub_drops += sum(outcome.telemetry_drops.values())
    if sink is not None:
        res.writer_cpu_s += cpu[1] - cpu[0]  # steady state: after start-up, before shutdown
        res.send_drops += sink.send_drops
        if not sink.wait_closed(30):
            res.failures.append("Rerun writer did not finish within 30 s")
        if args.target == "save" and sink.target.path is not None:
            sink.target.path.unlink(missing_ok=True)


async def bench(args: argparse.Namespace, workdir: Path) -> list[Result]:
    variants = args.variants
    results = {v: Result(v) for v in variants}
    rounds = max(1, math.ceil(args.seconds / args.slice))
    for r in range(rounds):
        order = variants[r % len(variants):] + variants[: r % len(variants)]
        for v in order:
            await run_slice(v, args, results[v], workdir, r)
        print(f"  round {r + 1}/{rounds} done", file=sys.stderr, flush=True)
    return [results[v] for v in variants]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured s per variant")
    parser.add_argument("--slice", type=float, default=5.0, help="slice length [s]")
    parser.add_argument("--target", choices=("serve", "save"), default="serve")
    parser.add_argument("--port", type=int, default=9877, help="gRPC port for --target serve")
    parser.add_argument("--warmup", type=float, default=1.5, help="s between starting the writer and the slice")
    parser.add_argument("--variants", default="off,rerun,recorder,recorder+rerun",
                        help="comma list of off, rerun, recorder, recorder+rerun")
    parser.add_argument("--no-fifo", dest="fifo", action="store_false", help="do not try SCHED_FIFO")
    parser.add_argument("--keep-cpu-awake", choices=[m.value for m in KeepAwakeMode], default="auto",
                        help="SCHED_IDLE spinners as `labctl run` starts them (auto: in a VM)")
    args = parser.parse_args()
    args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    fifo_ok = try_realtime_priority()
    if fifo_ok:
        restore_normal_priority()
    awake = start_if_wanted(args.keep_cpu_awake)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-telemetry-") as tmp:
            results = asyncio.run(bench(args, Path(tmp)))
    finally:
        if awake is not None:
            awake.stop()
    print(
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, h = 5 ms, "
        f"{args.seconds:g} s per variant in {args.slice:g} s slices, Rerun target: {args.target}"
    )
    print(f"SCHED_FIFO: {'used' if fifo_ok and args.fifo else 'not used'}; "
          f"CPUs kept awake: {'yes' if awake is not None else 'no'} (--keep-cpu-awake {args.keep_cpu_awake})")
    print(f"{'variant':<16}{'ticks':>7}{'median µs':>11}{'p99 µs':>9}{'max µs':>9}{'>1 ms':>7}"
          f"{'missed':>8}{'drops':>7}{'writer CPU %':>14}")
    rows = {}
    for res in results:
        row = rows[res.name] = res.row()
        cpu = f"{row['writer_cpu_pct']:.1f}" if res.writer_cpu_s else "-"
        print(f"{res.name:<16}{row['ticks']:>7}{row['median_us']:>11.0f}{row['p99_us']:>9.0f}"
              f"{row['max_us']:>9.0f}{row['over_1ms']:>7}{row['missed']:>8}{row['drops']:>7}{cpu:>14}")
        for failure in res.failures:
            print(f"  {res.name}: {failure}")
    by_name = {r.name: r for r in results}
    if "off" in rows:
        base = rows["off"]["p99_us"]
        for name in rows:
            if name != "off":
                ratio = rows[name]["p99_us"] / base
                verdict = "within 10 %" if ratio <= 1.10 else "NOT within 10 %"
                paired = np.median(np.array(by_name[name].slice_p99_s) / np.array(by_name["off"].slice_p99_s))
                print(f"p99 {name} / off: {ratio:.2f} ({verdict}); median of per-round ratios {paired:.2f}")
        print("p99 per slice [µs]: " + "; ".join(
            f"{r.name} " + " ".join(f"{x * 1e6:.0f}" for x in r.slice_p99_s) for r in results))


if __name__ == "__main__":
    main()
