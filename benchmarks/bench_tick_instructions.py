"""Instructions per tick (valgrind callgrind's Ir) of the scalar tick, this tree against baselines.

    .venv/bin/python benchmarks/bench_tick_instructions.py --baseline a850bfd
    .venv/bin/python benchmarks/bench_tick_instructions.py --baseline a850bfd /tmp/old-tree --sizes 3 10 --ticks 2000

Time on this shared 2-core machine moves by 10-30 % with the other processes' load; the number of
instructions a tick executes does not (runs repeat within ~0.3 %). So this is the before/after
figure for changes of a few per cent: each (tree, cell) runs once under callgrind with
instrumentation off, warms up ``--warmup`` ticks, then counts ``--ticks`` ticks between two client
requests (a tiny C helper compiled here with ``cc`` against valgrind's ``callgrind.h``). Cells: the
whole ``ControlTick.run`` of bench_tick_scale's lattice frames for a chain and a tree of each
``--sizes`` N (the frame's ``_replace`` per tick included, the same in every tree), and of the
``labctl sim`` loop of paper-exp1-adrc: its tick alone and its whole step (frame, tick, plant, run
log). Instructions are not time (a cache miss costs more than an add), so the timing table of
``bench_tick_scale.py --baseline`` stays the figure of record; this one says which way and how far
a change moved the work. Needs valgrind and cc (exit 2 with what is missing).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

HELPER = r"""
#include <valgrind/callgrind.h>
void zone_start(void) { CALLGRIND_ZERO_STATS; CALLGRIND_START_INSTRUMENTATION; }
void zone_stop(void) { CALLGRIND_STOP_INSTRUMENTATION; CALLGRIND_DUMP_STATS; }
void collect_toggle(void) { CALLGRIND_TOGGLE_COLLECT; }
"""
"""Client requests: count from zone_start to zone_stop; collect_toggle switches counting on/off inside."""


def measure_main(tree: Path, cell: str, ticks: int, warmup: int, helper: Path) -> None:
    """Inside valgrind: set up ``cell`` from ``tree``'s labctl, warm up, count ``ticks`` ticks."""
    import ctypes

    sys.argv = [sys.argv[0], "--worker", str(tree)]  # bench_tick_scale imports labctl from --worker's tree
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_tick_scale as bts

    zone = ctypes.CDLL(str(helper))
    kind, _, rest = cell.partition(" ")
    if kind == "sim":
        from labctl.profile import load_profile
        from labctl.sim.experiment import SimulatedLab

        lab = SimulatedLab(load_profile(tree / "profiles" / "paper-exp1-adrc.yaml"))
        if rest == "tick":  # count inside ControlTick.run only
            inner = lab.tick.run

            def counted(*args, **kwargs):
                zone.collect_toggle()
                try:
                    return inner(*args, **kwargs)
                finally:
                    zone.collect_toggle()

            lab.tick.run = counted
        for k in range(warmup):
            lab.step(k)
        zone.zone_start()
        for k in range(warmup, warmup + ticks):
            lab.step(k)
        zone.zone_stop()
        return
    c = bts.TreeCell(int(rest), kind, 200)
    tick, frames, link, h = c.tick, c.frames, c.link_up, c.tick.h

    def run(k0: int, n: int) -> None:
        for k in range(k0, k0 + n):
            tick.run(k, frames[k % len(frames)]._replace(frame_number=k, receive_time=k * h, capture_time=k * h), link)

    run(0, warmup)
    zone.zone_start()
    run(warmup, ticks)
    zone.zone_stop()


def count(tree: Path, cell: str, args: argparse.Namespace, helper: Path, work: Path) -> float:
    """Ir per tick of ``cell`` in ``tree`` (one callgrind run)."""
    from worktrees import tree_env

    out = work / "callgrind.out"
    collect = "no" if cell == "sim tick" else "yes"  # 'sim tick': collected only between the toggles around ControlTick.run
    cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--collect-atstart={collect}", f"--callgrind-out-file={out}",
           sys.executable,
           str(Path(__file__).resolve()), "--measure", str(tree), cell, str(args.ticks), str(args.warmup), str(helper)]
    done = subprocess.run(cmd, cwd=tree, env=tree_env(tree), capture_output=True, text=True, timeout=1800, check=False)
    totals = []
    for dump in work.glob("callgrind.out*"):
        for line in dump.read_text(errors="replace").splitlines():
            if line.startswith(("summary:", "totals:")):
                totals.append(int(line.split()[1]))
        dump.unlink()
    if done.returncode != 0 or not totals:
        sys.exit(f"{tree}: {cell}: callgrind run failed (exit {done.returncode}): {done.stderr.strip()[-400:]}")
    return max(totals) / args.ticks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", nargs="*", default=[], metavar="TREE_OR_REV",
                    help="source trees or git revisions (a temporary worktree each) to compare with this tree")
    ap.add_argument("--sizes", type=int, nargs="+", default=[3])
    ap.add_argument("--kinds", nargs="+", default=["chain", "tree"])
    ap.add_argument("--ticks", type=int, default=1000, help="ticks counted per cell")
    ap.add_argument("--warmup", type=int, default=3000, help="ticks run before counting")
    ap.add_argument("--no-sim", action="store_true", help="skip the labctl sim loop cells")
    ap.add_argument("--measure", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        tree, cell, ticks, warmup, helper = args.measure
        measure_main(Path(tree), cell, int(ticks), int(warmup), Path(helper))
        return
    missing = [tool for tool in ("valgrind", "cc") if shutil.which(tool) is None]
    if not Path("/usr/include/valgrind/callgrind.h").exists():
        missing.append("valgrind's callgrind.h (the valgrind dev headers)")
    if missing:
        print(f"bench_tick_instructions: needs {', '.join(missing)}", file=sys.stderr)
        sys.exit(2)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from worktrees import WorktreeError, code_tree

    cells = [f"{kind} {n}" for n in args.sizes for kind in args.kinds] + ([] if args.no_sim else ["sim tick", "sim step"])
    with tempfile.TemporaryDirectory(prefix="tick-ir-") as tmp, contextlib.ExitStack() as stack:
        work = Path(tmp)
        helper = work / "zone.so"
        src = work / "zone.c"
        src.write_text(HELPER)
        subprocess.run(["cc", "-O2", "-shared", "-fPIC", "-o", str(helper), str(src)], check=True)
        trees = [ROOT]
        for i, spec in enumerate(args.baseline):
            try:
                trees.append(stack.enter_context(code_tree(spec, f"tick-ir{i}")))
            except WorktreeError as exc:
                sys.exit(f"--baseline {spec}: {exc}")
        labels = ["this tree"] + list(args.baseline)
        print(f"instructions per tick (callgrind Ir), {args.ticks} ticks counted after {args.warmup}; scalar path")
        for i, (label, tree) in enumerate(zip(labels, trees)):
            commit = subprocess.run(["git", "-C", str(tree), "log", "-1", "--format=%h %s"], capture_output=True, text=True,
                                    check=False).stdout.strip()
            print(f"  [{i}] {label}: {commit[:90]}")
        head = f"{'':22}" + "".join(f"{f'[{i}] Ir/tick':>14}" for i in range(len(trees))) + "".join(
            f"{f'[0]/[{i}]':>9}" for i in range(1, len(trees)))
        print(head)
        print("-" * len(head))
        for cell in cells:
            figures = [count(tree, cell, args, helper, work) for tree in trees]
            label = {"sim tick": "sim exp1 tick", "sim step": "sim exp1 step"}.get(cell, f"{cell} whole tick")
            print(f"{label:22}" + "".join(f"{f:14,.0f}" for f in figures) + "".join(f"{figures[0] / f:9.3f}" for f in figures[1:]),
                  flush=True)


if __name__ == "__main__":
    main()
