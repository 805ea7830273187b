"""An unauthenticated peer flooding the supervisor's agent keys (no access control, the default
setup) grows none of its state: fixed cause names, payloads over the size limit dropped unread,
one ``reject`` event per cause, and the counts in the run's faults (labctl/agents/bus.py,
supervisor.py). Real Zenoh sessions on a loopback router."""

from __future__ import annotations

import asyncio
import time

import orjson

from labctl.agents.bus import OVERSIZED, TELEMETRY_MAX_BYTES, UNKNOWN_ROBOT, DropCounter, DropFaults, decode_telemetry
from labctl.agents.supervisor import UNKNOWN_AGENT, AgentSupervisor
from labctl.runtime.ports import fault_counts_of
from labctl.runtime.registry import DriverContext
from labctl.telemetry import TelemetryHub
from tests.conftest import free_port, load


def test_oversized_telemetry_is_dropped_before_parsing():
    drops = DropCounter()
    big = b'{"robot":"R3","pad":"' + b"a" * TELEMETRY_MAX_BYTES + b'"}'
    assert decode_telemetry(big, "R3", {"R3"}, {}, 0, 0.5, drops) is None
    assert drops.counts == {OVERSIZED: 1}
    for name in ("x1", "x2", "y" * 200):
        decode_telemetry(b"{}", name, {"R3"}, {}, 0, 0.5, drops)
    assert drops.counts == {OVERSIZED: 1, UNKNOWN_ROBOT: 3}


def test_drop_faults_is_a_consumer_that_takes_no_sample_and_reports_counts():
    drops = DropCounter()
    faults = DropFaults("agents", drops)
    hub = TelemetryHub([faults])
    hub.push(object())
    assert hub.drain_once(0.0) == 0 and hub.drop_counts() == {"agents": 0}
    drops.drop(UNKNOWN_ROBOT)
    assert fault_counts_of(faults) == {f"agents.{UNKNOWN_ROBOT}": 1}


def test_a_flooding_peer_grows_no_supervisor_state(tmp_path):
    from labctl.drivers.zenoh_bus.session import open_session

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    base = load("zenoh-agents-exp1-adrc")
    bus = {**base.agents.supervisor_bus, "listen": [endpoint]}
    profile = base.model_copy(update={"agents": base.agents.model_copy(update={"supervisor_bus": bus, "robots": ["R3"]})})
    supervisor = AgentSupervisor(profile, DriverContext(profile, None))
    names, big_ones = 2000, 5

    async def scenario():
        await supervisor.open()
        attacker = open_session("client", [], [endpoint], False, False)
        tokens = []
        try:
            for i in range(names):
                attacker.put(f"labctl/lab/agent/x{i:06d}{'y' * 40}/telemetry", b"{}")
            big = b'{"robot":"R3","pad":"' + b"a" * (1 << 20) + b'"}'
            for _ in range(big_ones):
                attacker.put("labctl/lab/agent/R3/telemetry", big)
            tokens = [attacker.liveliness().declare_token(f"labctl/lab/agent/z{i:04d}/alive") for i in range(50)]
            deadline = time.monotonic() + 20
            counts = supervisor.drops.counts
            while time.monotonic() < deadline and (
                    counts.get(UNKNOWN_ROBOT, 0) < names or counts.get(OVERSIZED, 0) < big_ones or counts.get(UNKNOWN_AGENT, 0) < 50):
                await asyncio.sleep(0.05)
            for token in tokens:
                token.undeclare()
            await asyncio.sleep(0.3)
        finally:
            attacker.close()
            await supervisor.close(0.0)

    asyncio.run(scenario())
    assert supervisor.drops.counts == {UNKNOWN_ROBOT: names, OVERSIZED: big_ones, UNKNOWN_AGENT: 50}, supervisor.drops.counts
    events = supervisor.drain_events(0, 0.0)
    assert sorted(e.reason for e in events if e.kind == "reject") == sorted([UNKNOWN_ROBOT, OVERSIZED, UNKNOWN_AGENT])
    assert len(events) == 3 and not supervisor.lost and not supervisor.alive and not supervisor.reports
    assert supervisor.faults.fault_counts() == {f"agents.{UNKNOWN_ROBOT}": names, f"agents.{OVERSIZED}": big_ones,
                                               f"agents.{UNKNOWN_AGENT}": 50}
    assert orjson.dumps(supervisor.faults.fault_counts())  # what session.json's faults take
