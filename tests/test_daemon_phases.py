"""The daemon's phases on their own: what keeps a run from starting, and closing under a budget."""

from __future__ import annotations

import asyncio
import time

from labctl.runtime.ports import LinkHealth
from labctl.runtime.shutdown import close_within
from labctl.runtime.startup import needed_bodies, start_problems, unless_stopped


def test_needed_bodies_adds_leaders_outside_the_controlled_robots():
    leader_of = {"L": None, "F1": "L", "F2": "F1"}
    assert needed_bodies(["F2"], leader_of) == ["F2", "F1"]
    assert needed_bodies(["L", "F1", "F2"], leader_of) == ["L", "F1", "F2"]


def test_start_problems_names_untracked_bodies_down_links_and_other_checks():
    health = {"L": LinkHealth(True), "F1": LinkHealth(False, "no reply")}
    problems = start_problems(["L", "F1"], {"L"}, health, ["clock not agreed"], lambda n: f"body-{n}")
    assert problems == ["not tracked: F1 (body 'body-F1')", "links down: F1 (no reply)", "clock not agreed"]
    assert start_problems(["L"], {"L"}, {"L": LinkHealth(True)}, [], str) == []


def test_a_stop_cancels_an_opening_phase_at_once():
    async def scenario():
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(0.05, stop.set)
        t0 = time.monotonic()
        reason = await unless_stopped(asyncio.sleep(30), stop, lambda: "SIGINT")
        return reason, time.monotonic() - t0

    reason, took = asyncio.run(scenario())
    assert reason == "SIGINT" and took < 5.0


def test_close_within_names_what_failed_and_abandons_what_hangs():
    async def fine():
        return None

    async def fails():
        raise OSError("port gone")

    async def hangs():
        await asyncio.sleep(30)

    def raises_at_call():
        raise RuntimeError("no close")

    async def scenario():
        closers = {"link A": fine, "link B": fails, "pose source": hangs, "extra": raises_at_call}
        return await close_within(closers, asyncio.Event(), budget_s=0.1)

    problems = asyncio.run(scenario())
    assert sorted(problems) == sorted(
        ["extra: RuntimeError('no close')", "link B: OSError('port gone')", "pose source: did not close before 0.1 s (abandoned)"]
    )


def test_a_second_stop_request_abandons_closing_before_the_budget():
    async def hangs():
        await asyncio.sleep(30)

    async def scenario():
        interrupted = asyncio.Event()
        asyncio.get_running_loop().call_later(0.05, interrupted.set)
        t0 = time.monotonic()
        problems = await close_within({"link A": hangs}, interrupted, budget_s=20.0)
        return problems, time.monotonic() - t0

    problems, took = asyncio.run(scenario())
    assert problems == ["link A: did not close before a second stop request (abandoned)"] and took < 10.0
