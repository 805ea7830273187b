"""Cost of one pose drain (``ZenohPoseSource.latest()``) under a flood: pose batches vs single samples.

    .venv/bin/python benchmarks/bench_pose_batch_flood.py [--rounds 3] [--drains 15] [--before REV]
    # issue 14 review R2 item 2 (session 6): before = the pose batches' commit
    .venv/bin/python benchmarks/bench_pose_batch_flood.py --rounds 3 --before fd7ff39
    # measured then (2 loaded cores, 45 drains per row), drain CPU median / p99 [ms]:
    #   before: batches 16.30 / 32.46, singles 0.43 / 0.73; after: batches 0.55 / 1.35, singles 0.42 / 0.97

A source that takes R1 and R2 on a loopback peer (scouting off). Per drain, one flood is put
and left to arrive (0.15 s), then one ``latest()`` is timed (CPU time of the process and wall
time): ``batches`` = 32 senders each put a 26.8 KB batch of 256 bodies the source does not take
(the batch ring holds 32), ``singles`` = 256 single samples of unknown bodies (the pose ring
holds 256). Each round runs every tree in its own process (``--before REV``: a git worktree of
REV too, benchmarks/worktrees.py), batches and singles alternated within it; at the end, per
tree and flood, median and p99 of the drains of all rounds in ms, and the drop counters of the
last round. On a loaded machine compare the CPU figures side by side, not absolute values.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worktrees import compared_trees, tree_env

SENDERS = 32
BODIES = 256
SETTLE_S = 0.15
"""Wait for one flood to arrive before the timed drain [s]."""


class _Monotonic:
    def now(self) -> float:
        return time.monotonic()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _measure(drains: int) -> dict:
    import orjson
    from labctl.drivers.zenoh_bus import codec
    from labctl.drivers.zenoh_bus.options import ZenohPoseSourceOptions
    from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource
    from labctl.drivers.zenoh_bus.session import open_session

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    options = ZenohPoseSourceOptions(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
    source = ZenohPoseSource(options, _Monotonic(), {}, {"R1", "R2"})
    await source.start()
    peer = open_session("peer", [], [endpoint], False, False)
    names = [f"Z{i:03d}xxxxxxxxxxxxxxxxxxxxxxxxx" for i in range(BODIES)]
    big = orjson.dumps({"bodies": {n: [i, 1.0e9 + 0.123456789, 1.23456789012345, 2.3456789012345, 0.123456789012]
                                   for i, n in enumerate(names)}})
    single = codec.encode_pose(1, 0.1, 0.2, 0.3)
    out: dict = {"batch_bytes": len(big), "batches": {"cpu": [], "wall": []}, "singles": {"cpu": [], "wall": []}}
    try:
        await asyncio.sleep(1.0)  # declarations reach the peer
        for _ in range(drains):
            for mode in ("batches", "singles"):
                if mode == "batches":
                    for s in range(SENDERS):
                        peer.put(codec.pose_batch_key(options.lab, f"s{s}"), big)
                else:
                    for s in range(BODIES):
                        peer.put(codec.pose_key(options.lab, f"U{s}"), single)
                await asyncio.sleep(SETTLE_S)
                cpu, wall = time.process_time(), time.perf_counter()
                source.latest()
                out[mode]["cpu"].append((time.process_time() - cpu) * 1e3)
                out[mode]["wall"].append((time.perf_counter() - wall) * 1e3)
        out["dropped"] = dict(source.dropped)
    finally:
        peer.close()
        await source.close()
    return out


def _quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--drains", type=int, default=15, help="timed drains per flood and round")
    parser.add_argument("--before", help="baseline revision (a git worktree of it is measured too)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(asyncio.run(_measure(args.drains))))
        return
    pooled: dict = {}
    last: dict = {}
    with compared_trees(args.before) as trees:
        for round_ in range(args.rounds):
            for label, tree in trees.items():
                done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", "--drains",
                                       str(args.drains)], cwd=tree, env=tree_env(tree), capture_output=True,
                                      text=True, timeout=300, check=False)
                if done.returncode != 0:
                    sys.exit(f"{label}: worker failed: {done.stderr.strip()[-800:]}")
                result = json.loads(done.stdout.strip().splitlines()[-1])
                last[label] = result
                for mode in ("batches", "singles"):
                    for kind in ("cpu", "wall"):
                        pooled.setdefault((label, mode, kind), []).extend(result[mode][kind])
            print(f"round {round_ + 1}/{args.rounds} done", file=sys.stderr)
    n = args.rounds * args.drains
    print(f"one latest() after a flood [ms], {n} drains per row ({args.rounds} rounds x {args.drains}); "
          f"batch = {next(iter(last.values()))['batch_bytes']} bytes")
    print(f"{'tree':<24}{'flood':<9}{'cpu median':>11}{'cpu p99':>9}{'wall median':>12}{'wall p99':>9}")
    for label in last:
        for mode in ("batches", "singles"):
            cpu, wall = pooled[(label, mode, "cpu")], pooled[(label, mode, "wall")]
            print(f"{label:<24}{mode:<9}{_quantile(cpu, 0.5):>11.2f}{_quantile(cpu, 0.99):>9.2f}"
                  f"{_quantile(wall, 0.5):>12.2f}{_quantile(wall, 0.99):>9.2f}")
    for label, result in last.items():
        print(f"{label}: dropped (last round) {result['dropped']}")


if __name__ == "__main__":
    main()
