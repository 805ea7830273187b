"""Agents on Zenoh: message latency between agents, CPU per agent, supervisor cost vs agent count.

    .venv/bin/python benchmarks/bench_agents.py [--seconds 10] [--counts 3,10,30]
    .venv/bin/python benchmarks/bench_agents.py --fleet [--layouts 3:3,10:10,30:30,30:3] [--before REV]

1. Latency: an agent's telemetry (the real payload, labctl.agents.bus.encode_telemetry) from a
   publisher process through the supervisor's router to a follower agent's subscriber, at 200 Hz
   (one-way, CLOCK_MONOTONIC is shared on one machine): median and p99.
2. Supervisor cost: N simulated agents (one child process publishing N agents' telemetry at
   200 Hz each) into a real AgentSupervisor (router) whose 5 ms loop merges every agent's newest
   report into the tick output, as `labctl run` in supervisor mode does: supervisor CPU (% of one
   core), merge time per tick (median, p99), reports received vs sent.
3. Fleet (``--fleet``): real processes on one host, as in the lab — the supervisor
   (``labctl run``, Zenoh router), one robot process per robot and the agents
   (``labctl agent``), for ``--seconds``: layouts ``N:P[:K]`` = N robots (a chain behind one
   circling leader) in P agent processes, their hardware stand-ins in K robot-emulator
   processes (default N: one each; the emulator takes several ``--robot``). Per layout: the
   1-minute load average at its start, missed ticks per agent process (median, max; the
   engine's count, else the session's tick gaps), the supervisor's missed ticks, CPU (% of one
   core, middle half of the supervisor's ticking) of the supervisor, the agents and the emulators,
   telemetry latency p99 (a probe subscribed to
   three robots' telemetry, on their own keys or in their agent's batch: receive time minus the
   message's HLC stamp), and whether every
   process started and closed cleanly (exit 0, no traceback). ``--before REV`` runs every
   layout and variant from a git worktree of REV too (``--after REV``: a worktree instead of
   this working tree), interleaved run by run (benchmarks/worktrees.py). At the end, per tree,
   layout and variant, every agent process of every round pooled: missed ticks median / p99 /
   max, and the median over rounds of each CPU figure and of the telemetry p99. A variant is
   agent options, then supervisor options after ``sup:``, emulator options after ``emu:``,
   every process's environment after ``env:`` and profile keys after ``profile:``
   (``profile: agents.drivers.default_link.express=true``).

    .venv/bin/python benchmarks/bench_agents.py --fleet --layouts 3:3,10:10,30:30,30:6,30:3 \\
        --seconds 30 --rounds 2 --before HEAD~1
    # issue 14.5 before/after (session 6): 30 robots in 6 and 10 agent processes, stand-ins in 2 emulators
    mkdir -p /tmp/d-final && .venv/bin/python benchmarks/bench_agents.py --fleet --layouts 30:6:2,30:10:2 \\
        --seconds 30 --rounds 2 --variants "sup: --timer sleep" --before a850bfd --keep /tmp/d-final

Loopback only, scouting off.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from worktrees import ROOT, compared_trees, tree_env

from tests.conftest import stop_processes

PUBLISHER = r'''
import json, sys, time, orjson, zenoh
endpoint, n, seconds, lab = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
c = zenoh.Config()
for p, v in (("mode", "client"), ("connect/endpoints", [endpoint]), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
    c.insert_json5(p, json.dumps(v))
s = zenoh.open(c)
pubs = [s.declare_publisher(f"labctl/{lab}/agent/N{i}/telemetry") for i in range(n)]
tokens = [s.liveliness().declare_token(f"labctl/{lab}/agent/N{i}/alive") for i in range(n)]
time.sleep(1.0)
t0 = time.monotonic(); k = 0
t_cpu = time.process_time()
while time.monotonic() - t0 < seconds:
    for i, pub in enumerate(pubs):
        hlc = s.new_timestamp().get_time_as_ntp64().as_nanos()
        pub.put(orjson.dumps({"robot": f"N{i}", "tick": k, "t": k * 0.005, "hlc": hlc, "sent": time.monotonic(),
            "applied": [0.1, 0.2], "u": [0.1, 0.2], "e": [0.001, 0.002], "z_hat": [0.01, 0.02], "meas": [0.25, 1.5],
            "ref": [0.25, 1.57], "status": "ok", "sat": False, "pose": [0.0, 0.0, 0.0], "stopped": []}))
    k += 1
    time.sleep(max(0.0, t0 + k * 0.005 - time.monotonic()))
print(json.dumps({"sent_per_agent": k, "cpu": (time.process_time() - t_cpu) / (time.monotonic() - t0)}))
s.close()
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _profile(n: int, endpoint: str):

    from labctl.profile import parse_profile

    robots = [{"name": "N0", "trajectory": {"kind": "circle"}}]
    robots += [{"name": f"N{i}", "follows": f"N{(i - 1) // 2}", "formation": [{"d": 0.25, "alpha": 1.2}]} for i in range(1, n)]
    data = {
        "name": f"bench-{n}", "robots": robots,
        "agents": {"robots": [r["name"] for r in robots], "lab": "bench",
                   "supervisor_bus": {"mode": "router", "listen": [endpoint], "multicast_scouting": False, "gossip_scouting": False}},
    }
    return parse_profile(data)


def bench_supervisor(n: int, seconds: float) -> dict:
    from labctl.agents.supervisor import AgentSupervisor
    from labctl.runtime.control_tick import TickOutput
    from labctl.runtime.registry import DriverContext

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    profile = _profile(n, endpoint)
    sup = AgentSupervisor(profile, DriverContext(profile, None))
    asyncio.run(sup.open())
    received: list[float] = []
    original = sup._on_telemetry

    def counting(sample):
        try:
            received.append(time.monotonic() - orjson.loads(bytes(sample.payload))["sent"])
        except (KeyError, ValueError):
            pass
        original(sample)

    sup._declared[-1].undeclare()
    sup._declared[-1] = sup._session.declare_subscriber("labctl/bench/agent/*/telemetry", counting)
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, str(n), str(seconds), "bench"],
                           stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    merge_times = []
    cpu0, wall0 = time.process_time(), time.monotonic()
    k = 0
    while time.monotonic() - wall0 < seconds:
        t = time.perf_counter()
        sup.merge(TickOutput(k, k * 0.005, {}, {}, {}, []))
        merge_times.append(time.perf_counter() - t)
        k += 1
        time.sleep(max(0.0, wall0 + k * 0.005 - time.monotonic()))
    cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
    out, _ = pub.communicate(timeout=seconds + 30)
    stats = json.loads(out.strip().splitlines()[-1])
    asyncio.run(sup.close())
    lat = np.asarray(received[len(received) // 10 :])
    mt = np.asarray(merge_times)
    return {
        "agents": n, "supervisor_cpu_pct": 100 * cpu, "publisher_cpu_pct_per_agent": 100 * stats["cpu"] / n,
        "merge_median_us": 1e6 * float(np.median(mt)), "merge_p99_us": 1e6 * float(np.quantile(mt, 0.99)),
        "latency_median_ms": 1e3 * float(np.median(lat)) if lat.size else float("nan"),
        "latency_p99_ms": 1e3 * float(np.quantile(lat, 0.99)) if lat.size else float("nan"),
        "received": len(received), "sent": stats["sent_per_agent"] * n, "alive": len(sup.alive),
    }


REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", "PYTHONFAULTHANDLER": "1"}
"""(faulthandler: a process that aborts, e.g. at exit, leaves its threads' stacks in its stderr file)"""
PREFLIGHT_S = 60.0
"""Pre-flight timeout [s] of the fleet runs, supervisor and agents (the profiles' default is 20 s)."""
PROBED = 3
"""Robots whose telemetry the latency probe subscribes to (first, middle, last of the chain)."""


def fleet_profile(n: int, port: int, folder: Path, settings: dict[str, str] | None = None) -> tuple[Path, dict]:
    """The zenoh-agents profile with a chain of ``n`` robots (R0 circles, R{i} follows R{i-1} at
    d = 0.25 m, α = π/2, so the chain stands radially outside the circle), on router ``port``;
    ``settings``: dotted profile keys → YAML values set last (e.g. ``agents.drivers.default_link.express``)."""
    data = yaml.safe_load((REPO / "profiles" / "zenoh-agents-exp1-adrc.yaml").read_text())
    endpoint = [f"tcp/127.0.0.1:{port}"]
    robots = [{"name": "R0", "trajectory": {"kind": "circle", "center": [0.0, 0.0], "radius": 0.5, "period_s": 30.0,
                                            "clockwise": True}, "initial_pose": [0.52, 0.0, -1.5]}]
    robots += [{"name": f"R{i}", "follows": f"R{i - 1}", "formation": [{"d": 0.25, "alpha": math.pi / 2}],
                "initial_pose": [0.52 + 0.25 * i, 0.0, -1.5]} for i in range(1, n)]
    data.update(name=f"fleet-{n}", robots=robots, safety={"geofence": {"x": [-20.0, 20.0], "y": [-20.0, 20.0]}})
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = endpoint
        data["agents"]["drivers"][key]["connect"] = endpoint
    data["agents"]["supervisor_bus"]["listen"] = endpoint
    data["agents"]["bus"]["connect"] = endpoint
    data["agents"]["robots"] = [r["name"] for r in robots]
    data["metrics"]["windows_s"] = [[0.0, 5.0]]
    # 60 processes starting on 2 shared cores take longer than the default 20 s pre-flight
    data["drivers"]["preflight_timeout_s"] = data["agents"]["drivers"]["preflight_timeout_s"] = PREFLIGHT_S
    for dotted, value in (settings or {}).items():
        *parents, leaf = dotted.split(".")
        node = data
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = yaml.safe_load(value)
    path = folder / f"fleet-{n}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, data


def _wait_listening(port: int, timeout_s: float) -> None:
    """Until the supervisor's router accepts connections on ``port`` (as an operator starts it first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)


def _cpu_s(pid: int) -> float | None:
    """user + system CPU time [s] of a live process (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LatencyProbe:
    """A Zenoh client on the router subscribed to a few robots' agent telemetry: receive time
    minus the message's HLC stamp [s] (one host: the same wall clock)."""

    def __init__(self, endpoint: str, robots: list[str]) -> None:
        import zenoh

        c = zenoh.Config()
        for key, value in (("mode", "client"), ("connect/endpoints", [endpoint]),
                           ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
            c.insert_json5(key, json.dumps(value))
        self.latencies: list[float] = []
        self.robots = set(robots)
        self.session = zenoh.open(c)
        self.subs = [self.session.declare_subscriber(f"labctl/lab/agent/{r}/telemetry", self._on) for r in robots]
        self.subs.append(self.session.declare_subscriber("labctl/lab/agent/*/batch", self._on_batch))

    def _on(self, sample) -> None:
        try:
            hlc = orjson.loads(bytes(sample.payload))["hlc"]
        except (KeyError, ValueError):
            return
        self.latencies.append(time.time() - hlc / 1e9)

    def _on_batch(self, sample) -> None:
        try:
            items = orjson.loads(bytes(sample.payload))["batch"]
            hlcs = [item["hlc"] for item in items if item["robot"] in self.robots]
        except (KeyError, TypeError, ValueError):
            return
        now = time.time()
        self.latencies += [now - hlc / 1e9 for hlc in hlcs]

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def _missed(meta: dict) -> int | None:
    """Missed ticks of one session: the engine's count when recorded, else the gaps between its
    first and last recorded tick less what the recorder dropped."""
    stats = meta.get("ticks_stats")
    if isinstance(stats, dict) and "missed" in stats:
        return int(stats["missed"])
    if meta.get("first_tick") is None:
        return None
    return int(meta["last_tick"] - meta["first_tick"] + 1 - meta["ticks"] - (meta.get("recorder_drops") or 0))


def _session_meta(root: Path) -> dict:
    found = sorted(root.glob("*/session.json")) if root.exists() else []
    return json.loads(found[0].read_text()) if found else {}


def _clean(stderr: str) -> bool:
    return "Traceback" not in stderr and "Error" not in stderr


def _cpu_pct(samples: list[tuple[float, float]], window: tuple[float, float]) -> float:
    """CPU [% of one core] of one process over ``window`` [s, monotonic] from its (time, CPU s) samples."""
    mid = [x for x in samples if window[0] <= x[0] <= window[1]]
    return 100 * (mid[-1][1] - mid[0][1]) / (mid[-1][0] - mid[0][0]) if len(mid) > 1 else float("nan")


def run_fleet(n: int, p: int, seconds: float, work: Path, tree: Path | None, agent_args: list[str], k: int | None = None,
              sup_args: tuple[str, ...] = (), emu_args: tuple[str, ...] = (), extra_env: dict[str, str] | None = None,
              settings: dict[str, str] | None = None) -> dict:
    """One fleet run (see the module docstring); ``tree``: a checkout to run instead of this one;
    ``k``: robot-emulator processes (default one per robot; several robots each need a tree
    whose emulator takes several ``--robot``)."""
    k = n if k is None else k
    load = os.getloadavg()[0]
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    work.mkdir(parents=True)
    path, data = fleet_profile(n, port, work, settings)
    env = tree_env(tree, ENV) if tree is not None else dict(ENV)
    cwd = tree if tree is not None else ROOT  # `python -m` puts the working directory first on sys.path
    env.update(extra_env or {})
    py = [sys.executable, "-m"]
    names = [r["name"] for r in data["robots"]]
    groups = [names[i * n // p:(i + 1) * n // p] for i in range(p)]
    procs: list[subprocess.Popen] = []
    cpu: dict[int, list[tuple[float, float]]] = {}
    probe = None
    try:
        sup = subprocess.Popen(py + ["labctl", "run", str(path), "--out", str(work / "sup"), "--no-keyboard",
                                     "--duration", str(seconds), *sup_args],
                               stdout=subprocess.DEVNULL, stderr=(work / "stderr-supervisor.txt").open("w"), env=env, cwd=cwd)
        procs.append(sup)
        _wait_listening(port, 60.0)
        emulators = []
        for part in [data["robots"][i * n // k:(i + 1) * n // k] for i in range(k)]:
            named = [a for r in part for a in ("--robot", r["name"], "--pose", ",".join(str(v) for v in r["initial_pose"]))]
            emulators.append(subprocess.Popen(
                py + ["labctl.drivers.zenoh_bus.robot", *named, "--mode", "client", "--connect", endpoint, "--no-scouting",
                      *emu_args],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=cwd))
        procs += emulators
        time.sleep(2.0)  # the robots' sessions up before the agents connect
        agents = []
        for i, group in enumerate(groups):
            robots = [a for r in group for a in ("--robot", r)]
            agents.append(subprocess.Popen(
                py + ["labctl", "agent", str(path), *robots, "--out", str(work / f"agent-{i}"),
                      "--duration", str(seconds + 60), *agent_args],
                stdout=subprocess.DEVNULL, stderr=(work / f"stderr-agent-{i}.txt").open("w"), env=env, cwd=cwd))
        procs += agents
        probe = LatencyProbe(endpoint, [names[0], names[n // 2], names[-1]][:PROBED])
        started = time.monotonic()
        deadline = started + seconds + 120
        while sup.poll() is None and time.monotonic() < deadline:
            now = time.monotonic()
            for proc in [sup, *agents, *emulators]:
                c = _cpu_s(proc.pid)
                if c is not None:
                    cpu.setdefault(proc.pid, []).append((now, c))
            time.sleep(0.5)
        late = []
        try:
            sup.wait(timeout=30)
        except subprocess.TimeoutExpired:
            late.append(sup)
        for a in agents:
            try:
                a.wait(timeout=30)
            except subprocess.TimeoutExpired:
                late.append(a)
    finally:
        if probe is not None:
            probe.close()
        stop_processes(procs)
    sup_err = (work / "stderr-supervisor.txt").read_text() + (" (Error: did not exit within 30 s of its run's end)"
                                                              if sup in late else "")
    agent_errs = [(work / f"stderr-agent-{i}.txt").read_text() + (" (Error: did not exit within 30 s of the supervisor)"
                                                                 if a in late else "") for i, a in enumerate(agents)]
    sup_meta = _session_meta(work / "sup")
    missed = [_missed(_session_meta(work / f"agent-{i}")) for i in range(p)]
    known = [m for m in missed if m is not None]
    lat = np.asarray(probe.latencies[len(probe.latencies) // 10:]) if probe is not None else np.asarray([])
    samples = cpu.get(sup.pid, [])
    # the supervisor ticks for the last ``seconds`` of its life (pre-flight before): the middle half of those
    window = (samples[-1][0] - 0.75 * seconds, samples[-1][0] - 0.25 * seconds) if samples else (math.inf, -math.inf)
    sup_cpu = _cpu_pct(samples, window)
    agent_cpu = [c for a in agents if math.isfinite(c := _cpu_pct(cpu.get(a.pid, []), window))]
    robot_cpu = [c for e in emulators if math.isfinite(c := _cpu_pct(cpu.get(e.pid, []), window))]
    stats = sup_meta.get("ticks_stats") or {}
    return {
        "robots": n, "agents": p, "emulators": k, "load_1min": load,
        "args": " ".join([*agent_args, *(["sup:", *sup_args] if sup_args else []), *(["emu:", *emu_args] if emu_args else []),
                          *(["env:", *(f"{k}={v}" for k, v in extra_env.items())] if extra_env else []),
                          *(["profile:", *(f"{k}={v}" for k, v in settings.items())] if settings else [])]),
        "missed_per_agent": known,
        "missed_median": float(np.median(known)) if known else None, "missed_max": max(known) if known else None,
        "agents_without_ticks": len(missed) - len(known),
        "ticks_per_agent": round(seconds / data["tick_s"]),
        "sup_missed": stats.get("missed"), "sup_cpu_pct": sup_cpu,
        "agent_cpu_pct_median": float(np.median(agent_cpu)) if agent_cpu else float("nan"),
        "agent_cpu_pct_total": float(np.sum(agent_cpu)) if agent_cpu else float("nan"),
        "emulator_cpu_pct_total": float(np.sum(robot_cpu)) if robot_cpu else float("nan"),
        "latency_p99_ms": 1e3 * float(np.quantile(lat, 0.99)) if lat.size else float("nan"),
        "latency_median_ms": 1e3 * float(np.median(lat)) if lat.size else float("nan"),
        "sup_exit": sup.returncode, "sup_clean": _clean(sup_err), "sup_reason": sup_meta.get("reason"),
        "agent_exits": sorted({a.returncode for a in agents}),
        "agents_clean": sum(_clean(e) for e in agent_errs),
        "problems": ([sup_err.strip().splitlines()[-1]] if not _clean(sup_err) and sup_err.strip() else [])
                    + sorted({e.strip().splitlines()[-1] for e in agent_errs if not _clean(e) and e.strip()})[:3],
    }


def _split_variant(words: list[str]) -> tuple[list[str], tuple[str, ...], tuple[str, ...], dict[str, str], dict[str, str]]:
    """A variant's words as (agent, supervisor after ``sup:``, robot emulators after ``emu:``)
    options, the environment (``env: NAME=VALUE …``) of every process of the run and the
    profile's settings (``profile: dotted.key=VALUE …``, VALUE in YAML)."""
    parts: dict[str, list[str]] = {"": [], "sup:": [], "emu:": [], "env:": [], "profile:": []}
    part = ""
    for word in words:
        if word in parts:
            part = word
        else:
            parts[part].append(word)
    pairs = (lambda name: dict(w.split("=", 1) for w in parts[name]))
    return parts[""], tuple(parts["sup:"]), tuple(parts["emu:"]), pairs("env:"), pairs("profile:")


def fleet_main(args) -> None:
    layouts = [tuple(int(v) for v in item.split(":")) for item in args.layouts.split(",")]
    variants = [[]] + [v.split() for v in args.variants]  # agent args [sup: supervisor args] [emu: …] [env: …]
    work = Path(tempfile.mkdtemp(prefix="bench-fleet-", dir=args.keep))
    results = []
    with compared_trees(args.before, args.after) as trees:
        try:
            for rnd in range(args.rounds):
                for n, p, *k in layouts:
                    for words in variants:
                        for label, tree in trees.items():
                            tag = f"r{rnd}-{n}-{p}-{'a' if tree == ROOT else 'b'}-{len(results)}"
                            agent_args, sup_args, emu_args, env, settings = _split_variant(words)
                            r = run_fleet(n, p, args.seconds, work / tag, None if tree == ROOT else tree, agent_args,
                                          k[0] if k else None, sup_args, emu_args, env, settings)
                            r.update(round=rnd, tree=label)
                            results.append(r)
                            print(json.dumps(r), flush=True)
        finally:
            if args.keep is None:
                shutil.rmtree(work, ignore_errors=True)
    print()
    print("| tree | robots / agent / emulator processes | agent options | load (1 min) | missed ticks per agent, median / max (of N) | "
          "supervisor missed | CPU % supervisor / agents (sum; median) / emulators (sum) | telemetry p99 [ms] | start + close ok |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['tree']} | {r['robots']} / {r['agents']} / {r['emulators']} | {r['args'] or 'default'} | {r['load_1min']:.1f} | "
              f"{r['missed_median']} / {r['missed_max']} (of {r['ticks_per_agent']}) | {r['sup_missed']} | "
              f"{r['sup_cpu_pct']:.0f} / {r['agent_cpu_pct_total']:.0f}; {r['agent_cpu_pct_median']:.0f} / {r['emulator_cpu_pct_total']:.0f} | "
              f"{r['latency_p99_ms']:.1f} | {'yes' if _ok(r) else _failure(r)} |")
    print()
    print(f"Over {args.rounds} round(s), every agent process of every round pooled:")
    print("| tree | robots / agent / emulator processes | options | missed per agent: median / p99 / max (of N) | "
          "missed % (p99) | supervisor CPU % median | agents CPU % (sum) median | emulators CPU % (sum) median | "
          "telemetry p99 [ms] median | runs ok |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["tree"], r["robots"], r["agents"], r["emulators"], r["args"]), []).append(r)
    for (tree, n, p, k, opts), rs in groups.items():
        missed = np.asarray([m for r in rs for m in r["missed_per_agent"]], dtype=float)
        ticks = rs[0]["ticks_per_agent"]
        q = _quantile
        med = functools.partial(_median_of, rs)
        print(f"| {tree} | {n} / {p} / {k} | {opts or 'default'} | {q(missed, 0.5):.1f} / {q(missed, 0.99):.1f} / "
              f"{q(missed, 1.0):.0f} (of {ticks}) | {100 * q(missed, 0.99) / ticks:.2f} | {med('sup_cpu_pct'):.0f} | "
              f"{med('agent_cpu_pct_total'):.0f} | {med('emulator_cpu_pct_total'):.0f} | {med('latency_p99_ms'):.1f} | "
              f"{sum(map(_ok, rs))} of {len(rs)} |")


def _quantile(values: np.ndarray, f: float) -> float:
    return float(np.quantile(values, f)) if values.size else float("nan")


def _median_of(runs: list[dict], key: str) -> float:
    return float(np.nanmedian([r[key] for r in runs]))


def _ok(r: dict) -> bool:
    return r["sup_exit"] == 0 and r["sup_clean"] and r["agent_exits"] == [0] and r["agents_clean"] == r["agents"]


def _failure(r: dict) -> str:
    return "NO: " + "; ".join(r["problems"])[:160] + f" (supervisor exit {r['sup_exit']}, agents {r['agent_exits']})"


def bench_bus_costs(rounds: int, seconds: float) -> None:
    """The two per-tick bus costs of an agent process, alternated round by round in one process:
    draining 15 robots' poses from one emulator process (one batch per step vs one sample per
    robot, ``--pose-singles``; wall time of ``latest()`` and the process's CPU per drain) and a
    command put (express vs queued, five publishers, 200 Hz; wall time per put)."""
    from labctl.drivers.zenoh_bus.options import ZenohPoseSourceOptions
    from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource
    from labctl.drivers.zenoh_bus.session import open_session

    class Clock:
        def now(self) -> float:
            return time.monotonic()

    names = [f"R{i}" for i in range(15)]
    drains: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    puts: dict[str, list[float]] = {}

    async def drain(mode: str) -> None:
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        options = ZenohPoseSourceOptions(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
        source = ZenohPoseSource(options, Clock(), {}, set(names))
        await source.start()
        extra = ["--pose-singles"] if mode == "singles" else []
        robots = [a for n in names for a in ("--robot", n)]
        emulator = subprocess.Popen([sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", *robots, "--connect", endpoint,  # noqa: ASYNC220 - started once, before the measured loop
                                     "--no-scouting", *extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
        try:
            deadline = time.monotonic() + 60
            while len(source.bodies()) < len(names) and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            c0, t0, n = time.process_time(), time.monotonic(), 0
            while time.monotonic() - t0 < seconds:
                a = time.perf_counter()
                source.latest()
                drains.setdefault(mode, []).append(time.perf_counter() - a)
                n += 1
                await asyncio.sleep(0.005)
            cpu.setdefault(mode, []).append((time.process_time() - c0) / n)
        finally:
            stop_processes([emulator])
            await source.close()

    def put(express: bool) -> None:
        import zenoh

        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        router = open_session("router", [endpoint], [], False, False)
        sender = open_session("client", [], [endpoint], False, False)
        subs = [router.declare_subscriber(f"bench/R{i}/cmd", lambda sample: None) for i in range(5)]
        pubs = [sender.declare_publisher(f"bench/R{i}/cmd", congestion_control=zenoh.CongestionControl.DROP,
                                         priority=zenoh.Priority.REAL_TIME, express=express) for i in range(5)]
        payload = b'{"seq":1,"tick":1,"t":1.0,"v":0.1,"omega":0.1,"wheel_right":1.0,"wheel_left":1.0,"stop":false}'
        time.sleep(0.5)
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for pub in pubs:
                a = time.perf_counter()
                pub.put(payload)
                puts.setdefault("express" if express else "queued", []).append(time.perf_counter() - a)
            time.sleep(0.005)
        for entity in [*pubs, *subs]:
            entity.undeclare()
        sender.close()
        router.close()

    for _ in range(rounds):
        for mode in ("batch", "singles"):
            asyncio.run(drain(mode))
        for express in (True, False):
            put(express)
    print("| what | median [µs] | p99 [µs] | process CPU per drain [µs] (median of rounds) |")
    print("|---|---|---|---|")
    for mode, values in drains.items():
        a = 1e6 * np.asarray(values)
        print(f"| pose drain, 15 robots, {mode} | {np.median(a):.1f} | {np.quantile(a, 0.99):.1f} | {1e6 * np.median(cpu[mode]):.0f} |")
    for mode, values in puts.items():
        a = 1e6 * np.asarray(values)
        print(f"| command put, {mode} | {np.median(a):.1f} | {np.quantile(a, 0.99):.1f} | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--counts", default="3,10,30")
    parser.add_argument("--fleet", action="store_true", help="real processes: supervisor, robots and agents")
    parser.add_argument("--bus-costs", action="store_true",
                        help="pose drain (batch vs singles) and command put (express vs queued), --rounds alternated")
    parser.add_argument("--layouts", default="3:3,10:10,30:30,30:6,30:3", help="N:P[:K] = N robots in P agent processes (and K robot-emulator processes, default N)")
    parser.add_argument("--variants", action="append", default=[],
                        help="more agent options to run each layout with, e.g. '--timer spin', supervisor (labctl run) options "
                             "after 'sup:', robot-emulator options after 'emu:' and every process's environment after "
                             "'env:', e.g. '--keep-cpu-awake off sup: --timer sleep emu: --no-express env: NAME=VALUE' (repeatable)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--keep", help="keep the runs' sessions and stderr in a new folder under this one")
    parser.add_argument("--before", help="git revision (or a checkout's folder) to run every layout and variant from too, "
                                         "interleaved run by run (a temporary git worktree; its emulator must take several "
                                         "--robot when K < N)")
    parser.add_argument("--after", help="git revision (or folder) to run as 'after' instead of this working tree (which "
                                        "other edits in progress may break)")
    args = parser.parse_args()
    if args.fleet:
        fleet_main(args)
        return
    if args.bus_costs:
        bench_bus_costs(args.rounds, args.seconds)
        return
    print("agents | telemetry latency median / p99 [ms] | supervisor CPU % | merge median / p99 [µs] | received / sent | publisher CPU % per agent")
    for n in (int(c) for c in args.counts.split(",")):
        r = bench_supervisor(n, args.seconds)
        print(
            f"{r['agents']:6d} | {r['latency_median_ms']:6.2f} / {r['latency_p99_ms']:6.2f} | {r['supervisor_cpu_pct']:6.1f} | "
            f"{r['merge_median_us']:6.1f} / {r['merge_p99_us']:6.1f} | {r['received']} / {r['sent']} | {r['publisher_cpu_pct_per_agent']:5.2f}"
        )


if __name__ == "__main__":
    main()
