"""Validation of ``labctl identify``: sessions simulated with known plants, identified, re-simulated.

For each case the paper's experiment 1 (ADRC, 30 s; one case with the PI baseline, one experiment 2 with its ramp) is simulated with a known motor lag τ,
command delay, wheel-speed scale and slip and recorded as a session (log.mcap, as
``labctl sim`` writes it); the session is identified from its log (commands and measured
poses only, never the simulator's truth); then the session's profile with the identified plant
is simulated again (same seed, and another seed) and its tracking errors are compared.

Pass criteria (issue 13): every identified parameter within 10 % of the true value (the delay
exactly; slip fractions within 10 % or 0.005; delay·h + τ shown too), and the re-simulated RMS errors (leader position,
follower distance and angle, every metric window) within 20 % of the session's. That second
criterion is weak: the errors are dominated by the controller and the noise, so the table also
shows the Δ of an ideal plant (no lag, delay or slip) as a control; the parameters' 10 % is the test.

    .venv/bin/python benchmarks/identify_validation.py            # the full table (~3 min on a free core)
    .venv/bin/python benchmarks/identify_validation.py --quick    # 4 cases, 15 s runs
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

from labctl.cli.common import resolve_profile
from labctl.identification.session import identified_profile, identify_session, plant_section
from labctl.profile import Profile, parse_profile
from labctl.session.format import new_session_dir
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from labctl.tuning.evaluate import summarize

PAPER_SLIP = {"longitudinal": 0.05, "lateral": 0.03, "variation": 0.5, "period_s": 6.0}
NO_SLIP = {"longitudinal": 0.0, "lateral": 0.0, "variation": 0.0, "period_s": 6.0}
STRONG_SLIP = {"longitudinal": 0.10, "lateral": -0.05, "variation": 0.3, "period_s": 4.0}

# (τ [s], delay [ticks], scale [-], slip): the paper profile's plant, one parameter varied at a time, and mixed cases
CASES = [
    (0.02, 1, 1.0, PAPER_SLIP),
    (0.01, 1, 1.0, PAPER_SLIP),
    (0.04, 1, 1.0, PAPER_SLIP),
    (0.02, 0, 1.0, PAPER_SLIP),
    (0.02, 3, 1.0, PAPER_SLIP),
    (0.02, 1, 0.9, PAPER_SLIP),
    (0.02, 1, 1.1, PAPER_SLIP),
    (0.02, 1, 1.0, NO_SLIP),
    (0.02, 1, 1.0, STRONG_SLIP),
    (0.01, 3, 0.9, STRONG_SLIP),
    (0.04, 0, 1.1, NO_SLIP),
    (0.04, 3, 1.0, PAPER_SLIP),
    (0.02, 1, 1.0, PAPER_SLIP, "paper-exp1-pi"),  # the PI baseline's commands
    (0.02, 1, 1.0, PAPER_SLIP, "paper-exp2-adrc"),  # the 10° ramp: slopes taken as known from the profile
]
QUICK = [CASES[0], CASES[1], CASES[4], CASES[9]]


def case_profile(tau: float, delay: int, scale: float, slip: dict, duration: float, seed: int,
                 name: str = "paper-exp1-adrc") -> Profile:
    base = resolve_profile(name).model_dump(mode="json")
    base.update(duration_s=duration, seed=seed, name=f"ident-{name.removeprefix('paper-')}-t{tau:g}-d{delay}-s{scale:g}")
    base["plant"].update(motor_time_constant_s=tau, command_delay_ticks=delay, wheel_speed_scale=scale, slip=dict(slip))
    return parse_profile(base, "validation case")


def record(profile: Profile, root: Path):
    """Simulate ``profile`` into a session under ``root``; (folder, run log)."""
    folder = new_session_dir(root, profile.name)
    recorder = SessionRecorder(folder, profile, "sim")
    log = simulate(profile, None, recorder)
    recorder.finalize(exit_code=0, reason="simulation completed")
    return folder, log


def rms_errors(log, profile: Profile) -> dict[str, float]:
    """RMS per 'robot signal window' as labctl sim and labctl tune measure it (labctl.tuning.evaluate.summarize)."""
    return {" ".join(key): value for key, value in summarize(log, profile).errors.items()}


def worst_ratio(a: dict[str, float], b: dict[str, float]) -> tuple[float, str]:
    """The largest |b/a − 1| over the metrics, and which."""
    worst, which = 0.0, ""
    for key, ref in a.items():
        if ref > 0 and math.isfinite(ref) and math.isfinite(b[key]):
            dev = abs(b[key] / ref - 1.0)
            if dev > worst:
                worst, which = dev, key
    return worst, which


def within(name: str, true: float, got: float) -> bool:
    if name == "command_delay_ticks":
        return round(got) == true
    if name.startswith("slip."):
        return abs(got - true) <= max(0.1 * abs(true), 0.005)
    return abs(got - true) <= 0.1 * abs(true)


def run_case(case, duration: float, seed: int, root: Path, replicates: int) -> dict:
    tau, delay, scale, slip, *name = case
    profile = case_profile(tau, delay, scale, slip, duration, seed, *name)
    folder, log = record(profile, root)
    t0 = time.process_time()
    session_profile, result, _ = identify_session(folder, replicates=replicates)
    cpu = time.process_time() - t0
    plant = plant_section(session_profile, result)
    truth = {"motor_time_constant_s": tau, "command_delay_ticks": delay, "wheel_speed_scale": scale,
             "slip.longitudinal": slip["longitudinal"], "slip.lateral": slip["lateral"]}
    if slip["longitudinal"] or slip["lateral"]:
        truth.update({"slip.variation": slip["variation"], "slip.period_s": slip["period_s"]})
    truth["loop_lag_s"] = delay * profile.tick_s + tau
    params = {}
    for name, true in truth.items():
        e = result.estimates[name]
        params[name] = {"true": true, "value": e.value, "low": e.low, "high": e.high, "ok": within(name, true, e.value)}
    session_rms = rms_errors(log, profile)
    resim = identified_profile(session_profile, plant)
    same = rms_errors(simulate(resim), resim)
    other_profile = parse_profile({**resim.model_dump(mode="json"), "seed": seed + 1000}, "other seed")
    true_other = parse_profile({**profile.model_dump(mode="json"), "seed": seed + 1000}, "other seed")
    other = rms_errors(simulate(other_profile), other_profile)
    other_true = rms_errors(simulate(true_other), true_other)
    same_dev, same_key = worst_ratio(session_rms, same)
    wrong = plant_without_lag_delay_slip(session_profile)
    wrong_dev, _ = worst_ratio(session_rms, rms_errors(simulate(wrong), wrong))
    other_dev, other_key = worst_ratio(other_true, other)
    return {
        "case": {"profile": profile.name, "tau": tau, "delay": delay, "scale": scale, "slip": slip, "seed": seed,
                 "duration_s": duration},
        "params": params, "identify_cpu_s": cpu,
        "resim_same_seed": {"worst": same_dev, "metric": same_key},
        "resim_ideal_plant": {"worst": wrong_dev},
        "resim_other_seed": {"worst": other_dev, "metric": other_key},
        "ok": all(p["ok"] for p in params.values()) and same_dev <= 0.2 and other_dev <= 0.2,
    }


def plant_without_lag_delay_slip(profile: Profile) -> Profile:
    """The session's profile on an ideal floor (τ = 0, no delay, scale 1, no slip): the control for
    the re-simulation criterion (how far a plant that is wrong in every identified field lands)."""
    data = profile.model_dump(mode="json")
    data["plant"].update(motor_time_constant_s=0.0, command_delay_ticks=0, wheel_speed_scale=1.0, slip=dict(NO_SLIP))
    return parse_profile(data, "ideal plant")


def fmt(name: str, p: dict) -> str:
    if name == "command_delay_ticks":
        return f"{p['value']:.0f} [{p['low']:.0f}, {p['high']:.0f}]"
    if name.startswith("slip.") and name != "slip.period_s":
        return f"{p['value']:.3f} [{p['low']:.3f}, {p['high']:.3f}]"
    digits = 4 if name in ("motor_time_constant_s", "loop_lag_s") else 3
    return f"{p['value']:.{digits}f} [{p['low']:.{digits}f}, {p['high']:.{digits}f}]"


def print_table(rows: list[dict]) -> None:
    cols = ["motor_time_constant_s", "command_delay_ticks", "loop_lag_s", "wheel_speed_scale", "slip.longitudinal",
            "slip.lateral", "slip.variation", "slip.period_s"]
    heads = ["τ [s]", "delay", "delay·h+τ [s]", "scale", "slip long", "slip lat", "variation", "period [s]"]
    print("| true (τ, delay, scale, slip long/lat/var/period) | " + " | ".join(heads) + " | re-sim Δ same seed | other seed | ideal plant (control) | ok |")
    print("|" + "---|" * (len(cols) + 5))
    for r in rows:
        c = r["case"]
        s = c["slip"]
        label = c["profile"].split("-t")[0].removeprefix("ident-")
        true = ("" if label == "exp1-adrc" else f"{label}: ") + f"{c['tau']:g}, {c['delay']}, {c['scale']:g}, {s['longitudinal']:g}/{s['lateral']:g}/{s['variation']:g}/{s['period_s']:g}"
        cells = []
        for name in cols:
            p = r["params"].get(name)
            cells.append("—" if p is None else fmt(name, p) + ("" if p["ok"] else " ✗"))
        print(f"| {true} | " + " | ".join(cells)
              + f" | {100 * r['resim_same_seed']['worst']:.1f} % | {100 * r['resim_other_seed']['worst']:.1f} % | {100 * r['resim_ideal_plant']['worst']:.0f} % | {'yes' if r['ok'] else 'NO'} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 cases of 15 s")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per case (1, 2, ...)")
    ap.add_argument("--duration", type=float, default=None, help="run length [s] (30; 15 with --quick)")
    ap.add_argument("--replicates", type=int, default=200, help="bootstrap replicates")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args()
    cases = QUICK if args.quick else CASES
    duration = args.duration or (15.0 if args.quick else 30.0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="labctl-identify-") as tmp:
        for seed in range(1, args.seeds + 1):
            for case in cases:
                row = run_case(case, duration, seed, Path(tmp), args.replicates)
                rows.append(row)
                print(f"case {row['case']['tau']:g}/{row['case']['delay']}/{row['case']['scale']:g} seed {seed}: "
                      f"{'ok' if row['ok'] else 'FAIL'} ({row['identify_cpu_s']:.1f} s CPU)", file=sys.stderr, flush=True)
    print(f"identification validation: paper-exp1-adrc unless named (exp1-pi, exp2-adrc with its ramp), {duration:g} s runs, seeds 1..{args.seeds}; 95 % CI: "
          "moving-block bootstrap (2 s segments); re-sim Δ: worst |RMS ratio − 1| over leader position, follower d and α, all windows; "
          "ideal plant: the same Δ for τ = 0, no delay, scale 1, no slip (how much the 20 % criterion discriminates: "
          "τ ×2 or 2 extra ticks of delay alone move it by only 3-6 %)\n")
    print_table(rows)
    passed = sum(r["ok"] for r in rows)
    print(f"\n{passed}/{len(rows)} cases pass")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0 if passed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
