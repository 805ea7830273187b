"""Many agents on one host (issue 14): several robots' controllers in one agent process, ten
agents starting and closing together, and a follower in a multi-robot agent stopping when its
leader's agent (another process) is killed. Real processes, real Zenoh on loopback."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time

import yaml

from labctl.agents.agent import LEADER_AGENT_LOST
from labctl.runtime.safety import LEADER_STOPPED
from labctl.session.reader import read_session
from labctl.session.replay import verify
from tests.conftest import free_port, stop_processes
from tests.faults.test_faults_agents import _moving_span, _wait
from tests.test_e2e_agents import ENV, _profile, _sessions


def _supervisor(path, out, port) -> subprocess.Popen:
    """The supervisor (``labctl run``), returned once its router accepts connections (as an
    operator starts it before the robots)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", str(path), "--out", str(out), "--no-keyboard"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )

    def listening() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    _wait(lambda: listening() or proc.poll() is not None, 60.0, "the supervisor's router")
    return proc


def _robot_processes(data, port) -> list[subprocess.Popen]:
    return [
        subprocess.Popen(
            [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
             "--connect", f"tcp/127.0.0.1:{port}", "--no-scouting", "--pose", ",".join(str(v) for v in r["initial_pose"])],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
        )
        for r in data["robots"]
    ]


def _agent(path, robots, out, duration_s=60.0) -> subprocess.Popen:
    named = [a for r in robots for a in ("--robot", r)]
    return subprocess.Popen(
        [sys.executable, "-m", "labctl", "agent", str(path), *named, "--out", str(out), "--duration", str(duration_s)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )


def _chain(tmp_path, port, n, duration_s):
    """The e2e agents profile with a chain of ``n`` robots (R0 circles; R{i} follows R{i-1} at
    d = 0.25 m, α = π/2) and a pre-flight timeout with room for many processes starting at once."""
    path, data = _profile(tmp_path, port, duration_s)
    data["robots"] = [{"name": "R0", "trajectory": {"kind": "circle", "center": [0.0, 0.0], "radius": 0.5,
                                                    "period_s": 30.0, "clockwise": True},
                       "initial_pose": [0.52, 0.0, -1.5]}]
    data["robots"] += [{"name": f"R{i}", "follows": f"R{i - 1}", "formation": [{"d": 0.25, "alpha": math.pi / 2}],
                        "initial_pose": [0.52 + 0.25 * i, 0.0, -1.5]} for i in range(1, n)]
    data["agents"]["robots"] = [r["name"] for r in data["robots"]]
    data["safety"] = {"geofence": {"x": [-10.0, 10.0], "y": [-10.0, 10.0]}}
    data["drivers"]["preflight_timeout_s"] = data["agents"]["drivers"]["preflight_timeout_s"] = 60.0
    data["metrics"]["windows_s"] = [[0.0, 1.0]]
    path.write_text(yaml.safe_dump(data))
    return path, data


def _clean(stderr: str) -> bool:
    return "Traceback" not in stderr and "Error" not in stderr


def test_one_agent_process_drives_three_robots_with_one_tick(tmp_path):
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=4.0)
    procs = []
    try:
        supervisor = _supervisor(path, tmp_path / "sup", port)
        procs.append(supervisor)
        procs += _robot_processes(data, port)
        agent = _agent(path, ["R3", "R2", "R1"], tmp_path / "agent")
        procs.append(agent)
        _, sup_err = supervisor.communicate(timeout=120)
        _, agent_err = agent.communicate(timeout=30)
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, sup_err
    assert agent.returncode == 0 and _clean(agent_err), agent_err
    (folder,) = _sessions(tmp_path / "agent")
    s = read_session(folder)
    assert s.meta["controlled"] == ["R3", "R2", "R1"] and s.meta["ticks_stats"]["ticks"] > 0
    for robot in ("R3", "R2", "R1"):  # every robot was commanded by the one tick
        assert any(t["applied"][robot] != [0.0, 0.0] for t in s.ticks), robot
    assert verify(s).identical
    # the supervisor recorded each robot's telemetry from its own key
    sup = read_session(_sessions(tmp_path / "sup")[0])
    assert not any(e["kind"] == "agent_lost" for e in sup.events)
    for robot in ("R3", "R2", "R1"):
        assert any(t["applied"].get(robot, [0.0, 0.0]) != [0.0, 0.0] for t in sup.ticks), f"the supervisor never saw {robot} move"


def test_a_follower_in_a_multi_robot_agent_stops_when_its_leaders_agent_is_killed(tmp_path):
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=8.0)
    procs = []
    try:
        supervisor = _supervisor(path, tmp_path / "sup", port)
        procs.append(supervisor)
        procs += _robot_processes(data, port)
        leader = _agent(path, ["R3"], tmp_path / "agent-R3")
        followers = _agent(path, ["R2", "R1"], tmp_path / "agent-R2R1")
        procs += [leader, followers]
        _wait(lambda: _moving_span(tmp_path / "agent-R2R1", "R1") >= 1.0, 90.0, "R1 moving for 1 s of control time")
        leader.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        _, sup_err = supervisor.communicate(timeout=90)
        _, follower_err = followers.communicate(timeout=30)
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, sup_err
    assert followers.returncode == 0 and _clean(follower_err), follower_err
    s = read_session(_sessions(tmp_path / "agent-R2R1")[0])
    after = [t for t in s.ticks if t["now"] >= killed_at]
    lost = next(t for t in after if (t.get("extra_stops") or {}).get("R2") == LEADER_AGENT_LOST)
    # behaviour with a wide margin for a busy machine (leader_timeout_s is 0.1 s)
    assert lost["now"] - killed_at < 3.0
    stopped = [t for t in after if t["now"] >= lost["now"]]
    assert all(t["applied"]["R2"] == [0.0, 0.0] and t["applied"]["R1"] == [0.0, 0.0] for t in stopped)
    # R1's leader R2 is in the same process: it stops with R2 on the same tick, read directly
    events = [e for e in s.events if e["kind"] == "stop" and e["robot"] == "R1" and e["tick"] >= lost["tick"]]
    assert events and LEADER_STOPPED in events[0]["reason"] and events[0]["tick"] == lost["tick"]
    assert verify(s).identical


def test_ten_agents_start_and_close_cleanly(tmp_path):
    port = free_port()
    path, data = _chain(tmp_path, port, 10, duration_s=3.0)
    procs, agents = [], []
    try:
        supervisor = _supervisor(path, tmp_path / "sup", port)
        procs.append(supervisor)
        procs += _robot_processes(data, port)
        agents = [_agent(path, [r["name"]], tmp_path / f"agent-{r['name']}") for r in data["robots"]]
        procs += agents
        _, sup_err = supervisor.communicate(timeout=180)
        errs = [a.communicate(timeout=60)[1] for a in agents]
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0 and _clean(sup_err), sup_err
    assert "duration of 3 s completed" in sup_err
    for a, err in zip(agents, errs):
        assert a.returncode == 0 and _clean(err), err
    for r in data["robots"]:
        (folder,) = _sessions(tmp_path / f"agent-{r['name']}")
        assert read_session(folder).meta["ticks_stats"]["ticks"] > 0


# -- the pieces, without processes -------------------------------------------------------------

def test_a_multi_robot_node_watches_only_leaders_in_other_processes():
    from labctl.agents.agent import JOINING, NOT_STARTED, AgentNode
    from labctl.runtime.registry import DriverContext
    from tests.conftest import load

    profile = load("zenoh-agents-exp1-adrc")
    node = AgentNode(profile, ["R2", "R1"], DriverContext(profile, None))
    assert node.external_leader == {"R2": "R3"} and set(node.leaders) == {"R3"}  # R1's leader R2 is here
    assert node.extra_stops(0) == {"R2": NOT_STARTED, "R1": NOT_STARTED}
    node.started = True
    assert node.extra_stops(1) == {"R2": LEADER_AGENT_LOST}  # R1 stops with R2 in the shared tick
    watch = node.leaders["R3"]
    watch.alive, watch.seen_at = True, time.monotonic()
    assert node.extra_stops(2) is None
    watch.seen_at = time.monotonic() - 10 * profile.agents.leader_timeout_s  # silent: lost
    assert node.extra_stops(3) == {"R2": LEADER_AGENT_LOST}
    watch.seen_at = time.monotonic()
    node.has_state = lambda robot: robot == "R2"
    node.mark_joining()
    assert node.extra_stops(4) == {"R1": JOINING}
    node.has_state = lambda robot: True
    assert node.extra_stops(5) is None and not node.joining


def test_each_robots_telemetry_carries_only_its_own_stops():
    import orjson

    from labctl.agents.bus import encode_telemetry
    from labctl.runtime.control_tick import TickOutput
    from labctl.telemetry import TelemetrySample

    out = TickOutput(7, 0.035, {}, {}, {"R2": (0.0, 0.0), "R1": (0.1, 0.2)}, [], 0.035, {"R2": frozenset({"stale_pose"})})
    sample = TelemetrySample(7, 0.035, 1.0, 0.0, 0.0, None, {}, (), out, {"R2": LEADER_AGENT_LOST})
    r2 = orjson.loads(encode_telemetry("R2", 1, sample))
    r1 = orjson.loads(encode_telemetry("R1", 1, sample))
    assert r2["stopped"] == sorted([LEADER_AGENT_LOST, "stale_pose"]) and r1["stopped"] == []
    assert r1["applied"] == [0.1, 0.2]


def _fake_proc(root, pid: int, argv: list[str], cpus: str):
    d = root / str(pid)
    d.mkdir()
    (d / "cmdline").write_bytes("\0".join(argv).encode() + b"\0")
    (d / "status").write_text(f"Name:\tpython\nCpus_allowed_list:\t{cpus}\n")


def test_keep_awake_spreads_ticks_and_shares_spinners(tmp_path):
    from labctl.runtime.keepawake import choose_cpu, pinned_ticks, spinner_cpus

    py = "/venv/bin/python"
    _fake_proc(tmp_path, 10, [py, "-m", "labctl", "run", "p.yaml"], "1")
    _fake_proc(tmp_path, 11, [py, "-m", "labctl", "agent", "p.yaml", "--robot", "R1"], "1")
    _fake_proc(tmp_path, 12, ["/venv/bin/labctl", "agent", "p.yaml", "--robot", "R2"], "0")
    _fake_proc(tmp_path, 13, [py, "-m", "labctl", "agent", "p.yaml", "--robot", "R3"], "0-1")  # not pinned
    _fake_proc(tmp_path, 14, [py, "-m", "labctl.runtime.keepawake", "1", "10"], "1")
    _fake_proc(tmp_path, 15, [py, "worker.py", "run"], "0")  # not labctl
    assert pinned_ticks(tmp_path, me=99) == {1: 2, 0: 1}
    assert pinned_ticks(tmp_path, me=11) == {1: 1, 0: 1}
    assert spinner_cpus(tmp_path) == {1}
    assert choose_cpu({0, 1}, {1: 2, 0: 1}) == 0
    assert choose_cpu({0, 1}, {}) == 1  # ties: the highest CPU, as a single process always had
    assert choose_cpu({0, 1}, {1: 1, 0: 1}) == 1


def test_the_sleep_timer_never_spins_and_still_wakes_after_the_deadline():
    import asyncio

    from labctl.runtime.clock import SPIN_LEAD_S, TimerMode, realtime_clock

    async def wake_lateness(clock) -> list[float]:
        out = []
        for _ in range(5):
            deadline = clock.now() + 0.002
            await clock.sleep_until(deadline)
            out.append(clock.now() - deadline)
        return out

    with realtime_clock(TimerMode.sleep) as clock:
        assert clock._lead_s == 0.0 and clock._fallback_lead_s == 0.0
        assert all(late >= 0.0 for late in asyncio.run(wake_lateness(clock)))
    with realtime_clock("spin") as clock:
        assert clock._lead_s == SPIN_LEAD_S
