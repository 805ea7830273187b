"""Replay speed: read a recorded session and verify every command bit for bit, repeated.

    .venv/bin/python benchmarks/bench_replay.py [SESSION] [--repeats 15] [--duration 30] [--e2e 3]

Without SESSION, the paper's three-robot experiment 1 is simulated (``--duration`` seconds) into
a temporary session first (the same log ``labctl sim`` writes). Prints median and p99 of reading
(``read_session``), of verifying (``verify``) and of both, in wall and CPU time of the process
(CPU is what holds on a loaded machine), and the real-time factor of both together; with
``--e2e N``, also N runs of the whole ``labctl replay SESSION`` command (python start and
imports included; CPU of the child process). Target: ≥ 100× end to end for sessions ≥ 60 s.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from labctl.cli import resolve_profile
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.session.replay import verify
from labctl.sim.experiment import simulate


def record_sim_session(folder: Path, duration_s: float) -> Path:
    profile = resolve_profile("paper-exp1-adrc").model_copy(update={"duration_s": duration_s})
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="benchmark")
    return folder


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def end_to_end(folder: Path) -> tuple[float, float]:
    """(wall, CPU) [s] of one ``labctl replay FOLDER`` in a fresh process."""
    t0, c0 = time.perf_counter(), _children_cpu()
    proc = subprocess.run([sys.executable, "-m", "labctl", "replay", str(folder), "-q"], capture_output=True,
                          text=True, check=False, timeout=600)
    if proc.returncode != 0:
        raise SystemExit(f"labctl replay exited {proc.returncode}: {proc.stderr[-2000:]}")
    return time.perf_counter() - t0, _children_cpu() - c0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", nargs="?", type=Path)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--duration", type=float, default=30.0, help="simulated seconds of the session made without SESSION")
    parser.add_argument("--e2e", type=int, default=0, metavar="N", help="also N runs of the labctl replay command")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="labctl-bench-replay-") as tmp:
        folder = args.session or record_sim_session(Path(tmp) / "exp1", args.duration)
        size = (folder / "log.mcap").stat().st_size
        runs = []
        for _ in range(args.repeats + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            session = read_session(folder)
            t1, c1 = time.perf_counter(), time.process_time()
            result = verify(session)
            t2, c2 = time.perf_counter(), time.process_time()
            if not result.identical:
                raise SystemExit(f"replay diverged: {result.divergence}")
            runs.append((t1 - t0, t2 - t1, c1 - c0, c2 - c1))
        a = np.array(runs[1:])  # the first run warms caches
        rows = {"read": (a[:, 0], a[:, 2]), "verify": (a[:, 1], a[:, 3]), "read+verify": (a[:, 0] + a[:, 1], a[:, 2] + a[:, 3])}
        print(f"session {folder}: {session.duration_s:.1f} s, {result.ticks} ticks, {result.commands} commands, "
              f"log {size / 1e6:.1f} MB; {args.repeats} repeats")
        for label, (wall, cpu) in rows.items():
            print(f"  {label:12s} wall median {np.median(wall) * 1e3:7.1f} ms  p99 {np.quantile(wall, 0.99) * 1e3:7.1f} ms"
                  f"   CPU median {np.median(cpu) * 1e3:7.1f} ms  p99 {np.quantile(cpu, 0.99) * 1e3:7.1f} ms")
        wall, cpu = rows["read+verify"]
        print(f"  -> in process: {session.duration_s / np.median(cpu):.0f}x real time on CPU time, "
              f"{session.duration_s / np.median(wall):.0f}x on wall time (medians); every command reproduced bit for bit")
        if args.e2e:
            e2e = np.array([end_to_end(folder) for _ in range(args.e2e)])
            print(f"  labctl replay end to end ({args.e2e} runs): wall median {np.median(e2e[:, 0]):.3f} s, "
                  f"CPU median {np.median(e2e[:, 1]):.3f} s -> {session.duration_s / np.median(e2e[:, 1]):.0f}x real time "
                  f"on CPU time, {session.duration_s / np.median(e2e[:, 0]):.0f}x on wall time")


if __name__ == "__main__":
    main()
