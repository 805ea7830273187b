"""Simulation speed and controller compute per tick.

    .venv/bin/python benchmarks/bench_sim.py [--repeats 15]

1. The paper's 30 s three-robot experiment 1 (ADRC and PI) simulated end to end, repeated:
   median and p99 wall time and the real-time factor (target: ≥ 100×, ≤ 0.3 s).
2. Controller compute per tick (every robot's compute + saturation + observer update, no
   plant) for formations of 3, 30 and 300 robots (a binary tree): median and p99 per tick,
   with the collector paused inside ticks as the daemon does.
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from pathlib import Path

import numpy as np
import yaml

from labctl.build import build_formation_controller
from labctl.core.kinematics import Pose
from labctl.gcpause import collector_paused
from labctl.profile import parse_profile
from labctl.sim.experiment import simulate

PROFILES = Path(__file__).resolve().parent.parent / "profiles"


def _quantiles(samples: list[float]) -> tuple[float, float]:
    arr = np.asarray(samples)
    return float(np.median(arr)), float(np.quantile(arr, 0.99))


def bench_experiment(name: str, repeats: int) -> None:
    profile = parse_profile(yaml.safe_load((PROFILES / f"{name}.yaml").read_text()), name)
    simulate(profile)  # warm-up
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(profile)
        walls.append(time.perf_counter() - t0)
    med, p99 = _quantiles(walls)
    print(
        f"{name:18s} {profile.duration_s:.0f} s sim, {len(profile.robots)} robots: wall median {med * 1e3:7.1f} ms, "
        f"p99 {p99 * 1e3:7.1f} ms, min {min(walls) * 1e3:7.1f} ms -> {profile.duration_s / med:6.0f}x real time"
    )


def formation_profile(n_robots: int, controller: str) -> dict:
    """A leader and n−1 followers: each robot follows robot ⌊(i−1)/2⌋ (a binary tree)."""
    base = yaml.safe_load((PROFILES / "paper-exp1-adrc.yaml").read_text())
    robots = [{"name": "N0", "trajectory": {"kind": "circle", "radius": 0.5, "period_s": 30.0}}]
    for i in range(1, n_robots):
        robots.append(
            {"name": f"N{i}", "follows": f"N{(i - 1) // 2}", "formation": [{"d": 0.25, "alpha": 1.2 if i % 2 else -1.2}]}
        )
    base.update(robots=robots, controller=controller, name=f"tree-{n_robots}")
    return base


def bench_controller(n_robots: int, controller: str, ticks: int) -> tuple[float, float]:
    profile = parse_profile(formation_profile(n_robots, controller))
    fc = build_formation_controller(profile)
    rng = np.random.default_rng(0)
    poses = {r.name: Pose(*(rng.uniform(-2, 2, 2)), float(rng.uniform(-math.pi, math.pi))) for r in profile.robots}
    state: dict = {}
    per_tick = []
    with collector_paused():  # as in the daemon: no collection inside a tick, young ones between
        for k in range(ticks):
            t0 = time.perf_counter()
            state, results = fc.compute(state, k * profile.tick_s, poses)
            state = fc.update(state, results, {n: r.command for n, r in results.items()})
            per_tick.append(time.perf_counter() - t0)
            gc.collect(0)
    return _quantiles(per_tick[ticks // 10 :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--ticks", type=int, default=2000)
    args = parser.parse_args()
    print("== 30 s three-robot experiment, simulated (virtual clock) ==")
    for name in ("paper-exp1-adrc", "paper-exp1-pi", "paper-exp2-adrc"):
        bench_experiment(name, args.repeats)
    print("== controller compute per tick (compute + saturate + update, all robots) ==")
    for n in (3, 30, 300):
        for controller in ("adrc", "pi"):
            med, p99 = bench_controller(n, controller, args.ticks if n < 300 else args.ticks // 4)
            print(
                f"{n:4d} robots {controller:4s}: median {med * 1e6:8.1f} us/tick, p99 {p99 * 1e6:8.1f} us/tick, "
                f"{med * 1e6 / n:5.2f} us/robot  ({med / 0.005 * 100:5.1f} % of a 5 ms tick)"
            )


if __name__ == "__main__":
    main()
