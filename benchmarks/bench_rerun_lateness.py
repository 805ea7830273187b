"""Tick lateness p99 with Rerun off, streaming to a gRPC server (``serve``) and saving an ``.rrd``
(``save``), side by side in interleaved rounds, with a verdict on the issue's criterion
(issue 12: p99 with Rerun on within 10 % of off).

    .venv/bin/python benchmarks/bench_rerun_lateness.py                        # 12 rounds × 10 s
    .venv/bin/python benchmarks/bench_rerun_lateness.py --rounds 20 --slice 10
    .venv/bin/python benchmarks/bench_rerun_lateness.py --baseline <commit>     # before / after

Each slice is a fresh process (``--one-slice``) running one real-time daemon
(``bench_telemetry.run_slice``: RealTimeClock, the sim drivers of paper-exp1-adrc, h = 5 ms),
set up as ``labctl run`` sets itself up: SCHED_FIFO (when permitted), then the keep-awake pin
(``--keep-cpu-awake``), then the Rerun writer, which moves off the pinned CPU. ``--orders
pin-first,writer-first`` adds the order ``labctl run`` had before (writer started before the
pin: it stays on every CPU) as variants ``…/writer-first`` in the same rounds. The order of the variants
rotates every round, so the machine's noise hits each alike. ``--baseline REV`` adds the same
variants run with the code of REV (a temporary git worktree, :mod:`worktrees`, on PYTHONPATH; or
an existing checkout given as a directory), in the same rounds.

Lateness is kept in ns (CLOCK_MONOTONIC) and p99s are printed to 0.01 µs. Per variant: the
median over rounds of the slice p99 and max, missed ticks and drops (totals), and the paired
ratio — each round's on-slice p99 over the off-slice p99 of the same round and code — as
its median with a 95 % bootstrap interval (rounds resampled, ``--resamples``). Verdict:
``within 10 %`` when the interval's upper end is ≤ 1.10, ``NOT within 10 %`` when its lower
end is > 1.10, else ``undecided`` (run more rounds). Noise on a shared machine widens the
interval; it does not bias the paired ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worktrees import code_tree, tree_env

VARIANTS = ("off", "serve", "save")
ORDERS = ("pin-first", "writer-first")
LIMIT = 1.10
"""The issue's criterion: p99 with Rerun on ≤ 1.10 × p99 with Rerun off."""


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def one_slice(args: argparse.Namespace) -> dict:
    """Run one slice of ``args.one_slice`` in this process, as ``labctl run`` would; its figures [µs]."""
    import bench_telemetry
    from bench_telemetry import Result, run_slice

    from labctl.runtime.clock import restore_normal_priority, try_realtime_priority
    from labctl.runtime.keepawake import start_if_wanted

    os.environ.setdefault("RERUN_ANALYTICS", "0")
    variant = args.one_slice
    fifo = args.fifo and try_realtime_priority()  # before the writer starts, as labctl run does
    awake = None

    class Sink(bench_telemetry.RerunTelemetry):  # type: ignore[misc, valid-type]
        def start(self) -> None:  # pin-first: as labctl run does; writer-first: as it did before
            nonlocal awake
            if args.order == "pin-first":
                awake = start_if_wanted(args.keep_cpu_awake)
            super().start()
            if args.order == "writer-first":
                awake = start_if_wanted(args.keep_cpu_awake)

    bench_telemetry.RerunTelemetry = Sink
    if variant == "off":
        awake = start_if_wanted(args.keep_cpu_awake)
    res = Result(variant)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-rerun-lateness-") as tmp:
            args.target = "save" if variant == "save" else "serve"
            asyncio.run(run_slice("off" if variant == "off" else "rerun", args, res, Path(tmp), 0))
    finally:
        if awake is not None:
            awake.stop()
        if fifo:
            restore_normal_priority()
    lat = np.frombuffer(res.lateness, dtype=np.float64)
    q = np.quantile(lat, (0.5, 0.99)) if len(lat) else (math.nan, math.nan)
    return {"ticks": len(lat), "median_us": float(q[0]) * 1e6, "p99_us": float(q[1]) * 1e6,
            "max_us": float(lat.max()) * 1e6 if len(lat) else math.nan, "missed": res.missed,
            "drops": res.hub_drops + res.send_drops, "failures": res.failures, "fifo": bool(fifo),
            "pinned": awake is not None, "code": str(Path(sys.modules["labctl"].__file__).resolve().parent.parent)}


def run_one(args: argparse.Namespace, variant: str, code: Path | None, order: str) -> dict:
    """One slice in a fresh process; ``code``: a checkout whose labctl it imports (None: this one)."""
    env = tree_env(code) if code is not None else dict(os.environ)
    cmd = [sys.executable, __file__, "--one-slice", variant, "--slice", str(args.slice), "--port", str(args.port),
           "--warmup", str(args.warmup), "--keep-cpu-awake", args.keep_cpu_awake, "--order", order] + ([] if args.fifo else ["--no-fifo"])
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.slice * 4 + 120,
                          check=False)
    try:
        return json.loads(done.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"p99_us": math.nan, "max_us": math.nan, "median_us": math.nan, "ticks": 0, "missed": 0, "drops": 0,
                "failures": [f"slice failed (exit {done.returncode}): {tail}"], "fifo": False, "pinned": False}


def bootstrap_median(x: np.ndarray, resamples: int, seed: int = 12) -> tuple[float, float, float]:
    """Median of ``x`` and its 95 % percentile-bootstrap interval (NaNs left out)."""
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    meds = np.median(rng.choice(x, size=(resamples, len(x)), replace=True), axis=1)
    lo, hi = np.quantile(meds, (0.025, 0.975))
    return float(np.median(x)), float(lo), float(hi)


def verdict(lo: float, hi: float) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "no data"
    if hi <= LIMIT:
        return "within 10 %"
    if lo > LIMIT:
        return "NOT within 10 %"
    return "undecided (interval straddles 1.10: more rounds)"


def main() -> None:
    from labctl.runtime.keepawake import KeepAwakeMode

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--slice", type=float, default=10.0, help="slice length [s]")
    parser.add_argument("--port", type=int, default=9877, help="gRPC port of the serve variant")
    parser.add_argument("--warmup", type=float, default=1.5, help="s between starting the writer and the slice")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma list of off, serve, save (off always runs)")
    parser.add_argument("--baseline", help="a git revision (a temporary worktree) or checkout directory to measure beside this one")
    parser.add_argument("--resamples", type=int, default=10000, help="bootstrap resamples")
    parser.add_argument("--no-fifo", dest="fifo", action="store_false", help="do not try SCHED_FIFO")
    parser.add_argument("--keep-cpu-awake", choices=[m.value for m in KeepAwakeMode], default="auto")
    parser.add_argument("--orders", default="pin-first",
                        help="comma list of pin-first (labctl run now), writer-first (before): keep-awake pin vs writer start")
    parser.add_argument("--order", choices=ORDERS, default="pin-first", help=argparse.SUPPRESS)
    parser.add_argument("--one-slice", choices=VARIANTS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one_slice:
        print(json.dumps(one_slice(args)))
        return
    if args.baseline:
        with code_tree(args.baseline, "lateness-base") as base:
            compare(args, base)
    else:
        compare(args, None)


def compare(args: argparse.Namespace, base: Path | None) -> None:
    """The interleaved rounds of every variant, for this checkout and ``base`` (a source tree, or None); the table."""
    variants = ["off"] + [v for v in args.variants.split(",") if v in VARIANTS and v != "off"]
    orders = [o for o in args.orders.split(",") if o in ORDERS] or ["pin-first"]
    trees: list[tuple[str, Path | None]] = [("", None)] + ([("@base", base)] if base is not None else [])
    codes = [(tag + ("" if order == "pin-first" else f"/{order}"), code, order) for tag, code in trees for order in orders]
    runs = [(v + tag, v, code, order) for tag, code, order in codes for v in variants]
    rounds: dict[str, list[dict]] = {name: [] for name, _, _, _ in runs}
    load_before = _loadavg()
    for r in range(args.rounds):
        turn = runs[r % len(runs):] + runs[: r % len(runs)]
        for name, v, code, order in turn:
            rounds[name].append(run_one(args, v, code, order))
        print(f"  round {r + 1}/{args.rounds} ({', '.join(n for n, _, _, _ in turn)}), load {_loadavg()}",
              file=sys.stderr, flush=True)
    first = rounds["off"][0]
    print(f"{args.rounds} rounds × {args.slice:g} s slices per variant (fresh process each), h = 5 ms, "
          f"{os.cpu_count()} CPUs; SCHED_FIFO {'used' if first['fifo'] else 'not used'}, "
          f"tick pinned {'yes' if first['pinned'] else 'no'}; load average {load_before} → {_loadavg()}")
    for tag, _, _ in codes:
        print(f"code{tag or ''}: {rounds['off' + tag][0].get('code', '?')}")
    print(f"{'variant':<20}{'p99 µs':>9}{'max µs':>9}{'missed':>8}{'drops':>7}"
          f"{'p99 / off, paired: median [95 % CI]':>38}  verdict")
    for tag, _, _ in codes:
        off = np.array([x["p99_us"] for x in rounds["off" + tag]])
        for v in variants:
            rows = rounds[v + tag]
            p99 = np.array([x["p99_us"] for x in rows])
            mx = np.array([x["max_us"] for x in rows])
            line = (f"{v + tag:<20}{np.nanmedian(p99):>9.2f}{np.nanmedian(mx):>9.0f}"
                    f"{sum(x['missed'] for x in rows):>8}{sum(x['drops'] for x in rows):>7}")
            if v != "off":
                med, lo, hi = bootstrap_median(p99 / off, args.resamples)
                line += f"{f'{med:.3f} [{lo:.3f}, {hi:.3f}]':>38}  {verdict(lo, hi)}"
            print(line)
            for x in rows:
                for failure in x["failures"]:
                    print(f"  {v + tag}: {failure}")
    for what in ("p99_us", "max_us"):
        print(f"{what[:-3]} per round [µs]:")
        for name, rows in rounds.items():
            print(f"  {name:<20} " + " ".join(f"{x[what]:.2f}" if what == "p99_us" else f"{x[what]:.0f}"
                                               for x in rows))


if __name__ == "__main__":
    main()
