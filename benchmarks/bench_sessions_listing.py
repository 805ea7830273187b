"""``labctl sessions`` listing cost: before (no record checks), after (end records checked), and ``check=True``.

    .venv/bin/python benchmarks/bench_sessions_listing.py --rounds 7 [--sessions 20] [--duration 30] [--baseline 9f23266]

Makes one simulated session of ``--duration`` s, copies it ``--sessions`` times into a temporary
sessions folder, then lists that folder in a fresh process of each tree, rounds interleaved.
Prints the CPU time [ms] per session (``time.process_time`` around ``list_sessions``, imports
excluded), median and p99 over the rounds, side by side. The folder is removed at the end.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from worktrees import ROOT, code_tree, tree_env

LIST = """
import sys, time
from labctl.session.listing import list_sessions
check = sys.argv[2] == "check"
t = time.process_time()
items = list_sessions(sys.argv[1], check=True) if check else list_sessions(sys.argv[1])
print((time.process_time() - t) / len(items) * 1e3, sum(i.damaged for i in items))
"""


def make_sessions(root: Path, n: int, duration_s: float) -> None:
    sys.path.insert(0, str(ROOT))
    from labctl.profile import load_profile
    from labctl.session.recorder import SessionRecorder
    from labctl.sim.experiment import simulate

    profile = load_profile(ROOT / "profiles" / "paper-exp1-adrc.yaml")
    profile = profile.model_copy(update={"duration_s": duration_s})
    first = root / "s000"
    recorder = SessionRecorder(first, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="bench")
    for i in range(1, n):
        shutil.copytree(first, root / f"s{i:03d}")


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--sessions", type=int, default=20)
    parser.add_argument("--duration", type=float, default=30.0, help="simulated seconds of each session")
    parser.add_argument("--baseline", default="9f23266", help="commit before the record checks ('' for none)")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-listing-"))
    try:
        make_sessions(root, args.sessions, args.duration)
        with code_tree(args.baseline or None) as base:
            runs = {"after (end records)": (ROOT, "ends"), "after, check=True": (ROOT, "check")}
            if args.baseline:
                runs = {f"before {args.baseline}": (base, "ends"), **runs}
            times: dict[str, list[float]] = {label: [] for label in runs}
            damaged: dict[str, str] = {}
            for _ in range(args.rounds):
                for label, (tree, mode) in runs.items():
                    if mode == "check" and tree == base and args.baseline:
                        continue
                    out = subprocess.run([sys.executable, "-c", LIST, str(root), mode], cwd=tree, env=tree_env(tree),
                                         capture_output=True, text=True, check=True).stdout.split()
                    times[label].append(float(out[0]))
                    damaged[label] = out[1]
        print(f"{args.sessions} sessions of {args.duration:g} s, {args.rounds} rounds; CPU ms per session listed "
              "(a loaded machine: compare columns of one run, not runs)")
        print(f"{'tree':28s} {'median':>8s} {'p99':>8s} damaged")
        for label, values in times.items():
            print(f"{label:28s} {statistics.median(values):8.2f} {p99(values):8.2f} {damaged[label]}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
