"""Replay speed: ``labctl replay SESSION`` end to end, this tree against a baseline commit, side by side.

    .venv/bin/python benchmarks/bench_replay.py [--rounds 7] [--durations 60,10] [--baseline a850bfd]
        [--older 8fc543f] [--repeats 5] [SESSION]

For each tree (this one; a ``git worktree`` of ``--baseline`` and optionally of ``--older``, made
by benchmarks/worktrees.py in /tmp and removed at the end) the paper's three-robot experiment 1 is
simulated for each of ``--durations`` seconds with that tree's own ``labctl sim`` (the session it
writes is what its ``labctl replay`` reads). Then, in ``--rounds`` interleaved rounds (the trees'
order alternates), each tree's ``labctl replay SESSION -q`` runs as a fresh process — python
start, imports, reading, bit-for-bit verification and exit — timed in wall time and CPU time
(user + system) of all its processes and of its main process alone: since 902f672 the log is
read in a child process while the main one imports the tick, so on two cores the main process's
CPU is the critical path (the figure a loaded machine moves least) and CPU of all exceeds wall.
Printed: median and p99 per tree and duration, and the real-time factor of the wall medians
(session seconds / replay seconds). Target: ≥ 100× end to end for sessions ≥ 60 s (wall, quiet).

Then, for this tree only (``--repeats`` in-process runs, after one warm-up): CPU time of reading
(``read_session(inputs_only=True)`` in this process), of verifying (``verify``) and of the re-run
tick inside it (``ControlTick.run``, timed in a separate pass: the timer adds ~1 µs a tick), and of
the imports. With SESSION, only that session is replayed (this tree, end to end and in process).

Wall time is what a user sees on a quiet machine; on a loaded one, compare the trees side by side
in the same run (interleaved rounds), and read the in-process CPU figures for where the time goes.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worktrees import ROOT, code_tree, tree_env

PROFILE = "paper-exp1-adrc"


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


MAIN_CPU = (
    "import atexit, resource, runpy, sys\n"
    "out = sys.argv.pop(1)\n"
    "def _main_cpu():\n"
    "    u = resource.getrusage(resource.RUSAGE_SELF)\n"
    "    open(out, 'w').write(repr(u.ru_utime + u.ru_stime))\n"
    "atexit.register(_main_cpu)\n"
    "sys.argv[0] = 'labctl'\n"
    "runpy.run_module('labctl', run_name='__main__')\n"
)
"""``python -c MAIN_CPU FILE ARGS``: ``python -m labctl ARGS``, writing its own CPU time (not its
children's) to FILE at exit: the main process's share, the critical path when its reader child
is hidden behind it (the Python teardown after atexit, a few ms, is not counted)."""


def labctl(tree: Path, *args: str, timeout: float = 600) -> tuple[float, float, float, subprocess.CompletedProcess]:
    """(wall [s], CPU [s] with children, CPU [s] of the main process, process) of one
    ``labctl ARGS`` of ``tree`` in a fresh process."""
    with tempfile.NamedTemporaryFile("r", suffix=".cpu") as main_cpu:
        t0, c0 = time.perf_counter(), _children_cpu()
        proc = subprocess.run([sys.executable, "-c", MAIN_CPU, main_cpu.name, *args], cwd=tree,
                              env=tree_env(tree, LABCTL_LOG_LEVEL="warning"), capture_output=True, text=True,
                              check=False, timeout=timeout)
        wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
        own = float(main_cpu.read() or "nan")
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: labctl {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return wall, cpu, own, proc


def record(tree: Path, out: Path, duration_s: float) -> Path:
    """The session ``tree``'s ``labctl sim`` writes for experiment 1 of ``duration_s`` [s]."""
    labctl(tree, "sim", PROFILE, "--duration", f"{duration_s:g}", "--out", str(out), "-q")
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


def stats(values: list[float]) -> tuple[float, float]:
    return float(np.median(values)), float(np.quantile(values, 0.99))


def end_to_end(trees: dict[str, Path], sessions: dict[tuple[str, float], Path], rounds: int) -> None:
    runs: dict[tuple[str, float], list[tuple[float, float, float]]] = {key: [] for key in sessions}
    labels = list(trees)
    for (label, _), folder in sessions.items():  # a warm-up each: bytecode caches written, files in the page cache
        labctl(trees[label], "replay", str(folder), "-q")
    for r in range(rounds):
        for label in labels if r % 2 == 0 else labels[::-1]:
            for (name, duration), folder in sessions.items():
                if name == label:
                    wall, cpu, own, proc = labctl(trees[label], "replay", str(folder), "-q")
                    if "bit for bit" not in proc.stderr:
                        raise SystemExit(f"{label}: replay of {folder} did not reproduce: {proc.stderr[-2000:]}")
                    runs[(name, duration)].append((wall, cpu, own))
    print(f"labctl replay SESSION -q end to end ({rounds} interleaved rounds; wall | CPU of all its processes | "
          "CPU of the main process):")
    print(f"  {'tree':28s} {'session':>8s}  {'wall median':>11s} {'p99':>7s}  {'CPU median':>10s} {'p99':>7s}  "
          f"{'main CPU':>8s} {'p99':>7s}  {'x real time (wall)':>18s}")
    for (label, duration), values in sorted(runs.items(), key=lambda kv: (-kv[0][1], labels.index(kv[0][0]))):
        (wm, wp), (cm, cp), (om, op) = (stats([v[i] for v in values]) for i in range(3))
        print(f"  {label:28s} {duration:7.0f}s  {wm:10.3f}s {wp:6.3f}s  {cm:9.3f}s {cp:6.3f}s  "
              f"{om:7.3f}s {op:6.3f}s  {duration / wm:17.0f}x")


def in_process(folder: Path, repeats: int) -> None:
    """CPU time of this tree's read, verify and the tick inside verify, in this process."""
    c0 = time.process_time()
    from labctl.runtime.control_tick import ControlTick
    from labctl.session.reader import read_session
    from labctl.session.replay import verify
    imports = time.process_time() - c0
    rows: dict[str, list[float]] = {"read_session(inputs_only)": [], "verify": [], "  of which ControlTick.run": []}
    plain_run = ControlTick.run
    spent = [0.0]

    def timed_run(self, *args):
        c = time.process_time()
        try:
            return plain_run(self, *args)
        finally:
            spent[0] += time.process_time() - c

    for i in range(repeats + 1):
        c0 = time.process_time()
        session = read_session(folder, inputs_only=True)  # what labctl replay reads for a verify, here in process
        c1 = time.process_time()
        result = verify(session)
        c2 = time.process_time()
        if not result.identical:
            raise SystemExit(f"replay diverged: {result.divergence}")
        ControlTick.run, spent[0] = timed_run, 0.0
        try:
            verify(session)
        finally:
            ControlTick.run = plain_run
        if i:  # the first run warms caches
            rows["read_session(inputs_only)"].append(c1 - c0)
            rows["verify"].append(c2 - c1)
            rows["  of which ControlTick.run"].append(spent[0])
        del session
    print(f"in process, this tree, {folder.name} ({result.ticks} ticks, {result.commands} commands, "
          f"{repeats} repeats; CPU time): imports of reader + replay + tick {imports * 1e3:.0f} ms (once)")
    for label, values in rows.items():
        m, p = stats(values)
        print(f"  {label:28s} median {m * 1e3:7.1f} ms  p99 {p * 1e3:7.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", nargs="?", type=Path, help="replay this session only (this tree)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--durations", default="60,10", help="simulated seconds of the sessions made, comma-separated")
    parser.add_argument("--baseline", default="a850bfd", help="commit to compare with ('' for none): a850bfd is session 5's head")
    parser.add_argument("--older", default="", help="a further commit to compare with, e.g. 8fc543f (the README's 144x)")
    parser.add_argument("--repeats", type=int, default=5, help="in-process runs of this tree (0: none)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="labctl-bench-replay-") as tmp, contextlib.ExitStack() as stack:
        trees = {"this tree": ROOT}
        sessions: dict[tuple[str, float], Path] = {}
        if args.session:
            from labctl.session.reader import read_session

            sessions[("this tree", read_session(args.session).duration_s)] = args.session
        else:
            for label, commit in (("baseline", args.baseline), ("older", args.older)):
                if commit:
                    trees[f"{label} {commit}"] = stack.enter_context(code_tree(commit, f"partB-{label}"))
            for label, tree in trees.items():
                for duration in (float(d) for d in args.durations.split(",")):
                    out = Path(tmp) / f"{label.replace(' ', '-')}-{duration:g}"
                    sessions[(label, duration)] = record(tree, out, duration)
        if args.rounds:
            end_to_end(trees, sessions, args.rounds)
        if args.repeats:
            longest = max((k for k in sessions if k[0] == "this tree"), key=lambda k: k[1])
            in_process(sessions[longest], args.repeats)


if __name__ == "__main__":
    main()
