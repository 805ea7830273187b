"""Peak memory of `labctl sim` against the simulated run's length (issue 14.6: bounded memory).

    .venv/bin/python benchmarks/bench_memory.py                          # 1 min, 10 min, 1 h
    .venv/bin/python benchmarks/bench_memory.py --durations 60,28800 --record

Each length is a fresh `labctl sim paper-exp1-adrc --duration D -q` child process (its
session log off unless ``--record``); its peak RSS is the ``ru_maxrss`` that ``wait4``
reports for it (the child and the processes it waited for: with ``--record``, the session
log's writer process). Prints per length: wall time, real-time factor, peak RSS, and the
ratio of each peak to the shortest run's (the issue's target: an 8-hour run within 1.2x of
a 1-minute one).

``--synthetic`` measures the run log path alone, which is what grows with a run's length (the
plant, the tick and the recorder hold constant state): a child records the ticks of a 3-robot
run into ``RunLogBuilder`` (one real tick's output, its time advanced), then builds the log,
computes the profile's metrics and the divergence check, and saves ``runlog.npz``, as
`labctl sim` does after its loop. Hours of run time take minutes, so 8 h fits on a busy machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LABCTL = [sys.executable, "-m", "labctl"]


def run_sim(duration_s: float, out: Path, record: bool) -> tuple[float, float, int]:
    """Wall time [s], peak RSS [MB] and exit code of one `labctl sim` child."""
    args = [*LABCTL, "sim", "paper-exp1-adrc", "--duration", f"{duration_s:g}", "--out", str(out), "-q",
            "--record" if record else "--no-record"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        print(f"  duration {duration_s:g} s: exit {proc.returncode}: {err.strip()[-300:]}", file=sys.stderr)
    return wall, usage.ru_maxrss / 1024.0, proc.returncode


SYNTHETIC = """
import sys, tempfile
from pathlib import Path
from labctl.cli import resolve_profile
from labctl.cli.common import with_overrides
from labctl.metrics import run_is_bounded
from labctl.metrics import profile_metrics
from labctl.sim.experiment import SimulatedLab
profile = with_overrides(resolve_profile("paper-exp1-adrc"), float(sys.argv[1]), None, None)
lab = SimulatedLab(profile)
lab.step(0)
frame = lab.world.frame(1)
out = lab.tick.run(1, frame, lab.link_up)
truth, dist = lab.world.last_truth, lab.world.disturbances()
log = lab.log
h = profile.tick_s
for k in range(1, profile.n_ticks()):
    log.record(out._replace(time_s=k * h), frame.poses, truth, dist)
run = lab.result()
profile_metrics(run, profile)
run_is_bounded(run)
with tempfile.TemporaryDirectory() as tmp:
    run.save_npz(Path(tmp) / "runlog.npz")
"""


def run_synthetic(duration_s: float) -> tuple[float, float, int]:
    """Wall time [s], peak RSS [MB] and exit code of the run-log-only child."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", SYNTHETIC, f"{duration_s:g}"], stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        print(f"  duration {duration_s:g} s: exit {code}: {proc.stderr.read().decode()[-300:]}", file=sys.stderr)
    return time.perf_counter() - t0, usage.ru_maxrss / 1024.0, code


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--durations", default="60,600,3600", help="comma list of simulated lengths [s]")
    parser.add_argument("--record", action="store_true", help="write the session log (log.mcap) too")
    parser.add_argument("--synthetic", action="store_true", help="the run log path alone (see above)")
    parser.add_argument("--keep", type=Path, help="keep the sessions in this folder (default: a temporary one)")
    args = parser.parse_args()
    durations = [float(d) for d in args.durations.split(",") if d.strip()]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        for d in durations:
            out = (args.keep or Path(tmp)) / f"d{d:g}"
            wall, rss, code = run_synthetic(d) if args.synthetic else run_sim(d, out, args.record)
            rows.append((d, wall, rss, code))
            print(f"  {d:>8g} s simulated: {wall:7.1f} s wall, peak RSS {rss:7.1f} MB", file=sys.stderr, flush=True)
            if args.keep is None:
                subprocess.run(["rm", "-rf", str(out)], check=False)
    base = rows[0][2]
    what = "run log path alone (--synthetic)" if args.synthetic else f"session log {'on' if args.record else 'off'}"
    print(f"labctl sim paper-exp1-adrc, {what}; python {sys.version.split()[0]}, "
          f"{os.cpu_count()} CPUs (shared: figures are noisy)")
    print(f"{'simulated':>12}{'wall s':>9}{'x real time':>13}{'peak RSS MB':>13}{'vs first':>10}{'exit':>6}")
    for d, wall, rss, code in rows:
        print(f"{d:>10g} s{wall:>9.1f}{d / wall:>13.0f}{rss:>13.1f}{rss / base:>10.2f}{code:>6}")


if __name__ == "__main__":
    main()
