"""Fault: an agent SIGKILLed during a decentralised run and started again (issue 10, point 9).

Real processes on loopback: the supervisor (``labctl run``, the Zenoh router), three robot
processes and three agents (``labctl agent``). R2's agent (the middle of the chain) is killed
after a few seconds of control and restarted. Asserted: R1 stopped while R2's agent was gone;
R2's robot stood still in between (its watchdog); the restarted agent learned the start time
from the supervisor's queryable, kept the common tick index, held its robot (``agent_joining``)
until its controller had state, then commanded it again; R1 resumed through the normal resume
rule; the run finished with exit 0. Time bounds are wide (a busy machine); figures are printed.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

from labctl.agents.agent import JOINING, LEADER_AGENT_LOST
from labctl.session.reader import read_session
from labctl.session.replay import verify
from tests.conftest import free_port, stop_processes
from tests.test_e2e_agents import ENV, _profile, _sessions


def _agent(path, name, out):
    return subprocess.Popen(
        [sys.executable, "-m", "labctl", "agent", str(path), "--robot", name, "--out", str(out), "--duration", "60"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )


def _read(folder):
    try:
        return read_session(folder)
    except Exception:  # noqa: BLE001 - a session still being written may not parse yet
        return None


def _moving_span(root, robot) -> float:
    """Control time [s] between the first and the newest tick with no extra stop (0 before)."""
    folders = _sessions(root)
    s = _read(folders[0]) if folders else None
    if s is None:
        return 0.0
    moving = [t for t in s.ticks if not t.get("extra_stops") and t["applied"].get(robot) != [0.0, 0.0]]
    return moving[-1]["t"] - moving[0]["t"] if moving else 0.0


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(0.2)


def test_a_restarted_agent_rejoins_the_running_experiment(tmp_path):
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=36.0)  # room for a slow restart on a busy machine
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    agents: dict[str, subprocess.Popen] = {}
    try:
        supervisor = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / "sup"), "--no-keyboard"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(supervisor)
        time.sleep(1.5)
        for r in data["robots"]:
            pose = ",".join(str(v) for v in r["initial_pose"])
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
                 "--connect", endpoint, "--no-scouting", "--pose", pose],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
            ))
        for name in ("R3", "R2", "R1"):
            agents[name] = _agent(path, name, tmp_path / f"agent-{name}")
            procs.append(agents[name])
        _wait(lambda: _moving_span(tmp_path / "agent-R2", "R2") >= 3.0, 90, "R2's agent to drive 3 s")
        agents["R2"].send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        agents["R2"].wait(timeout=10)
        time.sleep(2.0)
        restarted = _agent(path, "R2", tmp_path / "agent-R2-again")
        procs.append(restarted)
        restarted_at = time.monotonic()
        out, err = supervisor.communicate(timeout=90)
        for p in (agents["R3"], agents["R1"], restarted):
            p.wait(timeout=30)
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, err[-3000:]
    assert restarted.returncode == 0, restarted.stderr.read()[-3000:]

    again = read_session(_sessions(tmp_path / "agent-R2-again")[0])
    first = again.ticks[0]
    moving = [t for t in again.ticks if t["applied"]["R2"] != [0.0, 0.0]]
    print(f"restarted R2 agent: first tick k={first['tick']} ({first['t']:.2f} s control time), "
          f"first command {moving[0]['t'] - first['t']:.3f} s later" if moving else "restarted R2 never moved")
    # the common tick index was kept: the restarted agent joined at the experiment's control time
    assert first["t"] > 3.0
    # held stopped until its controller had state, then commanded its robot again
    assert JOINING in (first.get("extra_stops") or {}).values()
    assert moving, "the restarted agent never commanded its robot"
    assert all(t["applied"]["R2"] == [0.0, 0.0] for t in again.ticks if t["tick"] < moving[0]["tick"])
    assert verify(again).identical  # a joined session replays bit for bit like any other

    # R2's robot stood still between the kill (plus its 0.25 s watchdog) and the rejoin
    sup = read_session(_sessions(tmp_path / "sup")[0])
    gap = [
        (t["now"], frame["poses"]["R2"])
        for t in sup.ticks
        if killed_at + 0.6 <= t["now"] <= restarted_at
        and (frame := sup.frames.get(t["tick"])) is not None and "R2" in frame["poses"]
    ]
    assert gap, "the supervisor recorded no pose of R2 while its agent was gone"
    x0, y0 = gap[0][1][:2]
    drift = max(math.hypot(p[0] - x0, p[1] - y0) for _, p in gap)
    print(f"R2 drift while its agent was gone: {drift * 1e3:.2f} mm over {gap[-1][0] - gap[0][0]:.2f} s")
    assert drift < 0.005
    assert any(e["kind"] == "agent_lost" and e["robot"] == "R2" for e in sup.events)
    assert sum(e["kind"] == "agent_alive" and e["robot"] == "R2" for e in sup.events) >= 2

    # R1 stopped while its leader's agent was gone and resumed through the normal rule afterwards
    r1 = read_session(_sessions(tmp_path / "agent-R1")[0])
    # the span while R2's agent was gone (the run's last tick may stop R1 again: R2's agent ends first)
    lost = [t for t in r1.ticks if killed_at <= t["now"] <= restarted_at + 1.0
            and LEADER_AGENT_LOST in (t.get("extra_stops") or {}).values()]
    assert lost, "R1 never stopped"
    resumed = [t for t in r1.ticks if t["now"] > lost[-1]["now"] and t["applied"]["R1"] != [0.0, 0.0]]
    assert resumed, "R1 never resumed"
    assert resumed[0]["now"] > moving[0]["now"] - 1.0  # not before its leader's agent was back and moving
    assert any(e["kind"] == "resume" and e["robot"] == "R1" for e in r1.events)
