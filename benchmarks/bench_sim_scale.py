"""Simulation speed against formation size, before/after, and where the time of a tick goes.

    .venv/bin/python benchmarks/bench_sim_scale.py [--robots 3 10 30 100] [--rounds 3] [--duration 10]
        [--baseline REV] [--after REV] [--breakdown 100] [--phases] [--crossover [N ...]] [--skip-scale]

1. Real-time factor of ``labctl sim`` for generated chains of N robots (``labctl profile generate
   chain``): loop only (``simulate()`` in a warm process, no session log) and end to end (the
   ``labctl sim FILE`` command, session log on, as a user runs it), against CPU time (process
   plus children: what holds on a shared machine) and wall time; medians over ``--rounds``
   interleaved rounds. With ``--baseline REV`` the same profiles also run on a git
   worktree of REV (same venv), side by side in each round: the before/after table (``--after
   REV``: a worktree of REV instead of the working tree, which holds others' unfinished edits).
2. ``--breakdown N``: one N-robot chain run with per-stage timers (plant, tick, run log,
   recorder) and a cProfile of the tick split by module (controller, supervisor, plant, ...).
3. ``--crossover``: the plant alone, scalar against array, by size (where ARRAY_MIN_ROBOTS comes from).
4. ``--phases``: ``labctl sim paper-exp1-adrc`` end to end by phase (imports, profile, loop with
   and without the recorder, metrics, runlog.npz, session finalise), CPU time.

The machine is shared: read medians, compare only columns measured in the same run.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worktrees import ROOT, compared_trees, tree_env

LOOP_SCRIPT = """
import json, sys, time, gc
from labctl.profile import load_profile
from labctl.sim.experiment import simulate
profile = load_profile(sys.argv[1])
simulate(profile.model_copy(update={"duration_s": min(profile.duration_s, 1.0)}))  # warm-up
t0, c0 = time.perf_counter(), time.process_time()
simulate(profile)
print(json.dumps({"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0}))
"""


def loop_wall(tree: Path, profile_path: Path) -> tuple[float, float]:
    """(wall, CPU) time [s] of simulate() alone in a fresh process of ``tree``."""
    out = subprocess.run([sys.executable, "-c", LOOP_SCRIPT, str(profile_path)], capture_output=True, text=True,
                         cwd=tree, env=tree_env(tree), check=True, timeout=3600)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    return doc["wall"], doc["cpu"]


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def e2e_wall(tree: Path, profile_ref: str, sessions: Path) -> tuple[float, float]:
    """(wall, CPU) time [s] of the whole ``labctl sim`` command (session log on, its writer process
    included) of ``tree``."""
    t0, c0 = time.perf_counter(), _children_cpu()
    proc = subprocess.run([sys.executable, "-m", "labctl", "sim", profile_ref, "--out", str(sessions), "-q", "--json"],
                          capture_output=True, text=True, cwd=tree, env=tree_env(tree), check=False, timeout=3600)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: labctl sim {profile_ref} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return wall, _children_cpu() - c0


def bench_scale(robots: list[int], rounds: int, duration: float, baseline: str | None, after: str | None,
                work: Path) -> None:
    from labctl.formations import FormationRequest, generate_profile

    profiles = {}
    for n in robots:
        path = work / f"chain-{n}.yaml"
        path.write_text(yaml.safe_dump(generate_profile(FormationRequest("chain", n, duration_s=duration))))
        profiles[n] = path
    with compared_trees(baseline, after) as trees:
        loop: dict = {(t, n): [] for t in trees for n in robots}
        e2e: dict = {(t, n): [] for t in trees for n in robots}
        exp1: dict = {t: [] for t in trees}
        for r in range(rounds):
            for n in robots:  # trees side by side for each size: the load drifts less between them
                for tree_name, tree in trees.items():
                    loop[tree_name, n].append(loop_wall(tree, profiles[n]))
                    e2e[tree_name, n].append(e2e_wall(tree, str(profiles[n]), work / "sessions"))
            for tree_name, tree in trees.items():
                exp1[tree_name].append(e2e_wall(tree, "paper-exp1-adrc", work / "sessions"))
            print(f"round {r + 1}/{rounds} done", file=sys.stderr)
    print(f"== labctl sim of an N-robot chain ({duration:.0f} s simulated): real-time factor = simulated / CPU time "
          f"[simulated / wall time], median of {rounds} interleaved rounds ==")
    print("   (CPU time is the figure that holds on a loaded machine; wall time shows the load)")
    print(f"{'robots':>6s} | " + " | ".join(f"{t + ' loop':>24s} | {t + ' end to end':>24s}" for t in trees))

    def cell(series: list[tuple[float, float]], sim_s: float) -> str:
        wall = statistics.median(w for w, _ in series)
        cpu = statistics.median(c for _, c in series)
        return f"{sim_s / cpu:6.1f}x [{sim_s / wall:5.1f}x wall]"

    for n in robots:
        print(f"{n:6d} | " + " | ".join(f"{cell(series[t, n], duration):>24s}" for t in trees for series in (loop, e2e)))
    for t in trees:
        wall = statistics.median(w for w, _ in exp1[t])
        cpu = statistics.median(c for _, c in exp1[t])
        print(f"paper-exp1-adrc end to end, {t}: CPU {cpu:.3f} s ({30.0 / cpu:.0f}x), wall {wall:.3f} s ({30.0 / wall:.0f}x)")


CATEGORIES = (  # (label, path fragments) in the order they are tried
    ("plant", ("labctl/sim/plant",)),
    ("sim world/loop", ("labctl/sim/",)),
    ("controller", ("labctl/core/",)),
    ("supervisor", ("labctl/runtime/safety", "labctl/runtime/pose_", "labctl/runtime/proximity")),
    ("tick glue", ("labctl/runtime/",)),
    ("run log", ("labctl/runlog",)),
    ("session log", ("labctl/session/", "labctl/telemetry/", "/mcap/")),
)


def _category(filename: str) -> str:
    for label, parts in CATEGORIES:
        if any(p in filename for p in parts):
            return label
    return "builtins/numpy/other"


def breakdown(n: int, duration: float, record: bool, work: Path) -> None:
    """Per-stage timers over one run, then cProfile self time by module category."""
    from labctl.formations import FormationRequest, generate_profile
    from labctl.gcpause import collector_paused
    from labctl.profile import parse_profile
    from labctl.session.format import new_session_dir
    from labctl.session.recorder import SessionRecorder
    from labctl.sim.experiment import SimulatedLab
    from labctl.telemetry import TelemetrySample

    profile = parse_profile(generate_profile(FormationRequest("chain", n, duration_s=duration)))
    recorder = SessionRecorder(new_session_dir(work / "sessions", profile.name), profile, "sim") if record else None
    lab = SimulatedLab(profile, recorder)
    world, tick = lab.world, lab.tick
    stages = dict.fromkeys(("plant", "tick (controller + supervisor)", "run log", "recorder"), 0.0)
    clock = time.process_time  # CPU time: the shares hold on a loaded machine
    ticks = profile.n_ticks()
    import gc

    with collector_paused():
        for k in range(ticks):
            t0 = clock()
            frame = world.frame(k)
            t1 = clock()
            out = tick.run(k, frame, lab.link_up)
            t2 = clock()
            world.apply(out.applied)
            disturbances = world.disturbances()
            t3 = clock()
            lab.log.record(out, frame.poses, world.last_truth, disturbances)
            t4 = clock()
            if recorder is not None:
                lab._pending.append(TelemetrySample(k, out.time_s, out.time_s, 0.0, float("nan"), frame, lab.link_up, (), out))
                recorder.write_truth(k, out.time_s, world.last_truth, disturbances)
                if len(lab._pending) >= lab.batch:
                    lab.flush()
            t5 = clock()
            stages["plant"] += (t1 - t0) + (t3 - t2)
            stages["tick (controller + supervisor)"] += t2 - t1
            stages["run log"] += t4 - t3
            stages["recorder"] += t5 - t4
            if k % 200 == 0:
                gc.collect(0)
    lab.flush()
    if recorder is not None:
        t0 = clock()
        recorder.finalize(exit_code=0, reason="benchmark", metrics={})
        stages["recorder"] += clock() - t0
    total = sum(stages.values())
    print(f"== where a tick goes: {n}-robot chain, {ticks} ticks, recorder {'on (finalise included)' if record else 'off'} "
          f"(stage CPU timers; total {total / ticks * 1e6:.0f} us/tick, {duration / total:.1f}x real time) ==")
    for label, t in stages.items():
        print(f"  {label:32s} {t / ticks * 1e6:8.1f} us/tick  {100 * t / total:5.1f} %")
    lab2 = SimulatedLab(profile)
    prof = cProfile.Profile()
    prof.enable()
    for k in range(min(ticks, 400)):
        lab2.step(k)
    prof.disable()
    stats = pstats.Stats(prof)
    by_cat: dict[str, float] = {}
    for (filename, _, _), (_, _, tottime, _, _) in stats.stats.items():  # type: ignore[attr-defined]
        by_cat[_category(filename)] = by_cat.get(_category(filename), 0.0) + tottime
    all_t = sum(by_cat.values())
    print(f"  cProfile self time by module ({min(ticks, 400)} ticks, no recorder; the profiler inflates Python code):")
    for label, t in sorted(by_cat.items(), key=lambda kv: -kv[1]):
        print(f"    {label:30s} {100 * t / all_t:5.1f} %")


def crossover(sizes: list[int], rounds: int, ticks: int = 300) -> None:
    """Plant time per tick [us] (commands in, poses and disturbances out, as SimWorld uses it), scalar
    against array, interleaved; the paper's plant settings (slip, delay 1)."""
    import numpy as np

    from labctl.build import build_plant
    from labctl.cli.common import resolve_profile
    from labctl.formations import FormationRequest, generate_profile
    from labctl.profile import parse_profile

    paper = resolve_profile("paper-exp1-adrc").plant.model_dump()
    samples: dict = {(n, vec): [] for n in sizes for vec in (False, True)}
    for _ in range(rounds):
        for n in sizes:
            data = generate_profile(FormationRequest("chain", n))
            data["plant"] = paper
            profile = parse_profile(data)
            for vec in (False, True):
                plant = build_plant(profile, vec)
                commands = {name: (0.2, 0.1) for name in plant.names}
                rows = np.tile((0.2, 0.1), (n, 1))
                t0 = time.perf_counter()
                for _ in range(ticks):
                    plant.apply_array(rows) if vec else plant.apply(commands)  # type: ignore[union-attr]
                    plant.advance()
                    plant.observe()
                    plant.disturbances()
                samples[n, vec].append((time.perf_counter() - t0) / ticks)
    print(f"== plant per tick, scalar vs array (median of {rounds} interleaved rounds of {ticks} ticks) ==")
    for n in sizes:
        s, a = statistics.median(samples[n, False]), statistics.median(samples[n, True])
        print(f"  {n:5d} robots: scalar {s * 1e6:8.1f} us, array {a * 1e6:8.1f} us  ({s / a:4.2f}x)")


PHASES_SCRIPT = """
import json, time
t0 = time.process_time()
import labctl.cli
t1 = time.process_time()
from pathlib import Path
from labctl.cli.common import resolve_profile
from labctl.metrics import metrics_to_json, profile_metrics
from labctl.session.format import new_session_dir
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
t2 = time.process_time()
p = resolve_profile("paper-exp1-adrc")
t3 = time.process_time()
simulate(p)
t4 = time.process_time()
folder = new_session_dir(Path(__import__("sys").argv[1]), p.name)
rec = SessionRecorder(folder, p, "sim")
log = simulate(p, None, rec)
t5 = time.process_time()
metrics_to_json(profile_metrics(log, p))
t6 = time.process_time()
log.save_npz(folder / "runlog.npz")
t7 = time.process_time()
rec.finalize(exit_code=0, reason="simulation completed", metrics={})
t8 = time.process_time()
print(json.dumps({"import labctl.cli": t1 - t0, "import sim, metrics, recorder": t2 - t1, "load profile": t3 - t2,
                  "loop, no session log": t4 - t3, "loop with the session log": t5 - t4, "metrics": t6 - t5,
                  "runlog.npz": t7 - t6, "session finalise": t8 - t7}))
"""


def phases(rounds: int, work: Path) -> None:
    runs = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        start = time.perf_counter() - t0
        out = subprocess.run([sys.executable, "-c", PHASES_SCRIPT, str(work / "sessions")], capture_output=True,
                             text=True, check=True, env=tree_env(ROOT), timeout=600)
        runs.append({"python start": start, **json.loads(out.stdout.strip().splitlines()[-1])})
    print(f"== labctl sim paper-exp1-adrc by phase, CPU time of the process (the session writer process not "
          f"included; python start: wall), median of {rounds} runs ==")
    for key in runs[0]:
        print(f"  {key:32s} {statistics.median(r[key] for r in runs) * 1e3:7.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 10, 30, 100])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    parser.add_argument("--baseline", help="git revision to compare against (a worktree)")
    parser.add_argument("--after", help="git revision to measure instead of the working tree (a worktree)")
    parser.add_argument("--breakdown", type=int, metavar="N", help="stage timers and a profile of an N-robot chain")
    parser.add_argument("--phases", action="store_true", help="paper-exp1-adrc end to end by phase")
    parser.add_argument("--crossover", type=int, nargs="*", metavar="N", help="plant scalar vs array at these sizes")
    parser.add_argument("--skip-scale", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sim-scale-") as tmp:
        work = Path(tmp)
        if not args.skip_scale:
            bench_scale(args.robots, args.rounds, args.duration, args.baseline, args.after, work)
        if args.breakdown:
            breakdown(args.breakdown, args.duration, False, work)
            breakdown(args.breakdown, args.duration, True, work)
        if args.crossover is not None:
            crossover(args.crossover or [3, 6, 9, 12, 16, 24, 32, 100, 300], args.rounds)
        if args.phases:
            phases(args.rounds, work)


if __name__ == "__main__":
    main()
