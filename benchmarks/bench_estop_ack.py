"""How long the e-stop tool waits for its acknowledgement in the agents lab with the policy on.

Starts the supervisor (the enforcing node), three agents and three robot processes on loopback
(as tests/test_e2e_access.py does), waits for their ticks, then opens one operator session and,
``--rounds`` times, alternately sets and clears the e-stop as the tool does: the put once a
subscriber is known (``deliver_estop``), then queries until every watcher shows the state
(``await_acknowledgement``). Prints the median and p99 of the acknowledgement (from the put's
return to the round whose replies all show the state) and how many watchers answered. A loaded machine
stretches both (the agents' ticks poll the watchers): compare runs side by side.

    .venv/bin/python benchmarks/bench_estop_ack.py --rounds 20
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh
from labctl.drivers.zenoh_bus import estop

from labctl.agents.access import parse_access_control, to_zenoh_config, user_session_config
from tests.conftest import free_port, stop_processes
from tests.test_e2e_access import ENV, access_section, agents_profile, start_lab


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--settle", type=float, default=15.0, help="wait for the agents' ticks [s]")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-estop-ack-") as tmp:
        port = free_port()
        path, data = agents_profile(pathlib.Path(tmp), port, True, duration_s=args.settle + 2.0 * args.rounds + 30.0)
        _supervisor, procs = start_lab(pathlib.Path(tmp), path, data, port, True)
        try:
            time.sleep(args.settle)
            os.environ["OP_PW"] = ENV["OP_PW"]
            spec = parse_access_control(access_section())
            session = zenoh.open(to_zenoh_config(user_session_config(spec, "console", f"tcp/127.0.0.1:{port}")))
            acks, failed, who = [], 0, set()
            try:
                for i in range(args.rounds):
                    active, nonce = i % 2 == 0, f"bench-{os.getpid()}-{i}"
                    reached = estop.deliver_estop(session, "lab", active, f"bench-{i}", "bench", 5.0, sleep=_fast_sleep,
                                                  nonce=nonce)
                    t1 = time.perf_counter()
                    acked, answers = estop.await_acknowledgement(session, "lab", active, 5.0, nonce)
                    t2 = time.perf_counter()
                    if not (reached and acked):
                        failed += 1
                        continue
                    acks.append(t2 - t1)
                    who |= {a.latch.who for a in answers if a.latch is not None}
            finally:
                session.close()
        finally:
            stop_processes(procs)
    print(f"rounds {args.rounds}, not acknowledged {failed}, watchers {len(who)}")
    if acks:
        print(f"acknowledgement after the put: median {1e3 * statistics.median(acks):.2f} ms, p99 {1e3 * p99(acks):.2f} ms")
    return 0 if failed == 0 else 1


def _fast_sleep(s: float) -> None:
    """deliver_estop's 0.1 s 'let it leave' pause is for a session about to close; this one stays open."""
    time.sleep(min(s, 0.01))


if __name__ == "__main__":
    sys.exit(main())
