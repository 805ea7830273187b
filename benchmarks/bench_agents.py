"""Agents on Zenoh: message latency between agents, CPU per agent, supervisor cost vs agent count.

    .venv/bin/python benchmarks/bench_agents.py [--seconds 10] [--counts 3,10,30]

1. Latency: an agent's telemetry (the real payload, labctl.agents.bus.encode_telemetry) from a
   publisher process through the supervisor's router to a follower agent's subscriber, at 200 Hz
   (one-way, CLOCK_MONOTONIC is shared on one machine): median and p99.
2. Supervisor cost: N simulated agents (one child process publishing N agents' telemetry at
   200 Hz each) into a real AgentSupervisor (router) whose 5 ms loop merges every agent's newest
   report into the tick output, as `labctl run` in supervisor mode does: supervisor CPU (% of one
   core), merge time per tick (median, p99), reports received vs sent.
Loopback only, scouting off.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import subprocess
import sys
import time

import numpy as np
import orjson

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--counts", default="3,10,30")
    args = parser.parse_args()
    print("agents | telemetry latency median / p99 [ms] | supervisor CPU % | merge median / p99 [µs] | received / sent | publisher CPU % per agent")
    for n in (int(c) for c in args.counts.split(",")):
        r = bench_supervisor(n, args.seconds)
        print(
            f"{r['agents']:6d} | {r['latency_median_ms']:6.2f} / {r['latency_p99_ms']:6.2f} | {r['supervisor_cpu_pct']:6.1f} | "
            f"{r['merge_median_us']:6.1f} / {r['merge_p99_us']:6.1f} | {r['received']} / {r['sent']} | {r['publisher_cpu_pct_per_agent']:5.2f}"
        )


if __name__ == "__main__":
    main()
