"""Missed ticks of the real-time daemon (sim drivers): SCHED_FIFO or not, CPUs kept awake or not.

    .venv/bin/python benchmarks/bench_missed.py [--seconds 60] [--rounds 2]
        [--variants fifo+awake,fifo,plain+awake,plain,fifo+qos]

Each variant runs the paper's experiment-1 profile through the Daemon on the RealTimeClock for
``--seconds`` and prints missed deadlines, ticks later than 1 ms, lateness p99 and max; the
variants alternate for ``--rounds`` rounds so the machine's bursts of stalls hit them alike.
``awake`` pins the tick thread to one CPU with a SCHED_IDLE spinner there (what ``labctl run
--keep-cpu-awake auto`` does in a VM, ``labctl.runtime.keepawake``); ``awake_all`` runs a
spinner on every CPU instead, the daemon not pinned; ``qos`` holds /dev/cpu_dma_latency at 0 (no deep idle
states) during the run.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import struct
from pathlib import Path

import yaml

from labctl.profile import parse_profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import RealTimeClock, restore_normal_priority, try_realtime_priority
from labctl.runtime.daemon import Daemon
from labctl.runtime.keepawake import CpuKeepAwake

PROFILE = Path(__file__).resolve().parent.parent / "profiles" / "paper-exp1-adrc.yaml"


def steal_s() -> float:
    """CPU time [s] the hypervisor took from this VM's vCPUs since boot (/proc/stat "steal")."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return math.nan
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else math.nan


def run_variant(variant: str, seconds: float) -> str:
    profile = parse_profile({**yaml.safe_load(PROFILE.read_text()), "duration_s": seconds})
    fifo = try_realtime_priority() if "fifo" in variant else not restore_normal_priority()
    qos_fd = None
    if "qos" in variant:
        try:
            qos_fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(qos_fd, struct.pack("i", 0))
        except OSError as exc:
            return f"{variant:10s} skipped: /dev/cpu_dma_latency: {exc.strerror}"
    awake = None
    if "awake_all" in variant:  # a spinner on every CPU, the daemon not pinned
        awake = CpuKeepAwake(sorted(os.sched_getaffinity(0)), pin_caller=False).start()
    elif "awake" in variant:  # what `labctl run --keep-cpu-awake auto` does in a VM
        awake = CpuKeepAwake().start()
    steal0 = steal_s()
    clock = RealTimeClock()
    try:
        source, links, _ = build_drivers(profile, clock)
        outcome = asyncio.run(Daemon(profile, clock, source, links, install_signal_handlers=False).run())
    finally:
        clock.close()
        if awake is not None:
            awake.stop()
        if qos_fd is not None:
            os.close(qos_fd)
        restore_normal_priority()
    s = outcome.stats
    stolen = steal_s() - steal0
    return (
        f"{variant:15s} fifo={fifo!s:5s} ticks {s.ticks:6d}  missed {s.missed:3d}  late>1ms {s.late_over_threshold:3d}  "
        f"lateness p99 {s.lateness_p99_s * 1e6:6.0f} us  max {s.lateness_max_s * 1e6:6.0f} us  "
        f"steal {stolen * 1e3:5.0f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--variants", default="fifo+awake,fifo")
    args = parser.parse_args()
    for r in range(args.rounds):
        for variant in args.variants.split(","):
            print(f"round {r + 1}: " + run_variant(variant.strip(), args.seconds), flush=True)


if __name__ == "__main__":
    main()
