"""Where a kept fleet benchmark's formation is stopped: per agent process depth (0 = the root
leader's process), pooled over the rounds of ``bench_agents.py --fleet --keep DIR``.

    .venv/bin/python benchmarks/bench_agents.py --fleet --layouts 30:6:2 --seconds 30 --rounds 2 \\
        --before HEAD~1 --keep /tmp/fleet     # /tmp/fleet must exist
    .venv/bin/python benchmarks/bench_fleet_stops.py /tmp/fleet/bench-fleet-*

Per tree (``a``: this tree, ``b``: ``--before``) and depth, for each process's first robot (the
one whose leader runs in the process above): the % of ticks it was commanded (0, 0) (stopped or
in its resume hold) and the % its agent stopped it with the bus reason ``leader_stopped`` (median
over rounds, min–max), the delay of each of its resumes after the previous resume of its
leader in the process above (median, p99: one ``resume_hold_s`` per boundary when a held leader
looks stopped), and its own pose stream's capture gaps beyond the profile's ``stale_pose_s``
(each one a ``stale_pose`` stop of the robot itself). Read from the sessions
(:func:`labctl.session.reader.read_session`): stop/resume events, each tick's ``extra_stops``,
applied commands and pose stamps.
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labctl.session.files import LOG_FILE
from labctl.session.reader import read_session


def resumes(session, robot: str) -> list[float]:
    """Times [s, monotonic] ``robot`` resumed (the supervisor's resume events)."""
    return [e["time_s"] for e in session.events if e["robot"] == robot and e["kind"] == "resume"]


def process_sessions(round_dir: Path) -> list:
    """The agent sessions of one round, in depth order (agent-0 runs the root leader)."""
    found = []
    for d in round_dir.glob("agent-*"):
        logs = list(d.glob(f"*/{LOG_FILE}"))
        if logs:
            found.append((int(d.name.rsplit("-", 1)[1]), read_session(logs[0].parent)))
    return [s for _, s in sorted(found, key=lambda item: item[0])]


def depth_figures(sessions: list) -> list[dict]:
    """Per depth: stopped %, bus leader_stopped %, resume delays [s] after the leader's, pose gaps."""
    rows = []
    for depth, s in enumerate(sessions):
        robot = s.meta["controlled"][0]
        n = max(len(s.ticks), 1)
        zero = sum(1 for t in s.ticks if tuple(t["applied"][robot]) == (0.0, 0.0))
        bus = sum(1 for t in s.ticks if (t.get("extra_stops") or {}).get(robot) == "leader_stopped")
        delays = []
        if depth:
            upstream = sessions[depth - 1]
            up = resumes(upstream, upstream.meta["controlled"][-1])
            for t in resumes(s, robot):
                i = bisect.bisect_right(up, t)
                if i:
                    delays.append(t - up[i - 1])
        captures = [f["stamps"][robot][1] for _, f in sorted(s.frames.items()) if robot in (f.get("stamps") or {})]
        limit = s.profile.safety.stale_pose_s
        gaps = sum(1 for a, b in itertools.pairwise(captures) if b - a > limit)
        rows.append({"robot": robot, "stopped": 100 * zero / n, "bus": 100 * bus / n, "delays": delays,
                     "gaps": gaps, "seconds": n * s.profile.tick_s, "limit": limit})
    return rows


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))] if xs else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="bench-fleet-* folders kept by bench_agents.py --keep")
    args = parser.parse_args()
    pooled: dict[tuple[str, int], list[dict]] = {}
    for folder in args.folders:
        for round_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
            tree = round_dir.name.split("-")[3] if round_dir.name.count("-") >= 4 else "?"
            for depth, row in enumerate(depth_figures(process_sessions(round_dir))):
                pooled.setdefault((tree, depth), []).append(row)
    print("| tree | depth | robot | rounds | stopped % median (min–max) | bus leader_stopped % median | "
          "resume after the leader's [ms] median / p99 (n) | own pose gaps > stale_pose_s per 10 s |")
    print("|---|---|---|---|---|---|---|---|")
    for (tree, depth), rows in sorted(pooled.items()):
        stopped = [r["stopped"] for r in rows]
        delays = [d for r in rows for d in r["delays"]]
        gaps = sum(r["gaps"] for r in rows) / max(sum(r["seconds"] for r in rows), 1e-9) * 10
        delay = "-" if not depth else f"{1000 * statistics.median(delays):.0f} / {1000 * _pct(delays, 0.99):.0f} ({len(delays)})" \
            if delays else "never resumed"
        print(f"| {tree} | {depth} | {rows[0]['robot']} | {len(rows)} | {statistics.median(stopped):.0f} "
              f"({min(stopped):.0f}–{max(stopped):.0f}) | {statistics.median(r['bus'] for r in rows):.0f} | {delay} | {gaps:.0f} |")


if __name__ == "__main__":
    main()
