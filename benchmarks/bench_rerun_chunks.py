"""Chunks a second of the live Rerun stream and chunks of the saved ``.rrd``, against
``rerun rrd stats``' lower bound.

    .venv/bin/python benchmarks/bench_rerun_chunks.py                     # this tree
    .venv/bin/python benchmarks/bench_rerun_chunks.py --before HEAD~3     # + a git worktree of HEAD~3

Per tree: a real Rerun gRPC server (``rerun --serve-grpc --save live.rrd``, the binary that
ships with rerun-sdk) records exactly what a viewer connected live would get, while
``labctl run PROFILE --duration S --rerun connect:URL`` runs in real time and also saves its
own ``.rrd`` (``--rerun`` accepts one target; the saved file comes from a second run with
``save:PATH``). ``rerun rrd stats`` of each file: chunks of the recording store (the
blueprint, sent once, is left out; static ones included), for the saved file its
"effective" count against the "theoretical lower bound" (its optimisation check), and for
the live capture the temporal chunks per second of run and per flush (the writer's ``flush_s``).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_viewer_lag import _free_port, _wait_listening
from worktrees import compared_trees, tree_env

RERUN_BIN = Path(__import__("rerun_cli").__file__).with_name("rerun")


def rrd_stats(path: Path) -> dict[str, float]:
    """From ``rerun rrd stats``: chunks of the recording store (all chunks but the blueprint's),
    temporal ones (on ``control_time``), and the lower bound (None when not printed)."""
    out = subprocess.run([str(RERUN_BIN), "rrd", "stats", str(path)], capture_output=True, text=True,
                         timeout=120).stdout

    def number(pattern: str) -> int:
        m = re.search(pattern, out)
        return int(m.group(1).replace(" ", "")) if m else 0

    total, blueprint = number(r"num_chunks = ([\d ]+)"), number(r"\n\s*blueprint: ([\d ]+)")
    bound = re.search(r"theoretical lower bound: +([\d ]+) chunks", out)
    return {"chunks": total - blueprint, "temporal": number(r"\n\s*control_time: ([\d ]+)"),
            "effective": number(r"effective: +([\d ]+) chunks"),
            "lower_bound": int(bound.group(1).replace(" ", "")) if bound else None}


def measure(tree: Path, label: str, args: argparse.Namespace, work: Path) -> dict:
    env = tree_env(tree, RERUN_ANALYTICS="0", CI="1")
    port = _free_port()
    live, saved = work / f"live-{label}.rrd", work / f"saved-{label}.rrd"
    server = subprocess.Popen([str(RERUN_BIN), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                               "--save", str(live)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_listening(port, server, 30.0)
        for target in (f"connect:rerun+http://127.0.0.1:{port}/proxy", f"save:{saved}"):
            subprocess.run([sys.executable, "-m", "labctl", "run", args.profile, "--duration", f"{args.seconds:g}",
                            "--out", str(work / f"sessions-{label}"), "--no-keyboard", "--rerun", target],
                           cwd=tree, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, check=True, timeout=args.seconds + 90)
        time.sleep(1.0)  # the server has the stream; SIGTERM makes it write the rest
    finally:
        server.terminate()
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    return {"label": label, "live": rrd_stats(live), "saved": rrd_stats(saved)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--profile", default="paper-exp1-adrc")
    parser.add_argument("--seconds", type=float, default=10.0, help="run length [s]")
    parser.add_argument("--before", help="git revision to measure too (a temporary git worktree)")
    parser.add_argument("--flush", type=float, nargs=2, default=(1.0, 0.25), metavar=("BEFORE", "AFTER"),
                        help="the writer's flush_s [s] in each tree (to print chunks per flush)")
    args = parser.parse_args()
    results = []
    flush = {"before": args.flush[0], "after": args.flush[1]}
    with tempfile.TemporaryDirectory(prefix="bench-rerun-chunks-") as tmp, \
            compared_trees(args.before, names=("before", "", "after")) as trees:
        for label, tree in trees.items():
            r = measure(tree, label, args, Path(tmp))
            r["flush_s"] = flush[label]
            results.append(r)
    print(f"{args.profile}, {args.seconds:g} s real-time runs; chunks of the recording store (blueprint left out)")
    print(f"{'tree':<8}{'live chunks':>12}{'per s':>8}{'flush_s':>9}{'per flush':>10}"
          f"{'saved chunks':>14}{'effective':>11}{'lower bound':>13}{'ratio':>7}")
    for r in results:
        live, saved = r["live"], r["saved"]
        per_s = live["temporal"] / args.seconds
        print(f"{r['label']:<8}{live['chunks']:>12}{per_s:>8.1f}{r['flush_s']:>9g}{per_s * r['flush_s']:>10.1f}"
              f"{saved['chunks']:>14}{saved['effective']:>11}{saved['lower_bound'] or '—':>13}"
              f"{saved['effective'] / saved['lower_bound'] if saved['lower_bound'] else float('nan'):>7.1f}")


if __name__ == "__main__":
    main()
