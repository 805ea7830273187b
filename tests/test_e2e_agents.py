"""Decentralised experiment 1: three agent processes, three robot processes and the supervisor,
all on loopback through the supervisor's Zenoh router. Killing the middle agent stops its
follower; the supervisor's session records when and why."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import yaml

from labctl.metrics import profile_metrics
from labctl.session.reader import read_session
from labctl.session.replay import verify
from tests.conftest import PROFILES, free_port, stop_processes

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


def _profile(tmp_path, port, duration_s=16.0, host="127.0.0.1"):
    """Experiment 1 with agents, the supervisor listening on ``host:port``, everyone else connecting to it."""
    data = yaml.safe_load((PROFILES / "zenoh-agents-exp1-adrc.yaml").read_text())
    listen, connect = [f"tcp/{host}:{port}"], [f"tcp/{host}:{port}"]
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = listen
        data["agents"]["drivers"][key]["connect"] = connect
    data["agents"]["supervisor_bus"]["listen"] = listen
    data["agents"]["bus"]["connect"] = connect
    data["duration_s"] = duration_s
    data["metrics"]["windows_s"] = [[4.0, 9.0]]
    path = tmp_path / "agents.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, data


def _sessions(root):
    return [p for p in root.iterdir() if (p / "session.json").is_file()] if root.exists() else []


def test_agents_run_experiment_1_and_a_killed_agent_stops_its_follower(tmp_path):
    port = free_port()
    path, data = _profile(tmp_path, port)
    endpoint = f"tcp/127.0.0.1:{port}"
    procs, agents = [], {}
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
                 "--connect", endpoint, "--no-scouting", "--pose", pose, "--noise-m", "0.0005", "--noise-rad", "0.002"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
            ))
        for name in ("R3", "R2", "R1"):
            agents[name] = subprocess.Popen(
                [sys.executable, "-m", "labctl", "agent", str(path), "--robot", name, "--out", str(tmp_path / f"agent-{name}"),
                 "--duration", "30"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
            )
            procs.append(agents[name])
        # wait until R1's agent has run 10 s of control time, then kill the middle agent
        deadline = time.monotonic() + 90
        killed_at = None
        while time.monotonic() < deadline and killed_at is None:
            time.sleep(0.2)
            folders = _sessions(tmp_path / "agent-R1")
            if not folders:
                continue
            try:
                s = read_session(folders[0])
            except Exception:
                continue
            moving = [t for t in s.ticks if not t.get("extra_stops")]
            if moving and moving[-1]["t"] - moving[0]["t"] >= 10.0:
                agents["R2"].send_signal(signal.SIGKILL)
                killed_at = time.monotonic()
        assert killed_at is not None, "agents never got going: " + agents["R1"].stderr.read()[-2000:] if agents["R1"].poll() is not None else "timeout"
        out, err = supervisor.communicate(timeout=60)
        for name in ("R3", "R1"):
            agents[name].wait(timeout=30)
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, err
    # R1's agent stopped its robot when R2's agent vanished: latency from the kill (same CLOCK_MONOTONIC)
    r1 = read_session(_sessions(tmp_path / "agent-R1")[0])
    lost = [t for t in r1.ticks if t["now"] >= killed_at and "R1" in (t.get("extra_stops") or {})]
    assert lost, "R1 never stopped"
    latency = lost[0]["now"] - killed_at
    print(f"R1 stopped {latency * 1e3:.1f} ms after the middle agent was killed")
    # behaviour, with a wide margin for a busy machine (leader_timeout_s is 0.1 s; the figure is printed)
    assert latency < 3.0
    assert all(t["applied"]["R1"] == [0.0, 0.0] for t in r1.ticks if t["now"] >= lost[0]["now"])
    assert verify(r1).identical
    # the supervisor recorded the agents' telemetry and the loss, and its session reads like any other
    sup = read_session(_sessions(tmp_path / "sup")[0])
    assert any(e["kind"] == "agent_lost" and e["robot"] == "R2" for e in sup.events)
    log = sup.to_runlog()
    metrics = {m.robot: m for m in profile_metrics(log, sup.profile)}
    pos = metrics["R3"].signals[0].rms["4-9s"]
    dist = [metrics[f].signals[0].rms["4-9s"] for f in ("R2", "R1")]
    ang = [metrics[f].signals[1].rms["4-9s"] for f in ("R2", "R1")]
    print("supervisor-recorded RMS 4-9 s:", pos, dist, ang)
    # the formation is held (an idle machine gives ~0.01 m / 0.005 m / 0.02 rad; figures belong in
    # benchmarks): bounds ten times those, far below what a lost or diverging formation gives
    assert pos < 0.15 and max(dist) < 0.1 and max(ang) < 0.5
    report = subprocess.run([sys.executable, "-m", "labctl", "report", str(sup.path), "--out", str(tmp_path / "rep")],
                            capture_output=True, text=True, timeout=120, env=ENV)
    assert report.returncode == 0, report.stderr
    replay = subprocess.run([sys.executable, "-m", "labctl", "replay", str(sup.path), "-q"],
                            capture_output=True, text=True, timeout=120, env=ENV)
    assert replay.returncode == 0, replay.stderr
    assert "verified from the agents' own sessions" in replay.stderr


def test_an_agent_whose_supervisor_is_killed_stops_and_ends_its_run(tmp_path):
    """The supervisor (router, queryable, stop) SIGKILLed mid-run: its stop never comes, so the
    leader's agent ends on ``agents.supervisor_timeout_s`` of unanswered control queries (exit 4,
    the reason in its session), its robot stopped, instead of running out its own 60 s."""
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=40.0)
    data["agents"]["robots"] = ["R3"]  # R2 and R1 controlled by the supervisor itself
    data["agents"]["supervisor_timeout_s"] = 2.0
    path.write_text(yaml.safe_dump(data))
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = []
    try:
        supervisor = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / "sup"), "--no-keyboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
        )
        procs.append(supervisor)
        time.sleep(1.5)
        for r in data["robots"]:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
                 "--connect", endpoint, "--no-scouting", "--pose", ",".join(str(v) for v in r["initial_pose"])],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
            ))
        agent = subprocess.Popen(
            [sys.executable, "-m", "labctl", "agent", str(path), "--robot", "R3", "--out", str(tmp_path / "agent"),
             "--duration", "60"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(agent)
        deadline = time.monotonic() + 90
        killed_at = None
        while time.monotonic() < deadline and killed_at is None and agent.poll() is None:
            time.sleep(0.2)
            folders = _sessions(tmp_path / "agent")
            try:
                s = read_session(folders[0]) if folders else None
            except Exception:
                continue
            moving = [t for t in s.ticks if not t.get("extra_stops")] if s else []
            if moving and moving[-1]["t"] - moving[0]["t"] >= 2.0:
                supervisor.send_signal(signal.SIGKILL)
                killed_at = time.monotonic()
        assert killed_at is not None, f"the agent never got going (exit {agent.poll()})"
        _, err = agent.communicate(timeout=40)
        ended_after = time.monotonic() - killed_at
    finally:
        stop_processes(procs)
    print(f"the agent ended {ended_after:.1f} s after its supervisor was killed (supervisor_timeout_s 2 s)")
    assert agent.returncode == 4, err[-2000:]
    assert "supervisor unreachable" in err
    s = read_session(_sessions(tmp_path / "agent")[0])
    assert s.meta["exit_code"] == 4 and "supervisor unreachable" in s.meta["reason"]
    after = [t for t in s.ticks if t["now"] > killed_at + 1.0]
    assert after and all(t["applied"]["R3"] == [0.0, 0.0] for t in after)


BROKEN_POLL = r'''
import runpy, sys
from labctl.agents import node
calls = []
fail_after = int(sys.argv.pop(1))
original = node.AgentNode.query_control
def query_control(self):
    calls.append(1)
    if len(calls) > fail_after:
        raise RuntimeError("injected poll failure")
    original(self)
node.AgentNode.query_control = query_control
sys.argv[0] = "labctl"
runpy.run_module("labctl", run_name="__main__")
'''


def test_an_agent_whose_control_poll_thread_fails_ends_at_once_with_that_reason_and_its_robot_stopped(tmp_path):
    """An exception in the poll thread (not a ZError) ends the run at the next tick, exit 4, with
    the exception as the reason in the session, and the robot's last command a stop — not 30 s
    later as "supervisor unreachable"."""
    port = free_port()
    path, data = _profile(tmp_path, port, duration_s=40.0)
    data["agents"]["robots"] = ["R3"]
    path.write_text(yaml.safe_dump(data))
    endpoint = f"tcp/127.0.0.1:{port}"
    stats = tmp_path / "R3.json"
    procs = []
    try:
        supervisor = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / "sup"), "--no-keyboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
        )
        procs.append(supervisor)
        time.sleep(1.5)
        for r in data["robots"]:
            extra = ["--stats-out", str(stats)] if r["name"] == "R3" else []
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
                 "--connect", endpoint, "--no-scouting", "--pose", ",".join(str(v) for v in r["initial_pose"]), *extra],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
            ))
        robot = procs[-len(data["robots"]) + [r["name"] for r in data["robots"]].index("R3")]
        agent = subprocess.Popen(  # the thread fails on its 12th query (~6 s: some ticks moving first)
            [sys.executable, "-c", BROKEN_POLL, "11", "agent", str(path), "--robot", "R3",
             "--out", str(tmp_path / "agent"), "--duration", "60"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(agent)
        _, err = agent.communicate(timeout=120)
        robot.terminate()
        robot.wait(timeout=10)
    finally:
        stop_processes(procs)
    assert agent.returncode == 4, err[-2000:]
    s = read_session(_sessions(tmp_path / "agent")[0])
    assert s.meta["reason"] == "control poll thread failed: RuntimeError: injected poll failure", s.meta["reason"]
    ticks = s.meta["ticks_stats"]["ticks"]
    assert 0 < ticks < 20 / 0.005, ticks  # ended well before the 30 s supervisor timeout would have
    received = json.loads(stats.read_text())["received"]
    assert received and received[-1][4] is True, received[-3:]  # its last command: a stop
    assert any(not r[4] and r[2] != 0.0 for r in received)  # it had moved before
