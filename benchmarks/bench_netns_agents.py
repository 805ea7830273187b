"""Agents on separate hosts: 30 agents across 3 network namespaces (issue 14, point 4).

    sudo .venv/bin/python benchmarks/bench_netns_agents.py [--layouts 30:30,30:3] [--seconds 30] [--rounds 2]

Hosts are Linux network namespaces (labctl.tools.netns): the supervisor (``labctl run``, the
Zenoh router) in ``sup`` at 10.213.0.1, the robot processes in ``robots``, and the agents
(``labctl agent``) spread over three host namespaces ``h1``–``h3``, each host's agents
connecting to the router over its own veth. Layout ``N:P``: a chain of N robots (the fleet
profile of benchmarks/bench_agents.py) in P agent processes, dealt round-robin over the three
hosts. With ``--loopback`` the same layouts also run on one host (bench_agents' loopback fleet),
interleaved round by round, for the side-by-side figure.

Per run: the supervisor's CPU (% of one core, middle half of the run) and missed ticks, missed
ticks per agent process (median, max of the engine's count), telemetry latency median and p99
(a probe in the supervisor's namespace subscribed to three robots' agent telemetry: receive time
minus the message's HLC stamp; one machine, one clock), and whether every process started and
closed cleanly. Needs root (namespaces). The machine is shared: figures are noisy, compare
within one run.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_agents import (
    ENV,
    PROBED,
    LatencyProbe,
    _clean,
    _cpu_s,
    _missed,
    _session_meta,
    fleet_profile,
    run_fleet,
)
from labctl.tools.netns import NetnsLab, unavailable_reason
from tests.conftest import stop_processes

PORT = 7460
HOSTS = ("h1", "h2", "h3")


def _probe_main(endpoint: str, robots: str, seconds: float, out: str) -> None:
    """Child in the supervisor's namespace: collect telemetry latencies for ``seconds`` or until
    SIGTERM, then write them to ``out``."""
    import zenoh

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    deadline = time.monotonic() + 60.0
    while True:  # the router is slow to accept while 60 processes connect at once
        try:
            probe = LatencyProbe(endpoint, robots.split(","))
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    try:
        time.sleep(seconds)
    finally:
        Path(out).write_text(json.dumps(list(probe.latencies)))
        probe.close()


def _namespace_profile(n: int, work: Path, hub: str) -> tuple[Path, dict]:
    """bench_agents' fleet profile on the hub's address (``insecure``: the namespaces' own net)."""
    path, data = fleet_profile(n, PORT, work)
    endpoint = [f"tcp/{hub}:{PORT}"]
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = endpoint
        data["agents"]["drivers"][key]["connect"] = endpoint
    data["agents"]["supervisor_bus"]["listen"] = endpoint
    data["agents"]["bus"]["connect"] = endpoint
    data["insecure"] = True
    path.write_text(yaml.safe_dump(data))
    return path, data


def run_netns(n: int, p: int, seconds: float, work: Path) -> dict:
    """One run across namespaces (see the module docstring)."""
    work.mkdir(parents=True)
    lab = NetnsLab(["sup", "robots", *HOSTS]).create()
    hub = lab.address("sup")
    path, data = _namespace_profile(n, work, hub)
    py = [sys.executable, "-m"]
    names = [r["name"] for r in data["robots"]]
    groups = [names[i * n // p:(i + 1) * n // p] for i in range(p)]
    cpu: dict[int, list[tuple[float, float]]] = {}
    agents: list[subprocess.Popen] = []
    late: list[subprocess.Popen] = []
    try:
        sup = lab.popen("sup", py + ["labctl", "run", str(path), "--out", str(work / "sup"), "--no-keyboard",
                                     "--duration", str(seconds)],
                        stdout=subprocess.DEVNULL, stderr=(work / "stderr-supervisor.txt").open("w"), env=ENV)
        lab.wait_listening("robots", hub, PORT, 60.0)
        for r in data["robots"]:
            lab.popen("robots", py + ["labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
                                      "--connect", f"tcp/{hub}:{PORT}", "--no-scouting",
                                      "--pose", ",".join(str(v) for v in r["initial_pose"])],
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        time.sleep(2.0)  # the robots' sessions up before the agents connect
        for i, group in enumerate(groups):
            robots = [a for r in group for a in ("--robot", r)]
            agents.append(lab.popen(HOSTS[i % len(HOSTS)], py + [
                "labctl", "agent", str(path), *robots, "--out", str(work / f"agent-{i}"), "--duration", str(seconds + 60)],
                stdout=subprocess.DEVNULL, stderr=(work / f"stderr-agent-{i}.txt").open("w"), env=ENV))
        probed = ",".join([names[0], names[n // 2], names[-1]][:PROBED])
        probe = lab.popen("sup", [sys.executable, __file__, "--probe", f"tcp/{hub}:{PORT}", probed,
                                  str(seconds + 60), str(work / "latencies.json")], env=ENV)
        deadline = time.monotonic() + seconds + 120
        while sup.poll() is None and time.monotonic() < deadline:
            now = time.monotonic()
            for proc in [sup, *agents]:
                c = _cpu_s(proc.pid)
                if c is not None:
                    cpu.setdefault(proc.pid, []).append((now, c))
            time.sleep(0.5)
        sup.wait(timeout=30)
        for a in agents:
            try:
                a.wait(timeout=30)
            except subprocess.TimeoutExpired:
                late.append(a)
        probe.terminate()
        probe.wait(timeout=30)
    finally:
        stop_processes(lab.procs)
        lab.close()
    return _figures(n, p, seconds, work, data, sup, agents, late, cpu)


def _figures(n, p, seconds, work, data, sup, agents, late, cpu) -> dict:
    sup_err = (work / "stderr-supervisor.txt").read_text()
    errs = [(work / f"stderr-agent-{i}.txt").read_text() + (" (Error: did not exit within 30 s of the supervisor)"
                                                          if a in late else "") for i, a in enumerate(agents)]
    sup_meta = _session_meta(work / "sup")
    known = [m for i in range(p) if (m := _missed(_session_meta(work / f"agent-{i}"))) is not None]
    lat_file = work / "latencies.json"
    lat = np.asarray(json.loads(lat_file.read_text()) if lat_file.exists() else [])
    lat = lat[len(lat) // 10:]
    samples = cpu.get(sup.pid, [])
    span = samples[-1][0] - samples[0][0] if samples else 0.0
    middle = [s for s in samples if samples[0][0] + span / 4 <= s[0] <= samples[0][0] + 3 * span / 4]
    sup_cpu = 100 * (middle[-1][1] - middle[0][1]) / (middle[-1][0] - middle[0][0]) if len(middle) > 1 else float("nan")
    stats = sup_meta.get("ticks_stats") or {}
    return {
        "robots": n, "agents": p, "where": "3 namespaces",
        "missed_median": float(np.median(known)) if known else None, "missed_max": max(known) if known else None,
        "agents_without_ticks": p - len(known), "ticks_per_agent": round(seconds / data["tick_s"]),
        "sup_missed": stats.get("missed"), "sup_cpu_pct": sup_cpu,
        "latency_median_ms": 1e3 * float(np.median(lat)) if lat.size else float("nan"),
        "latency_p99_ms": 1e3 * float(np.quantile(lat, 0.99)) if lat.size else float("nan"),
        "sup_exit": sup.returncode, "sup_clean": _clean(sup_err), "sup_reason": sup_meta.get("reason"),
        "agent_exits": sorted({a.returncode for a in agents}), "agents_clean": sum(_clean(e) for e in errs),
        "problems": ([sup_err.strip().splitlines()[-1]] if not _clean(sup_err) and sup_err.strip() else [])
                    + sorted({e.strip().splitlines()[-1] for e in errs if not _clean(e) and e.strip()})[:3],
    }


def _row(r: dict) -> str:
    missed = "—" if r.get("missed_median") is None else f"{r['missed_median']:.0f} / {r['missed_max']}"
    ok = "yes" if r["sup_exit"] == 0 and r["agent_exits"] == [0] and r["sup_clean"] and r["agents_clean"] == r["agents"] else "NO"
    return (f"| {r['robots']}:{r['agents']} | {r['where']} | {missed} of {r['ticks_per_agent']} | {r['sup_missed']} | "
            f"{r['sup_cpu_pct']:.0f} % | {r['latency_median_ms']:.2f} / {r['latency_p99_ms']:.2f} ms | {ok} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layouts", default="30:30,30:3", help="N:P = N robots in P agent processes")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--loopback", action="store_true", help="also run each layout on one host (bench_agents)")
    parser.add_argument("--keep", help="keep the runs' sessions and stderr in a new folder under this one")
    parser.add_argument("--probe", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.probe:
        endpoint, robots, seconds, out = args.probe
        _probe_main(endpoint, robots, float(seconds), out)
        return
    why = unavailable_reason()
    if why is not None:
        sys.exit(f"bench_netns_agents: {why}")
    layouts = [tuple(int(v) for v in item.split(":")) for item in args.layouts.split(",")]
    work = Path(tempfile.mkdtemp(prefix="bench-netns-", dir=args.keep))
    rows = []
    for rnd in range(args.rounds):
        for n, p in layouts:
            r = run_netns(n, p, args.seconds, work / f"r{rnd}-netns-{n}-{p}")
            print(_row(r), r["problems"] or "", flush=True)
            rows.append(r)
            if args.loopback:
                lo = run_fleet(n, p, args.seconds, work / f"r{rnd}-loop-{n}-{p}", None, [])
                lo["where"] = "loopback"
                print(_row(lo), lo["problems"] or "", flush=True)
                rows.append(lo)
    print("\n| layout N:P | where | missed ticks per agent (median / max) | supervisor missed | supervisor CPU | "
          "telemetry latency median / p99 | clean start and close |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(_row(r))
    (work / "results.json").write_text(json.dumps(rows, indent=1, default=str))
    print(f"\nresults: {work / 'results.json'}")
    if not args.keep:
        subprocess.run(["rm", "-rf", str(work)], check=False)


if __name__ == "__main__":
    main()
