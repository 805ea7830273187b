"""Tick time against formation size: the scalar tick (main's code) and the array tick, side by side.

    .venv/bin/python benchmarks/bench_tick_scale.py                       # N = 3 … 3000, chains and trees
    .venv/bin/python benchmarks/bench_tick_scale.py --sizes 3 10 30 --rounds 5 --json out.json
    .venv/bin/python benchmarks/bench_tick_scale.py --sizes 1000 3000 --pose-arrays   # a vectorised source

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
one). The collector is paused inside ticks, as the daemon does. Safety limits are the profile
defaults except the geofence, ±1000 m (a 3000-robot chain is 900 m long).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from labctl.gcpause import collector_paused  # noqa: E402
from labctl.runtime.control_tick import ARRAY_MIN_ROBOTS, ControlTick  # noqa: E402
from labctl.runtime.pose_gate_array import PoseArray  # noqa: E402
from tests.tick_formations import formation_profile, frame_of, lattice_poses  # noqa: E402

SAFETY = {"geofence": {"x": [-1000.0, 1000.0], "y": [-1000.0, 1000.0]}}
SPACING = 0.3
PARTS = ("controller", "supervisor", "tick", "tick_cpu")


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
        self._instrument()

    def _instrument(self) -> None:
        """Wrap the parts' entry points with timers (a few 0.1 µs per tick, on both paths)."""
        tick = self.tick
        ctrl = tick.array_controller if self.path == "array" else tick.controller
        acc = self._acc = {"controller": 0.0, "supervisor": 0.0}
        clock = time.perf_counter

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

    def run(self, budget_s: float) -> None:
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
            times["tick"].append(t1 - t0)
            times["tick_cpu"].append(c1 - c0)
            times["controller"].append(acc["controller"])
            times["supervisor"].append(acc["supervisor"])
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 10, 30, 50, 100, 300, 1000, 3000])
    ap.add_argument("--kinds", nargs="+", default=["chain", "tree"])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--ticks", type=int, default=200, help="ticks per cell per round (at most)")
    ap.add_argument("--budget", type=float, default=0.3, help="seconds per cell per round (at most)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument(
        "--pose-arrays", action="store_true",
        help="frames carry a PoseArray (a vectorised source) instead of a dict of Pose (what a mocap driver gives)",
    )
    args = ap.parse_args()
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
