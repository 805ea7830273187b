"""How long a fresh robot process takes to move on a new sender's commands (drivers/zenoh_bus/robot.py:
the baseline a new sender must form, KEYS.md), against a baseline tree.

    python benchmarks/bench_robot_first_command.py --rounds 5 [--base COMMIT]

Each round starts one robot process per tree on a loopback Zenoh router and puts commands every
5 ms from a new epoch, stamped (a) on this host's clock with ``cmd.clock`` (what a labctl link
on the robot's host sends) and (b) on a foreign clock without it (a sender on another host);
the figure is the time from the first put to the first status that shows the robot moving [s].
A baseline tree (``--base``, default: main) is a ``git worktree`` this script adds under /tmp
and removes. Wall times on a loaded machine are noisy: medians and p99 of interleaved rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def one_round(tree: Path, declare_clock: bool) -> float:
    """Seconds from the first put to the first status showing motion (inf: none in 3 s)."""
    from labctl.drivers.zenoh_bus import codec
    from labctl.drivers.zenoh_bus.session import open_session

    port = _port()
    router = open_session("router", [f"tcp/127.0.0.1:{port}"], [], False, False)
    moving: list[float] = []
    statuses: list[float] = []

    def on_status(sample) -> None:
        status = json.loads(bytes(sample.payload))
        statuses.append(time.monotonic())
        if not status["stopped"]:
            moving.append(time.monotonic())

    sub = router.declare_subscriber("labctl/lab/robot/R1/status", on_status)
    env = dict(os.environ, PYTHONPATH=str(tree))
    robot = subprocess.Popen([sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", "R1", "--mode", "client",
                              "--connect", f"tcp/127.0.0.1:{port}", "--no-scouting", "--pose", "0,0,0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tree)  # -m puts the cwd first
    try:
        deadline = time.monotonic() + 20
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.02)
        offset = 0.0 if declare_clock else -700.0
        clock = codec.CLOCK_DOMAIN if declare_clock else ""
        first = time.monotonic()
        seq = 0
        while not moving and time.monotonic() - first < 3.0:
            seq += 1
            t = time.monotonic()
            router.put("labctl/lab/robot/R1/cmd", codec.encode_command(seq, seq, t + offset, 0.2, 0.0, 4.4, 4.4, False, 4242, clock))
            time.sleep(0.005)
        return moving[0] - first if moving else float("inf")
    finally:
        robot.terminate()
        try:
            robot.wait(10)
        except subprocess.TimeoutExpired:
            robot.kill()
            robot.wait()
        sub.undeclare()
        router.close()


def _p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--base", default="main", help="baseline commit (a git worktree under /tmp)")
    args = parser.parse_args()
    base = Path(tempfile.mkdtemp(prefix="robot-first-base-"))
    subprocess.run(["git", "-C", str(HERE), "worktree", "add", "--detach", str(base), args.base], check=True,
                   capture_output=True)
    for link in ("drivers", "profiles"):
        (base / "labctl" / link).symlink_to(f"../{link}")
    trees = {"base": base, "this": HERE}
    results: dict[tuple[str, str], list[float]] = {}
    try:
        for _ in range(args.rounds):
            for case, declare in (("same host (cmd.clock)", True), ("other host's clock", False)):
                for name, tree in trees.items():
                    results.setdefault((case, name), []).append(one_round(tree, declare))
    finally:
        subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(base)], capture_output=True)
    print(f"first put -> robot moving [ms], {args.rounds} rounds (median / p99):")
    for case in ("same host (cmd.clock)", "other host's clock"):
        row = [f"{name} {statistics.median(results[(case, name)]) * 1e3:6.1f} / {_p99(results[(case, name)]) * 1e3:6.1f}"
               for name in trees]
        print(f"  {case:24s} " + "   ".join(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
