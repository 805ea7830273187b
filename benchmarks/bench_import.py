"""CLI start-up cost: ``labctl --help`` wall time and ``python -X importtime`` top offenders,
side by side for a tree before a change (a ``git worktree``) and this tree.

    python benchmarks/bench_import.py [--before REF] [--runs 10]

``--before REF`` (default: the commit before issue 15's lean-install work) is checked out into
a temporary ``git worktree`` and imported from there (``PYTHONPATH``), with this venv; the
worktree is removed afterwards. Each tree runs ``labctl --help`` ``--runs`` times (one warm-up
first); the table gives the median and p99 (the slowest of 10) in ms, then the top-level
packages by self import time summed over their modules (``-X importtime``, median of 3).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEFORE_REF = "f2382de"
HELP = "import sys; sys.argv = ['labctl', '--help']; from labctl.__main__ import main; main()"


def _env(tree: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(tree), "COLUMNS": "100", "RERUN_ANALYTICS": "0"}


def help_times(tree: Path, runs: int) -> list[float]:
    """Wall times [s] of ``labctl --help`` from ``tree``, after one warm-up run."""
    times = []
    for i in range(runs + 1):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", HELP], cwd=tree, env=_env(tree), capture_output=True, timeout=120)
        elapsed = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"labctl --help failed in {tree}: {proc.stderr.decode()[-1000:]}")
        if i:
            times.append(elapsed)
    return times


def import_offenders(tree: Path, repeats: int = 3) -> dict[str, float]:
    """Top-level package → self import time [s] summed over its modules (median of repeats)."""
    samples: dict[str, list[float]] = defaultdict(list)
    for _ in range(repeats):
        proc = subprocess.run(
            [sys.executable, "-X", "importtime", "-c", "import labctl.cli"],
            cwd=tree, env=_env(tree), capture_output=True, text=True, timeout=120,
        )
        totals: dict[str, float] = defaultdict(float)
        for line in proc.stderr.splitlines():
            if not line.startswith("import time:") or "self [us]" in line:
                continue
            self_us, _, name = line[len("import time:"):].split("|")
            totals[name.strip().split(".")[0]] += int(self_us) / 1e6
        for pkg, seconds in totals.items():
            samples[pkg].append(seconds)
    return {pkg: statistics.median(v + [0.0] * (repeats - len(v))) for pkg, v in samples.items()}


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def measure(tree: Path, runs: int) -> tuple[list[float], dict[str, float]]:
    return help_times(tree, runs), import_offenders(tree)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default=BEFORE_REF, help="git ref of the 'before' tree")
    parser.add_argument("--runs", type=int, default=10, help="runs of labctl --help per tree")
    parser.add_argument("--top", type=int, default=12, help="packages listed")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="labctl-before-") as tmp:
        before_tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(before_tree), args.before],
                       cwd=REPO, check=True, capture_output=True)
        try:
            before = measure(before_tree, args.runs)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(before_tree)], cwd=REPO, capture_output=True)
    after = measure(REPO, args.runs)
    print(f"labctl --help wall time, {args.runs} runs ({sys.executable}, {os.cpu_count()} CPUs)")
    print(f"{'':14}{'before ' + args.before:>18}{'after':>12}")
    for label, fn in (("median [ms]", statistics.median), ("p99 [ms]", p99), ("min [ms]", min)):
        print(f"{label:14}{fn(before[0]) * 1e3:18.0f}{fn(after[0]) * 1e3:12.0f}")
    print("\nimport labctl.cli, self time by top-level package [ms] (python -X importtime, median of 3)")
    print(f"{'package':24}{'before':>10}{'after':>10}")
    packages = sorted(set(before[1]) | set(after[1]), key=lambda p: -max(before[1].get(p, 0), after[1].get(p, 0)))
    for pkg in packages[: args.top]:
        print(f"{pkg:24}{before[1].get(pkg, 0) * 1e3:10.1f}{after[1].get(pkg, 0) * 1e3:10.1f}")
    print(f"{'total':24}{sum(before[1].values()) * 1e3:10.1f}{sum(after[1].values()) * 1e3:10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
