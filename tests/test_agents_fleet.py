"""Many agents on one host (issue 14 point 5): an agent process's robots' telemetry in one batch
message per tick (what the supervisor drops and counts), which robots go in it, and one
robot-emulator process standing in for several robots in a short end-to-end run."""

from __future__ import annotations

import json
import subprocess
import sys

import orjson

from labctl.agents.bus import DropCounter, decode_batch, encode_batch
from labctl.session.reader import read_session
from tests.conftest import free_port, load, stop_processes
from tests.test_agents_bus import NOW_NS, _msg
from tests.test_agents_many import _agent, _clean, _supervisor
from tests.test_e2e_agents import ENV, _profile, _sessions

KNOWN = {"R1", "R2", "R3"}


def _batch(*items) -> bytes:
    return orjson.dumps({"batch": [orjson.loads(i) if isinstance(i, bytes) else i for i in items]})


def _decode(payload, key_robot="R2", last=None, drops=None):
    drops = drops if drops is not None else DropCounter()
    return decode_batch(payload, key_robot, KNOWN, last or {}, NOW_NS, 0.5, drops), drops


def test_a_batch_gives_each_robots_report_checked_as_its_own_message():
    reports, drops = _decode(_batch(_msg(), _msg(robot="R3", tick=11)))
    assert [(r.robot, r.tick) for r in reports] == [("R2", 10), ("R3", 11)] and not drops.counts


def test_bad_batches_and_bad_items_are_dropped_and_counted():
    drops = DropCounter()
    whole = [  # the whole batch is refused
        (_batch(_msg()), "R9", "telemetry batch from unknown robot"),
        (b"\x00not json", "R2", "undecodable telemetry payload"),
        (orjson.dumps([orjson.loads(_msg())]), "R2", "telemetry batch of the wrong shape"),
        (_batch(_msg(robot="R3")), "R2", "telemetry batch of the wrong shape"),  # the key's robot comes first
        (orjson.dumps({"batch": []}), "R2", "telemetry batch of the wrong shape"),
        (_batch(*[_msg()] * 4), "R2", "telemetry batch longer than the agents' robots"),
    ]
    for payload, key, cause in whole:
        reports, _ = _decode(payload, key, drops=drops)
        assert reports == [] and cause in drops.counts, (cause, drops.counts)
    # one bad item is dropped alone, by its own cause; the others are used
    reports, _ = _decode(_batch(_msg(), _msg(robot="R9"), _msg(robot="R2", tick=12), _msg(robot="R1", u=[float("nan"), 0.0])),
                         drops=drops)
    assert reports == []  # 4 items > 3 robots: refused whole
    reports, _ = _decode(_batch(_msg(), _msg(robot="R9"), _msg(robot="R1", u=[float("nan"), 0.0])), drops=drops)
    assert [r.robot for r in reports] == ["R2"]
    assert drops.counts["telemetry batch item of an unknown or repeated robot"] == 1
    assert drops.counts["telemetry field 'u' not a list of finite numbers"] == 1
    reports, _ = _decode(_batch(_msg(), _msg(robot="R3", tick=3)), last={"R3": 5}, drops=drops)
    assert [r.robot for r in reports] == ["R2"] and drops.counts["telemetry tick went backwards"] == 1
    assert len(drops.new_causes()) == len(drops.counts)


def test_robots_followed_from_another_process_keep_their_own_key():
    from labctl.agents.agent import AgentNode
    from labctl.runtime.registry import DriverContext

    profile = load("zenoh-agents-exp1-adrc")  # R3 leads, R2 follows R3, R1 follows R2
    ctx = DriverContext(profile, None)
    node = AgentNode(profile, ["R3", "R2"], ctx)
    assert node.solo == ["R3", "R2"] and node.batched == []  # R1's agent follows R2; R3 alone is no batch
    node = AgentNode(profile, ["R1", "R2"], ctx)
    assert node.solo == [] and node.batched == ["R1", "R2"]
    node = AgentNode(profile, ["R1", "R2", "R3"], ctx)
    assert node.solo == [] and node.batched == ["R1", "R2", "R3"]
    node = AgentNode(profile, ["R1"], ctx)
    assert node.solo == ["R1"] and node.batched == []


def test_a_batch_carries_each_robots_own_message():
    from labctl.runtime.control_tick import TickOutput
    from labctl.telemetry import TelemetrySample

    out = TickOutput(7, 0.035, {}, {}, {"R2": (0.0, 0.0), "R1": (0.1, 0.2)}, [], 0.035, {"R2": frozenset({"stale_pose"})})
    sample = TelemetrySample(7, 0.035, 1.0, 0.0, 0.0, None, {}, (), out, None)
    reports, drops = _decode(encode_batch(["R1", "R2"], NOW_NS, sample), "R1")
    assert not drops.counts and [r.robot for r in reports] == ["R1", "R2"]
    assert reports[0].data["applied"] == [0.1, 0.2] and reports[1].data["stopped"] == ["stale_pose"]


def test_one_emulator_process_stands_in_for_three_robots_of_one_batched_agent(tmp_path):
    """Supervisor, one robot-emulator process for R1–R3 and one agent for R1–R3 (telemetry in
    one batch per tick): the robots move, the supervisor records them, everything exits 0."""
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=3.0)
    poses = [a for r in data["robots"] for a in ("--robot", r["name"], "--pose", ",".join(str(v) for v in r["initial_pose"]))]
    procs = []
    try:
        supervisor = _supervisor(path, tmp_path / "sup", port)
        procs.append(supervisor)
        emulator = subprocess.Popen(
            [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", *poses, "--mode", "client",
             "--connect", f"tcp/127.0.0.1:{port}", "--no-scouting"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(emulator)
        agent = _agent(path, ["R1", "R2", "R3"], tmp_path / "agent")
        procs.append(agent)
        _, sup_err = supervisor.communicate(timeout=120)
        _, agent_err = agent.communicate(timeout=30)
        emulator.terminate()
        emu_out, emu_err = emulator.communicate(timeout=10)
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, sup_err
    assert agent.returncode == 0 and _clean(agent_err), agent_err
    assert emulator.returncode == 0 and "Traceback" not in emu_err, emu_err
    lines = emu_out.splitlines()
    assert sorted(line for line in lines if line.startswith("ready")) == ["ready R1", "ready R2", "ready R3"]
    summaries = {s["robot"]: s for s in (json.loads(line) for line in lines if line.startswith("{"))}
    assert sorted(summaries) == ["R1", "R2", "R3"] and all(s["rx"] > 0 and not s["rejected"] for s in summaries.values())
    sup = read_session(_sessions(tmp_path / "sup")[0])
    assert not sup.meta.get("bus_drops")
    for robot in ("R1", "R2", "R3"):
        assert any(t["applied"].get(robot, [0.0, 0.0]) != [0.0, 0.0] for t in sup.ticks), f"the supervisor never saw {robot} move"


def test_the_supervisor_lingers_at_close_until_the_agents_leave_within_its_bound():
    """After the stop, close waits for the agents' tokens to go (an agent that lost the stop put
    hears it from the control queryable meanwhile), never past ``linger_s``."""
    import asyncio
    import time

    from labctl.drivers.zenoh_bus.session import CLOSE_TIMEOUT_S

    from labctl.agents.bus import UNDECLARE_TIMEOUT_S
    from labctl.agents.supervisor import LINGER_S, AgentSupervisor
    from labctl.runtime.registry import DriverContext
    from labctl.runtime.shutdown import SHUTDOWN_BUDGET_S

    assert LINGER_S + UNDECLARE_TIMEOUT_S + CLOSE_TIMEOUT_S < SHUTDOWN_BUDGET_S  # room for the undeclare and release
    profile = load("zenoh-agents-exp1-adrc")

    async def close_with(alive: set[str], leave_after_s: float | None, linger_s: float) -> float:
        sup = AgentSupervisor(profile, DriverContext(profile, None))
        sup.started, sup.alive = True, set(alive)
        if leave_after_s is not None:
            asyncio.get_running_loop().call_later(leave_after_s, sup.alive.clear)
        t0 = time.monotonic()
        await sup.close(linger_s=linger_s)
        return time.monotonic() - t0

    assert asyncio.run(close_with({"R1"}, 0.05, linger_s=30.0)) < 10.0  # left: no need to wait the bound
    assert asyncio.run(close_with({"R1"}, None, linger_s=0.1)) >= 0.1  # still there: waited the bound, then closed
    assert asyncio.run(close_with(set(), None, linger_s=30.0)) < 10.0  # nobody to wait for


def test_exit_waits_for_abandoned_zenoh_calls_and_leaves_without_a_blocked_one():
    """A Zenoh call abandoned at close that returns during interpreter finalization aborts the
    process (exit -6): the CLI's exit waits for such calls briefly, then leaves without them."""
    import threading
    import time

    import pytest
    import typer

    from labctl.cli.run import exit_clear_of_abandoned_calls

    quick = threading.Thread(target=time.sleep, args=(0.05,), name="zenoh quick call", daemon=True)
    quick.start()
    with pytest.raises(typer.Exit) as exit_:
        exit_clear_of_abandoned_calls(3)
    assert exit_.value.exit_code == 3 and not quick.is_alive()
    code = ("import threading, time\nfrom labctl.cli.run import exit_clear_of_abandoned_calls\n"
            "threading.Thread(target=time.sleep, args=(60,), name='zenoh blocked call', daemon=True).start()\n"
            "print('leaving', flush=True)\nexit_clear_of_abandoned_calls(3)\n")
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=ENV, check=False)
    assert done.returncode == 3 and done.stdout == "leaving\n" and time.monotonic() - t0 < 30


def test_the_supervisor_sleeps_when_every_robot_runs_on_an_agent():
    from labctl.agents.supervisor import supervisor_timer
    from labctl.runtime.clock import TimerMode
    from tests.conftest import load

    every = load("zenoh-agents-exp1-adrc")
    assert set(every.agents.robots) == {r.name for r in every.robots}
    assert supervisor_timer(every) == TimerMode.sleep
    some = every.model_copy(update={"agents": every.agents.model_copy(update={"robots": ["R3"]})})
    assert supervisor_timer(some) == TimerMode.spin
    assert supervisor_timer(load("paper-exp1-adrc")) == TimerMode.spin


def test_an_agents_zenoh_links_queue_their_commands_unless_the_profile_says_express():
    from labctl.drivers.zenoh_bus.link import ZenohLink

    from labctl.agents.agent import agent_profile
    from labctl.runtime.assembly import build_drivers
    from tests.conftest import load

    base = load("zenoh-agents-exp1-adrc")
    _, links, _ = build_drivers(agent_profile(base), None, robots=["R1"])
    assert isinstance(links["R1"], ZenohLink) and links["R1"].options.express is False
    drivers = base.agents.drivers
    express = drivers.default_link.model_copy(update={"express": True})
    explicit = base.model_copy(update={"agents": base.agents.model_copy(
        update={"drivers": drivers.model_copy(update={"default_link": express})})})
    _, links, _ = build_drivers(agent_profile(explicit), None, robots=["R1"])
    assert links["R1"].options.express is True
    assert agent_profile(load("paper-exp1-adrc")).drivers.default_link.driver == "sim"
