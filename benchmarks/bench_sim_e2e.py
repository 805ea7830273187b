"""``labctl sim paper-exp1-adrc`` end to end (issue 14.6: ≤ 0.5 s), before/after side by side, and
where its time goes.

    .venv/bin/python benchmarks/bench_sim_e2e.py [--rounds 10] [--baseline REV] [--after REV]
        [--profile paper-exp1-adrc] [--no-breakdown]

1. End to end: the command as a user runs it (a fresh ``python -m labctl sim PROFILE -q``, the
   session log on), wall time and CPU time (the process plus its children: the session
   writer), median and p99 over ``--rounds`` interleaved rounds, for a git worktree of
   ``--baseline`` (default: session 6's start, before the session log in bulk) and the working
   tree (or a worktree of ``--after``), the same venv. Twice: with the environment as it is
   (``PYTHONDONTWRITEBYTECODE=1`` here: a tree's labctl modules without a ``__pycache__`` are
   compiled from source at each start; the table says how many of each tree's modules have
   one) and with a bytecode cache (``PYTHONPYCACHEPREFIX``, warmed once: what an installed
   package, or ``python -m compileall labctl`` once, gives).
2. Breakdown (bytecode cache, CPU time of the main process): python start, imports, profile +
   certificate, the loop with the session log, finalise (metrics, runlog.npz, summary.json,
   ending the log, the tables); apart, the writer process's CPU (on the other core, from the
   recorder's start to the log's end) and the wall time the main process waits for it at the end.
   The loop share is what the per-tick work (ControlTick, plant) owns; the rest is start-up and
   finalise.

The machine is shared: read medians and compare only columns of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from worktrees import ROOT, compared_trees, tree_env

BASELINE = "a850bfd"
"""The commit before session 6's work on ``labctl sim`` end to end (the session log in bulk);
``--baseline ff6baac`` is the one before session 5's start-up and finalise work."""

PHASES = """
import json, resource, sys, time
clock = time.process_time
c0 = clock()
import labctl.cli
from labctl.cli.common import certificate_gate, resolve_profile, metrics_brief, metrics_table, effort_table, human
from labctl.metrics import command_effort, metrics_to_json, profile_metrics, run_is_bounded
from labctl.session.format import new_session_dir
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
c1 = clock()
import typer.main
from labctl import cli
app = cli.app_for(["sim"]) if hasattr(cli, "app_for") else cli.app  # the CLI holds only the command it runs
typer.main.get_command(app)
c1b = clock()
profile = resolve_profile(sys.argv[2])
cert = certificate_gate(profile, False)
c2 = clock()
folder = new_session_dir(__import__("pathlib").Path(sys.argv[1]), profile.name)
try:
    recorder = SessionRecorder(folder, profile, "sim", {"certificate": cert}, chunked=True)
except TypeError:  # a tree before the chunked session log
    recorder = SessionRecorder(folder, profile, "sim", {"certificate": cert})
log = simulate(profile, None, recorder)
c3 = clock()
metrics = profile_metrics(log, profile)
effort = command_effort(log)
run_is_bounded(log)
log.save_npz(folder / "runlog.npz")
(folder / "summary.json").write_text(json.dumps({"robots": metrics_to_json(metrics), "effort": effort}, indent=2))
w0 = time.perf_counter()
recorder.finalize(exit_code=0, reason="simulation completed", metrics=metrics_brief(metrics))
waited = time.perf_counter() - w0
child = resource.getrusage(resource.RUSAGE_CHILDREN)
human(False).print(metrics_table("Tracking errors (simulation)", [(profile.name, metrics)]))
human(False).print(effort_table("Control effort", [(profile.name, effort)]))
c4 = clock()
print(json.dumps({"imports": c1 - c0, "CLI build (typer)": c1b - c1, "profile + certificate": c2 - c1b, "loop with the session log": c3 - c2,
                  "finalise (metrics, npz, log end, tables)": c4 - c3,
                  "apart: writer process CPU": child.ru_utime + child.ru_stime,
                  "apart: wall waiting for the writer at the end": waited}), file=sys.stderr)
"""


def _env(tree: Path, cache: Path | None) -> dict[str, str]:
    """The tree's environment; with ``cache``, its bytecode read and written there."""
    env = tree_env(tree, COLUMNS="120", RERUN_ANALYTICS="0")
    if cache is not None:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(cache)
    return env


def compiled_share(tree: Path) -> str:
    """How many of the tree's labctl modules have bytecode in their ``__pycache__`` (any age)."""
    sources = list((tree / "labctl").rglob("*.py"))
    tag = sys.implementation.cache_tag
    have = sum((p.parent / "__pycache__" / f"{p.stem}.{tag}.pyc").exists() for p in sources)
    return f"{have}/{len(sources)}"


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_once(argv: list[str], tree: Path, cache: Path | None) -> tuple[float, float, str]:
    """(wall [s], CPU of the process and its children [s], stderr) of one fresh process."""
    t0, c0 = time.perf_counter(), _children_cpu()
    proc = subprocess.run(argv, cwd=tree, env=_env(tree, cache), capture_output=True, text=True, timeout=600,
                          check=False)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(argv[1:])} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return wall, cpu, proc.stderr


def p99(values: list[float]) -> float:
    """Nearest-rank 99th percentile (the largest of fewer than 100 samples)."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, -(-99 * len(ordered) // 100) - 1))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--baseline", default=BASELINE, help="git revision to compare against (a worktree)")
    parser.add_argument("--after", help="git revision to measure instead of the working tree (a worktree)")
    parser.add_argument("--profile", default="paper-exp1-adrc")
    parser.add_argument("--no-breakdown", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sim-e2e-") as tmp, compared_trees(args.baseline, args.after) as trees:
        work = Path(tmp)
        caches = {name: work / f"pycache-{i}" for i, name in enumerate(trees)}
        modes = {"env as is": lambda name: None, "bytecode cache": lambda name: caches[name]}
        if os.environ.get("PYTHONDONTWRITEBYTECODE") is None:
            modes.pop("env as is")  # the same as the cached column here
        compiled = {name: compiled_share(tree) for name, tree in trees.items()}
        sim = [sys.executable, "-m", "labctl", "sim", args.profile, "-q", "--out", str(work / "sessions")]
        e2e: dict = {(m, t): [] for m in modes for t in trees}
        phases: dict = {t: [] for t in trees}
        start: list[float] = []
        for name, tree in trees.items():  # warm-up: fills the bytecode caches
            run_once(sim, tree, caches[name])
        for r in range(args.rounds):
            for mode, cache_of in modes.items():
                for name, tree in trees.items():  # side by side: the load drifts less between them
                    wall, cpu, _ = run_once(sim, tree, cache_of(name))
                    e2e[mode, name].append((wall, cpu))
            if not args.no_breakdown:
                start.append(run_once([sys.executable, "-c", "pass"], ROOT, None)[1])
                for name, tree in trees.items():
                    _, _, err = run_once([sys.executable, "-c", PHASES, str(work / "sessions"), args.profile],
                                         tree, caches[name])
                    phases[name].append(json.loads(err.strip().splitlines()[-1]))
            print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)
    print(f"== labctl sim {args.profile} end to end (fresh process, session log on): median / p99 of "
          f"{args.rounds} interleaved rounds [s] ==")
    print(f"{'':32s} | " + " | ".join(f"{t:>24s}" for t in trees))
    if "env as is" in modes:
        print(f"{'labctl modules with a __pycache__':32s} | " + " | ".join(f"{compiled[t]:>24s}" for t in trees))
    for mode in modes:
        for i, label in ((0, "wall"), (1, "CPU (+ writer)")):
            cells = []
            for t in trees:
                series = [s[i] for s in e2e[mode, t]]
                cells.append(f"{statistics.median(series):6.3f} / {p99(series):6.3f}")
            print(f"{mode + ', ' + label:32s} | " + " | ".join(f"{c:>24s}" for c in cells))
    if args.no_breakdown:
        return
    print(f"== breakdown: CPU time of the main process [ms], bytecode cache, median of {args.rounds} ==")
    print(f"{'':42s} | " + " | ".join(f"{t:>24s}" for t in trees))
    print(f"{'python start (python -c pass)':42s} | " + " | ".join(f"{statistics.median(start) * 1e3:24.1f}" for _ in trees))
    for key in next(iter(phases.values()))[0]:
        print(f"{key:42s} | " + " | ".join(f"{statistics.median(p[key] for p in phases[t]) * 1e3:24.1f}" for t in trees))
    for t in trees:
        total = statistics.median(start) + statistics.median(sum(v for k, v in p.items() if not k.startswith("apart"))
                                                             for p in phases[t])
        loop = statistics.median(p["loop with the session log"] for p in phases[t])
        print(f"{t}: main process {total * 1e3:.0f} ms CPU, of which the loop {loop * 1e3:.0f} ms "
              f"({100 * loop / total:.0f} %) and start-up + finalise {(total - loop) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
