"""An agent takes the supervisor's start time only when it is finite and within its own start wait
of now (labctl/agents/node.py: start_problem): a crafted ``start_unix`` from a control reply
neither makes it wait forever nor crashes it; it is counted by a fixed cause naming the field."""

from __future__ import annotations

import asyncio
import time

import orjson
import pytest

from labctl.agents.node import (
    START_NOT_FINITE,
    START_TOO_FAR_AHEAD,
    START_TOO_FAR_BEHIND,
    AgentNode,
    start_problem,
    start_wait_s,
)
from labctl.runtime.registry import DriverContext
from tests.conftest import free_port, load


def test_start_problem_accepts_a_start_within_the_start_wait_and_the_runs_duration():
    now = 1.9e9
    assert start_problem(now + 1.0, now, 15.0, 30.0) is None  # the supervisor's: 1 s ahead
    assert start_problem(now - 20.0, now, 15.0, 30.0) is None  # a late join, 20 s into a 30 s run
    assert start_problem(1e12, now, 15.0, 30.0) == START_TOO_FAR_AHEAD
    assert start_problem(now + 16.0, now, 15.0, 30.0) == START_TOO_FAR_AHEAD
    assert start_problem(-1e308, now, 15.0, 30.0) == START_TOO_FAR_BEHIND
    assert start_problem(now - 31.0, now, 15.0, 30.0) == START_TOO_FAR_BEHIND
    for bad in (float("inf"), float("nan"), True, "soon", None, [now]):
        assert start_problem(bad, now, 15.0, 30.0) == START_NOT_FINITE
    assert "start_unix" in START_NOT_FINITE and "start_unix" in START_TOO_FAR_AHEAD


@pytest.mark.parametrize("start, cause", [(1e12, START_TOO_FAR_AHEAD), (-1e308, START_TOO_FAR_BEHIND), ("x", START_NOT_FINITE)])
def test_a_crafted_start_from_a_fake_supervisor_is_dropped_and_counted(start, cause):
    """A fake supervisor (a loopback Zenoh router whose control queryable answers ``run: true``
    with a crafted start) and a real agent node asking it: the start is not taken (before, 1e12
    made the agent wait forever and -1e308 overflowed when tick 0 was computed), a good one
    after it is."""
    from labctl.drivers.zenoh_bus.session import open_session

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    base = load("zenoh-agents-exp1-adrc")
    bus = {**base.agents.bus, "connect": [endpoint]}
    profile = base.model_copy(update={"agents": base.agents.model_copy(update={"bus": bus})})
    router = open_session("router", [endpoint], [], False, False)
    answer = {"start_unix": start}
    queryable = router.declare_queryable(
        "labctl/lab/control", lambda q: q.reply(q.key_expr, orjson.dumps({"run": True, "start_unix": answer["start_unix"],
                                                                           "reason": "x", "by": "attacker"})))
    node = AgentNode(profile, ["R3"], DriverContext(profile, None))

    async def scenario():
        await node.open_session(5.0)
        node.declare()
        try:
            deadline = time.monotonic() + 10
            while node.drops.counts.get(cause, 0) < 2 and time.monotonic() < deadline:
                node.query_control()
                await asyncio.sleep(0.05)
            assert node.started and node.start_unix is None and node.drops.counts.get(cause, 0) >= 2, node.drops.counts
            assert node.start_rejected == cause
            answer["start_unix"] = good = time.time() + 1.0
            while node.start_unix is None and time.monotonic() < deadline:
                node.query_control()
                await asyncio.sleep(0.05)
            assert node.start_unix == good
        finally:
            await node.release()

    try:
        asyncio.run(scenario())
    finally:
        queryable.undeclare()
        router.close()
    assert start_wait_s(profile) == 3 * profile.drivers.preflight_timeout_s
