"""The follower observer's reference-step shift vs the literal eq. (11), at the α* = π/2 → π/4 step.

labctl's FollowerADRC shifts the observer's ê by the reference step Δη* at the instant it
happens (e = η − η* jumps by −Δη* at a known time); the literal eq. (11) reads the jump as
a disturbance. Per experiment and variant: median over seeds of the followers' α error RMS
over 15–20 s [rad], distance error RMS over 15–20 s [mm], and the peak |ẑ_α| after the step.
Run: ``.venv/bin/python benchmarks/bench_reference_step.py --seeds 5``.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from labctl.cli.common import resolve_profile
from labctl.core.control import FollowerADRC
from labctl.metrics import compute_metrics, window_key
from labctl.profile import parse_profile
from labctl.sim.experiment import SimulatedLab


class LiteralEq11Follower(FollowerADRC):
    """FollowerADRC without the reference-step shift: the observer of eq. (11) as written."""

    def update(self, state, out, u_applied):  # type: ignore[override]
        ch_d, ch_a, _ = state
        ch_d, ch_a = self._advance(ch_d, ch_a, out, u_applied)
        return (ch_d, ch_a, out.reference)


def run(name: str, seed: int, literal: bool):
    profile = parse_profile({**resolve_profile(name).model_dump(), "seed": seed, "duration_s": 20.0})
    lab = SimulatedLab(profile)
    controller = lab.tick.controller
    if literal:
        for follower, law in list(controller.follower_laws.items()):
            twin = LiteralEq11Follower.__new__(LiteralEq11Follower)
            twin.__dict__.update(law.__dict__)
            controller.follower_laws[follower] = twin
            controller._laws[follower] = twin
        controller._followers = [
            (n, leader, controller.follower_laws[n], schedule, geometry)
            for n, leader, _, schedule, geometry in controller._followers
        ]
    for k in range(profile.n_ticks()):
        lab.step(k)
    return lab.result(), profile


WINDOW = (15.0, 20.0)
"""After the α* step at 15 s [s]."""


def figures(log, profile) -> dict[str, float]:
    spec = profile.metrics
    rms = {(r.robot, sig.signal): sig.rms[window_key(WINDOW)]
           for r in compute_metrics(log, [WINDOW], spec.position_band_m, spec.distance_band_m, spec.angle_band_rad)
           for sig in r.signals}
    window = (log.t >= WINDOW[0]) & (log.t < WINDOW[1])
    out = {}
    for i, name in enumerate(log.names):
        if log.leader_of[name] is None:
            continue
        out[f"{name} α RMS rad"] = rms[(name, "angle")]
        out[f"{name} d RMS mm"] = 1e3 * rms[(name, "distance")]
        out[f"{name} peak |ẑ_α|"] = float(np.max(np.abs(log.z_hat[window, i, 1])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    for name in ("paper-exp1-adrc", "paper-exp2-adrc"):
        rows = {}
        for label, literal in (("shifted at the step (labctl)", False), ("literal eq. (11)", True)):
            runs = [figures(*run(name, s, literal)) for s in range(args.seeds)]
            rows[label] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        keys = list(next(iter(rows.values())))
        print(f"\n{name}, 15–20 s, median of {args.seeds} seeds")
        print("| observer | " + " | ".join(keys) + " |")
        print("|---|" + "---|" * len(keys))
        for label, row in rows.items():
            print(f"| {label} | " + " | ".join(f"{row[k]:.3g}" for k in keys) + " |")


if __name__ == "__main__":
    main()
