"""Cost of the loop certificate (labctl.stability.certify_profile), which ``labctl tune`` calls per candidate.

    .venv/bin/python benchmarks/bench_certificate.py [--rounds 200]

Profiles: paper-exp1-adrc (m = 1), the same with m = 2 and m = 4 (larger observers, more
crossovers), paper-exp1-pi, and a 500-robot chain (the certificate is per robot and channel;
robots with the same gains share one analysis). Rounds are interleaved across profiles; median
and p99 per call [ms]. The machine may be shared: read medians, compare within one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import yaml

from labctl.profile import parse_profile
from labctl.stability import certify_profile

PROFILES = Path(__file__).resolve().parent.parent / "profiles"


def profile_dict(name: str) -> dict:
    return yaml.safe_load((PROFILES / f"{name}.yaml").read_text())


def _states(data: dict, m: int) -> dict:
    return {**data, "leader_gains": {**data["leader_gains"], "extended_states": m},
            "follower_gains": {**data["follower_gains"], "extended_states": m}}


def _chain(data: dict, n: int) -> dict:
    first = data["robots"][1]
    robots = [data["robots"][0]] + [
        {"name": f"F{i}", "follows": data["robots"][0]["name"] if i == 0 else f"F{i - 1}", "formation": first["formation"]}
        for i in range(n - 1)
    ]
    return {**data, "robots": robots, "duration_s": 1.0, "safety": {"min_distance_m": 0.0}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=200)
    args = parser.parse_args()
    base = profile_dict("paper-exp1-adrc")
    cases = {
        "paper-exp1-adrc (m=1)": base,
        "m=2": _states(base, 2),
        "m=4": _states(base, 4),
        "paper-exp1-pi": profile_dict("paper-exp1-pi"),
        "500-robot chain": _chain(base, 500),
    }
    profiles = {name: parse_profile(data, name) for name, data in cases.items()}
    times: dict[str, list[float]] = {name: [] for name in profiles}
    for _ in range(args.rounds):
        for name, profile in profiles.items():
            t0 = time.perf_counter()
            certify_profile(profile)
            times[name].append(time.perf_counter() - t0)
    print(f"{'profile':24s} {'median [ms]':>12s} {'p99 [ms]':>10s}")
    for name, samples in times.items():
        s = np.array(samples) * 1e3
        print(f"{name:24s} {np.median(s):12.2f} {np.percentile(s, 99):10.2f}")


if __name__ == "__main__":
    main()
