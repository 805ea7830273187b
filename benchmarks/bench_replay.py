"""Replay speed: read a recorded session and verify every command bit for bit, repeated.

    .venv/bin/python benchmarks/bench_replay.py [SESSION] [--repeats 15]

Without SESSION, the paper's 30 s three-robot experiment 1 is simulated into a temporary
session first (the same log ``labctl sim`` writes). Prints median and p99 wall time of
reading (``read_session``), of verifying (``verify``) and of both, and the real-time factor
of both together (target: ≥ 100×).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from labctl.cli import resolve_profile
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.session.replay import verify
from labctl.sim.experiment import simulate


def record_sim_session(folder: Path) -> Path:
    profile = resolve_profile("paper-exp1-adrc")
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="benchmark")
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", nargs="?", type=Path)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="labctl-bench-replay-") as tmp:
        folder = args.session or record_sim_session(Path(tmp) / "exp1")
        size = (folder / "log.mcap").stat().st_size
        reads, verifies = [], []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            session = read_session(folder)
            t1 = time.perf_counter()
            result = verify(session)
            t2 = time.perf_counter()
            if not result.identical:
                raise SystemExit(f"replay diverged: {result.divergence}")
            reads.append(t1 - t0)
            verifies.append(t2 - t1)
        reads, verifies = np.array(reads[1:]), np.array(verifies[1:])  # the first run warms caches
        total = reads + verifies
        print(f"session {folder}: {session.duration_s:.1f} s, {result.ticks} ticks, {result.commands} commands, "
              f"log {size / 1e6:.1f} MB; {args.repeats} repeats")
        for label, values in (("read", reads), ("verify", verifies), ("read+verify", total)):
            print(f"  {label:12s} median {np.median(values) * 1e3:7.1f} ms   p99 {np.quantile(values, 0.99) * 1e3:7.1f} ms")
        print(f"  -> {session.duration_s / np.median(total):.0f}x real time (median), "
              f"{session.duration_s / np.quantile(total, 0.99):.0f}x at p99; every command reproduced bit for bit")


if __name__ == "__main__":
    main()
