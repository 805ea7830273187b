"""The shipped tuned profiles against the paper's gains on seeds neither the tuning nor its own
check used: leader position RMS per window (median and worst seed), follower RMS, effort ratio.

    .venv/bin/python benchmarks/check_tuned.py [--seeds 10] [--first 2000] [--jobs 2]

Errors are measured (pose measurement − reference), as ``labctl sim`` reports them; effort is
``labctl tune``'s: per robot max(ω RMS ratio, per-tick command change ratio) against the paper's
gains, here per seed (worst robot) with the median and worst seed shown.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from labctl.profile import load_profile
from labctl.tuning.evaluate import evaluate_seed, worst_effort
from labctl.tuning.search import seed_pool

PROFILES = Path(__file__).resolve().parent.parent / "profiles"
PAIRS = (("paper-exp1-adrc", "paper-exp1-adrc-tuned"), ("paper-exp2-adrc", "paper-exp2-adrc-tuned"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first", type=int, default=2000)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    seeds = list(range(args.first, args.first + args.seeds))
    with seed_pool(args.jobs) as pool:
        for base_name, tuned_name in PAIRS:
            runs = {}
            for name in (base_name, tuned_name):
                data = load_profile(PROFILES / f"{name}.yaml").model_dump(mode="json")
                runs[name] = list(pool.map(evaluate_seed, [data] * len(seeds), seeds)) if pool else [
                    evaluate_seed(data, s) for s in seeds]
            print(f"\n{tuned_name} vs {base_name}, seeds {seeds[0]}-{seeds[-1]} (median [worst seed])")
            print(f"{'':34} {'paper gains':>22} {'tuned':>22}")
            for key in runs[base_name][0].errors:
                robot, signal, window = key
                unit = "mm" if signal in ("position", "distance") else "mrad"
                cells = []
                for name in (base_name, tuned_name):
                    v = 1e3 * np.array([r.errors[key] for r in runs[name]])
                    cells.append(f"{np.median(v):9.3f} [{v.max():8.3f}]")
                print(f"{robot} {signal} RMS {window} [{unit}]".ljust(34), *(c.rjust(22) for c in cells))
            effort = np.array([worst_effort(t, b) for t, b in zip(runs[tuned_name], runs[base_name])])
            print(f"{'effort ratio (worst robot)':34} {'1.00':>22} {f'{np.median(effort):9.3f} [{effort.max():8.3f}]':>22}")
            print(f"{'bounded (all seeds)':34} {all(r.bounded for r in runs[base_name])!s:>22} "
                  f"{all(r.bounded for r in runs[tuned_name])!s:>22}")


if __name__ == "__main__":
    main()
