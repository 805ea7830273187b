"""Tick time against formation size: the scalar tick (main's code) and the array tick, side by side.

    .venv/bin/python benchmarks/bench_tick_scale.py                       # N = 3 … 3000, chains and trees
    .venv/bin/python benchmarks/bench_tick_scale.py --sizes 3 10 30 --rounds 5 --json out.json
    .venv/bin/python benchmarks/bench_tick_scale.py --sizes 1000 3000 --pose-arrays   # a vectorised source
    .venv/bin/python benchmarks/bench_tick_scale.py --baseline a850bfd --sizes 3 10 30 --rounds 12   # this tree vs that commit

For each formation (a chain, and a random tree, of N robots built from paper-exp1's settings
by tests/tick_formations.py) and each path, the same pre-made pose frames (every body present,
on a 0.3 m lattice with each follower facing its leader, 0.5 mm noise, links up: the common
case where every robot moves) go through
``ControlTick.run``; per tick it times the formation controller (compute + update), the safety
supervisor (pose checks + decisions) and the whole tick. Rounds interleave every (N, kind,
path) so machine noise hits them alike; each cell runs for ``--budget`` seconds or ``--ticks``
ticks per round, whichever ends first (the scalar tick at 3000 robots takes a third of a
second). Reported: median and p99 per tick over all rounds (wall time, and the whole tick's
thread CPU time, which a busy machine's preemptions do not inflate), the ratio scalar/array
of the whole tick's CPU median, µs (CPU) per robot, and the crossover N (the smallest N where the array tick's median is below the scalar
one). The whole tick's figures come from ticks without the part timers (each round runs half its
budget with them, for the parts, and half without); the timers cost a few µs per tick. The
collector is paused inside ticks, as the daemon does. Safety limits are the profile
defaults except the geofence, ±1000 m (a 3000-robot chain is 900 m long).

``--baseline TREE_OR_REV …`` compares source trees instead (a directory, or a git revision that gets a
temporary ``git worktree`` under /tmp, removed at the end: benchmarks/worktrees.py): one
worker process per tree, each importing labctl from its own tree, runs the scalar whole tick of
the same lattice frames for ``--sizes`` (default 3) and the ``labctl sim`` loop of paper-exp1-adrc
(its tick and its whole step: frame, tick, plant, run log), uninstrumented; the workers take
turns round by round and the table gives each tree's per-tick thread CPU median / p99 side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import inspect
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TREE = Path(sys.argv[sys.argv.index("--worker") + 1]).resolve() if "--worker" in sys.argv else ROOT
"""The source tree measured: this one, or a baseline's in a ``--worker`` process."""
sys.path.insert(0, str(TREE))
from labctl.gcpause import collector_paused
from labctl.runtime.control_tick import ControlTick

if TREE == ROOT:
    from labctl.runtime.control_tick import ARRAY_MIN_ROBOTS
    from labctl.runtime.pose_gate_array import PoseArray
    from tests.tick_formations import formation_profile, frame_of, lattice_poses
else:  # an older tree: this tree's formation generators over that tree's labctl
    _spec = importlib.util.spec_from_file_location("tick_formations", ROOT / "tests" / "tick_formations.py")
    _formations = importlib.util.module_from_spec(_spec)  # type: ignore[arg-type]
    _spec.loader.exec_module(_formations)  # type: ignore[union-attr]
    formation_profile, frame_of, lattice_poses = _formations.formation_profile, _formations.frame_of, _formations.lattice_poses

SAFETY = {"geofence": {"x": [-1000.0, 1000.0], "y": [-1000.0, 1000.0]}}
SPACING = 0.3
PARTS = ("controller", "supervisor", "tick", "tick_cpu")
SIZES = [3, 10, 30, 50, 100, 300, 1000, 3000]


class Cell:
    """One (N, kind, path): a tick, its frames, and the per-tick times [s] of each part."""

    def __init__(self, n: int, kind: str, path: str, frames_per_round: int, pose_arrays: bool = False) -> None:
        profile = formation_profile(n, kind, seed=n, d=SPACING, alpha_max=0.0, safety=SAFETY)
        self.tick = ControlTick(profile, path=path)
        assert self.tick.path == path
        self.n, self.kind, self.path = n, kind, path
        names = list(self.tick.graph.order)
        rng = np.random.default_rng(n)
        base = lattice_poses(profile, SPACING)
        self.frames = []
        for k in range(frames_per_round):
            xyt = base + rng.normal(0.0, 0.0005, base.shape)
            frame = frame_of(names, xyt, k, k * profile.tick_s)
            self.frames.append(frame._replace(poses=PoseArray(names, xyt)) if pose_arrays else frame)
        self.link_up = {name: True for name in names}
        self.k = 0
        self.times: dict[str, list[float]] = {p: [] for p in PARTS}
        self.stopped = 0

    def _instrument(self) -> None:
        """Wrap the parts' entry points with timers (a few µs per tick, on both paths); the
        wrappers are instance attributes, removed by ``_plain``."""
        tick = self.tick
        ctrl = tick.array_controller if self.path == "array" else tick.controller
        acc = self._acc = {"controller": 0.0, "supervisor": 0.0}
        clock = time.perf_counter
        self._wrapped = [(ctrl, "compute"), (ctrl, "update"), (tick.supervisor, "ingest"), (tick.supervisor, "decide")]

        def timed(obj, name: str, part: str) -> None:
            inner = getattr(obj, name)

            def wrapper(*args, **kwargs):
                t0 = clock()
                try:
                    return inner(*args, **kwargs)
                finally:
                    acc[part] += clock() - t0

            setattr(obj, name, wrapper)

        timed(ctrl, "compute", "controller")
        timed(ctrl, "update", "controller")
        timed(tick.supervisor, "ingest", "supervisor")
        timed(tick.supervisor, "decide", "supervisor")

    def _plain(self) -> None:
        for obj, name in self._wrapped:
            delattr(obj, name)

    def run(self, budget_s: float) -> None:
        """Half the budget with the part timers (the parts' figures), half without (the whole tick's)."""
        self._instrument()
        self._run(0.5 * budget_s, parts=True)
        self._plain()
        self._run(0.5 * budget_s, parts=False)

    def _run(self, budget_s: float, parts: bool) -> None:
        clock, cpu, acc, times = time.perf_counter, time.thread_time, self._acc, self.times
        end = clock() + budget_s
        for frame in self.frames:
            k = self.k
            self.k += 1
            acc["controller"] = acc["supervisor"] = 0.0
            frame = frame._replace(frame_number=k, receive_time=k * self.tick.h, capture_time=k * self.tick.h)
            with collector_paused():
                c0 = cpu()
                t0 = clock()
                out = self.tick.run(k, frame, self.link_up)
                t1 = clock()
                c1 = cpu()
            if parts:
                times["controller"].append(acc["controller"])
                times["supervisor"].append(acc["supervisor"])
            else:
                times["tick"].append(t1 - t0)
                times["tick_cpu"].append(c1 - c0)
            self.stopped = len(out.stopped)
            if t1 > end:
                break

    def summary(self) -> dict[str, float]:
        row: dict[str, float] = {"ticks": len(self.times["tick"]), "stopped_at_end": self.stopped}
        for part, samples in self.times.items():
            arr = np.asarray(samples[1:] or samples)  # the first tick initialises the observers
            row[f"{part}_median_us"] = float(np.median(arr)) * 1e6
            row[f"{part}_p99_us"] = float(np.quantile(arr, 0.99)) * 1e6
        return row


class TreeCell:
    """The whole tick of one (N, kind) formation, or the sim loop ('sim'), in the tree a worker imports.

    Per tick: thread CPU [s] of ``ControlTick.run`` ('tick'), and for the sim loop also of the
    whole ``SimulatedLab.step`` ('step'). No part timers; the scalar path (older trees have no other)."""

    def __init__(self, n: int, kind: str, frames_per_round: int) -> None:
        self.name = f"{kind} {n}"
        self.kind = kind
        self.times: dict[str, list[float]] = {"tick": [], "step": []} if kind == "sim" else {"tick": []}
        self.k = 0
        if kind == "sim":
            from labctl.profile import load_profile
            from labctl.sim.experiment import SimulatedLab

            self.profile = load_profile(TREE / "profiles" / "paper-exp1-adrc.yaml")
            self.name = "sim paper-exp1-adrc"
            self._new_lab = lambda: SimulatedLab(self.profile)
            self.lab = self._new_lab()
            self._wrap_tick()
            return
        profile = formation_profile(n, kind, seed=n, d=SPACING, alpha_max=0.0, safety=SAFETY)
        scalar = "path" in inspect.signature(ControlTick).parameters
        self.tick = ControlTick(profile, path="scalar") if scalar else ControlTick(profile)
        names = list(self.tick.graph.order)
        rng = np.random.default_rng(n)
        base = lattice_poses(profile, SPACING)
        self.frames = [frame_of(names, base + rng.normal(0.0, 0.0005, base.shape), k, k * profile.tick_s) for k in range(frames_per_round)]
        self.link_up = {name: True for name in names}

    def _wrap_tick(self) -> None:
        tick, cpu, samples = self.lab.tick, time.thread_time, self.times["tick"]
        inner = tick.run

        def timed(*args, **kwargs):
            c0 = cpu()
            out = inner(*args, **kwargs)
            samples.append(cpu() - c0)
            return out

        tick.run = timed

    def run(self, budget_s: float) -> None:
        end = time.perf_counter() + budget_s
        cpu = time.thread_time
        if self.kind == "sim":
            steps, n_ticks = self.times["step"], self.profile.n_ticks()
            while time.perf_counter() < end:
                if self.k >= n_ticks:  # the experiment's end: a new run from its start
                    self.lab, self.k = self._new_lab(), 0
                    self._wrap_tick()
                with collector_paused():
                    c0 = cpu()
                    self.lab.step(self.k)
                    steps.append(cpu() - c0)
                self.k += 1
            return
        samples, h = self.times["tick"], self.tick.h
        for frame in self.frames:
            k = self.k
            self.k += 1
            frame = frame._replace(frame_number=k, receive_time=k * h, capture_time=k * h)
            with collector_paused():
                c0 = cpu()
                self.tick.run(k, frame, self.link_up)
                samples.append(cpu() - c0)
            if time.perf_counter() > end:
                break


def worker_main(args: argparse.Namespace) -> None:
    """A baseline worker: one round of every cell per 'round' line on stdin; 'done' prints the samples."""
    cells = [TreeCell(n, kind, args.ticks) for n in args.sizes for kind in args.kinds] + [TreeCell(3, "sim", 0)]
    for cell in cells:  # warm-up
        cell.run(0.05)
        for samples in cell.times.values():
            samples.clear()
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() == "done":
            break
        for cell in cells:
            cell.run(args.budget)
        print("ok", flush=True)
    print(json.dumps({cell.name: cell.times for cell in cells}), flush=True)


def compare_main(args: argparse.Namespace) -> None:
    """Each ``--baseline`` (a source tree, or a git revision checked out in a temporary worktree that is
    removed afterwards: benchmarks/worktrees.py) against this tree."""
    from worktrees import WorktreeError, code_tree

    with contextlib.ExitStack() as stack:
        trees = [ROOT]
        for i, spec in enumerate(args.baseline):
            if not Path(spec).is_dir() and Path(spec).exists():
                sys.exit(f"--baseline {spec}: neither a source tree nor a git revision")
            try:
                trees.append(stack.enter_context(code_tree(spec, f"tick-base{i}")))
            except WorktreeError as exc:
                sys.exit(f"--baseline {spec}: {exc}")
        for tree, spec in zip(trees[1:], args.baseline):
            if not (tree / "labctl" / "runtime" / "control_tick.py").exists():
                sys.exit(f"--baseline {spec}: not a labctl source tree (no labctl/runtime/control_tick.py)")
        _compare(args, trees)


def _compare(args: argparse.Namespace, trees: list[Path]) -> None:
    """Workers for this tree and the baseline trees take turns round by round; one table."""
    from worktrees import tree_env

    base_cmd = [sys.executable, str(Path(__file__).resolve()), "--ticks", str(args.ticks), "--budget", str(args.budget), "--sizes",
                *map(str, args.sizes), "--kinds", *args.kinds]
    workers = [subprocess.Popen([*base_cmd, "--worker", str(tree)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tree,
                                env=tree_env(tree))
               for tree in trees]
    try:
        for w in workers:
            if w.stdout.readline().strip() != "ready":  # type: ignore[union-attr]
                sys.exit("a worker failed to start (see its error above)")
        for r in range(args.rounds):
            for w in workers[r % len(workers):] + workers[: r % len(workers)]:
                w.stdin.write("round\n")  # type: ignore[union-attr]
                w.stdin.flush()  # type: ignore[union-attr]
                if w.stdout.readline().strip() != "ok":  # type: ignore[union-attr]
                    sys.exit(f"the worker of {w.args[-1]} stopped (see its error above)")
        results = []
        for w in workers:
            w.stdin.write("done\n")  # type: ignore[union-attr]
            w.stdin.flush()  # type: ignore[union-attr]
            results.append(json.loads(w.stdout.readline()))  # type: ignore[union-attr]
    finally:
        for w in workers:
            w.stdin.close()  # type: ignore[union-attr]
            w.wait(timeout=30)
    labels = ["this tree"] + list(args.baseline)
    print(f"per-tick thread CPU median / p99 [µs]; {args.rounds} interleaved rounds; scalar path, uninstrumented")
    for i, (label, tree) in enumerate(zip(labels, trees)):
        commit = subprocess.run(["git", "-C", str(tree), "log", "-1", "--format=%h %s"], capture_output=True, text=True, check=False).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no", "--", "labctl"], capture_output=True, text=True, check=False).stdout
        commit = ("(+ uncommitted labctl changes) " if dirty.strip() else "") + commit
        print(f"  [{i}] {label}: {commit[:90]}")
    head = f"{'':28}" + "".join(f"{f'[{i}] median/p99':>22}" for i in range(len(trees))) + "".join(
        f"{f'[0]/[{i}]':>9}" for i in range(1, len(trees)))
    print(head)
    print("-" * len(head))
    rows = []
    for cell in results[0]:
        for part in results[0][cell]:
            stats = []
            for res in results:
                arr = np.asarray(res[cell][part][1:])
                stats.append((float(np.median(arr)) * 1e6, float(np.quantile(arr, 0.99)) * 1e6, len(arr)))
            label = f"{cell} {'whole tick' if part == 'tick' else 'sim step'}"
            line = f"{label:28}" + "".join(f"{f'{m:8.2f} / {q:<8.2f}':>22}" for m, q, _ in stats)
            line += "".join(f"{stats[0][0] / st[0]:9.3f}" for st in stats[1:])
            print(line)
            rows.append({"cell": cell, "part": part, "trees": [str(t) for t in trees],
                         "median_us": [m for m, _, _ in stats], "p99_us": [q for _, q, _ in stats], "ticks": [c for _, _, c in stats]})
    if args.json:
        args.json.write_text(json.dumps({"compare": rows}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=SIZES)
    ap.add_argument("--kinds", nargs="+", default=["chain", "tree"])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--ticks", type=int, default=200, help="ticks per cell per round (at most)")
    ap.add_argument("--budget", type=float, default=0.3, help="seconds per cell per round (at most)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument(
        "--pose-arrays", action="store_true",
        help="frames carry a PoseArray (a vectorised source) instead of a dict of Pose (what a mocap driver gives)",
    )
    ap.add_argument("--baseline", nargs="+", default=[], metavar="TREE_OR_REV",
                    help="source trees or git revisions (a temporary worktree each) to compare with this one: "
                         "scalar whole tick and sim loop")
    ap.add_argument("--worker", metavar="PATH", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker or args.baseline:
        if args.sizes == SIZES:
            args.sizes = [3]
        (worker_main if args.worker else compare_main)(args)
        return
    cells = [
        Cell(n, kind, path, args.ticks, args.pose_arrays) for n in args.sizes for kind in args.kinds for path in ("scalar", "array")
    ]
    for cell in cells:  # warm-up: first measurements initialise every observer, caches, code paths
        cell.run(0.05)
        cell.times = {p: [] for p in PARTS}
    for r in range(args.rounds):
        order = cells[r % len(cells):] + cells[: r % len(cells)]
        for cell in order:
            cell.run(args.budget)
    rows = []
    for cell in cells:
        rows.append({"n": cell.n, "kind": cell.kind, "path": cell.path, **cell.summary()})
    source = "PoseArray" if args.pose_arrays else "dict of Pose"
    print(f"median / p99 per tick [µs]; {args.rounds} interleaved rounds; frames: {source}; ARRAY_MIN_ROBOTS = {ARRAY_MIN_ROBOTS}")
    head = (
        f"{'N':>5} {'kind':5} | {'controller scalar':>17} {'array':>15} | {'supervisor scalar':>17} {'array':>15} | "
        f"{'whole tick scalar':>17} {'array':>15} | {'tick CPU scalar':>17} {'array':>15} | {'x':>5} {'µs/robot':>8} {'stopped':>7}"
    )
    print(head)
    print("-" * len(head))
    by = {(r["n"], r["kind"], r["path"]): r for r in rows}
    crossover: dict[str, int | None] = {}
    for kind in args.kinds:
        crossover[kind] = None
        for n in args.sizes:
            s, a = by[(n, kind, "scalar")], by[(n, kind, "array")]

            def cell(row, part):
                return f"{row[part + '_median_us']:8.1f}/{row[part + '_p99_us']:<8.1f}"

            ratio = s["tick_cpu_median_us"] / a["tick_cpu_median_us"]
            if crossover[kind] is None and ratio > 1.0:
                crossover[kind] = n
            print(
                f"{n:5d} {kind:5} | {cell(s, 'controller'):>17} {cell(a, 'controller'):>15} | "
                f"{cell(s, 'supervisor'):>17} {cell(a, 'supervisor'):>15} | {cell(s, 'tick'):>17} {cell(a, 'tick'):>15} | "
                f"{cell(s, 'tick_cpu'):>17} {cell(a, 'tick_cpu'):>15} | "
                f"{ratio:5.1f} {a['tick_cpu_median_us'] / n:8.2f} {int(a['stopped_at_end']):7d}"
            )
    print(f"crossover (smallest N where the array tick's CPU median is below the scalar one): {crossover}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "crossover": crossover}, indent=1))


if __name__ == "__main__":
    main()
