"""Saturation at a steep slope: the paper's ADRC, ADRC with conditional integration of ẑ, and PI.

Experiment 2 (profiles/paper-exp2-adrc.yaml) with its slope raised to ``--slope-deg`` and the
wheel-speed limit lowered until the followers saturate climbing it. Per variant and wheel
limit, median over seeds of each follower's distance / angle error RMS over 5–30 s [m, rad],
the share of ticks whose command was saturated [%], and the safety stops (out of view,
singular). Run: ``.venv/bin/python benchmarks/bench_saturation.py --seeds 3``.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from labctl.cli.common import resolve_profile
from labctl.metrics import compute_metrics, window_key
from labctl.profile import parse_profile
from labctl.sim.experiment import simulate

VARIANTS = {
    "PI": ("pi", False),
    "ADRC (paper)": ("adrc", False),
    "ADRC, ẑ held while saturated": ("adrc", True),
}


def variant_profile(controller: str, saturation_aware: bool, slope_deg: float, wheel_max: float, seed: int):
    data = resolve_profile("paper-exp2-adrc").model_dump()
    data.update(controller=controller, seed=seed, name="exp2-steep")
    data["plant"]["slopes"][0]["angle_deg"] = slope_deg
    data["geometry"]["wheel_speed_max"] = wheel_max
    for role in ("leader_gains", "follower_gains"):
        data[role]["saturation_aware"] = saturation_aware
    return parse_profile(data)


def measure(profile) -> dict[str, float]:
    log = simulate(profile)
    window = (5.0, profile.duration_s)
    spec = profile.metrics
    rms = {(r.robot, sig.signal): sig.rms[window_key(window)]
           for r in compute_metrics(log, [window], spec.position_band_m, spec.distance_band_m, spec.angle_band_rad)
           for sig in r.signals}
    out: dict[str, float] = {}
    for i, name in enumerate(log.names):
        if log.leader_of[name] is None:
            continue
        out[f"{name} d RMS mm"] = 1e3 * rms[(name, "distance")]
        out[f"{name} α RMS rad"] = rms[(name, "angle")]
        out[f"{name} saturated %"] = 100.0 * float(np.mean(np.asarray(log.saturated)[:, i]))
    out["stops"] = float(sum(1 for e in log.meta["events"] if e["reason"] in ("out_of_view", "singular")))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--slope-deg", type=float, default=20.0)
    parser.add_argument("--wheel-max", type=float, nargs="+", default=[30.0, 8.0, 6.0], help="wheel speed limits [rad/s]")
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    for wheel_max in args.wheel_max:
        rows = {}
        for label, (controller, aware) in VARIANTS.items():
            runs = [measure(variant_profile(controller, aware, args.slope_deg, wheel_max, s)) for s in range(args.seeds)]
            rows[label] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        keys = list(next(iter(rows.values())))
        print(f"\nslope {args.slope_deg:g}°, wheel limit {wheel_max:g} rad/s, median of {args.seeds} seeds, errors over 5–30 s")
        print("| variant | " + " | ".join(keys) + " |")
        print("|---|" + "---|" * len(keys))
        for label, row in rows.items():
            print(f"| {label} | " + " | ".join(f"{row[k]:.3g}" for k in keys) + " |")


if __name__ == "__main__":
    main()
