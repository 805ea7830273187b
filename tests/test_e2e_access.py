"""A Zenoh session without the lab's credentials cannot make any robot move or clear an e-stop.

The enforcing node is labctl's own session pool with the profile's access control installed
(as `labctl run` does in supervisor mode); the robot is a real robot process authenticating
as a device; the attacker has no credentials.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time

import orjson
import pytest
import yaml

from labctl.agents.access import install_supervisor_access
from labctl.profile import parse_profile
from tests.conftest import PROFILES, free_port

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "ROBOT_PW": "robot-secret", "SUP_PW": "sup-secret",
       "AGENT_PW": "agent-secret"}


def test_without_credentials_no_robot_moves_and_no_estop_clears(tmp_path, monkeypatch):
    import zenoh

    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions
    from labctl.drivers.zenoh_bus.session import pool_of

    for k in ("ROBOT_PW", "SUP_PW", "AGENT_PW"):
        monkeypatch.setenv(k, ENV[k])
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = yaml.safe_load((PROFILES / "zenoh-agents-exp1-adrc.yaml").read_text())
    data["agents"]["supervisor_bus"]["listen"] = [endpoint]
    data["agents"]["access_control"] = {
        "enabled": True, "lab": "lab",
        "users": {"supervisor": {"username": "supervisor", "password_env": "SUP_PW"},
                  "R1": {"username": "agent-r1", "password_env": "AGENT_PW"}},
        "devices": {"robot-R1": {"username": "robot-r1", "password_env": "ROBOT_PW"}},
    }
    profile = parse_profile(data)
    shared: dict = {}
    assert install_supervisor_access(profile, shared, tmp_path / "secrets")
    options = ZenohSessionOptions.model_validate({**profile.agents.supervisor_bus, "lab": "lab"})
    pool = pool_of(shared)
    session = asyncio.run(pool.acquire(options))
    poses: list[list[float]] = []
    sub = session.declare_subscriber("labctl/lab/pose/R1", lambda s: poses.append(orjson.loads(bytes(s.payload))))
    robot = subprocess.Popen(
        [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", "R1", "--mode", "client", "--connect", endpoint,
         "--no-scouting", "--pose", "0,0,0", "--user", "robot-r1", "--password-env", "ROBOT_PW", "--noise-m", "0",
         "--noise-rad", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    estops = pool.estop_watchers()
    try:
        deadline = time.monotonic() + 20
        while not poses and time.monotonic() < deadline:
            time.sleep(0.05)
        assert poses, "the authenticated robot never published a pose: " + (robot.stderr.read() if robot.poll() is not None else "")
        # no credentials: a client cannot even connect
        anon = zenoh.Config()
        for path, value in (("mode", "client"), ("connect/endpoints", [endpoint]), ("scouting/multicast/enabled", False),
                            ("scouting/gossip/enabled", False)):
            anon.insert_json5(path, json.dumps(value))
        with pytest.raises(zenoh.ZError):
            zenoh.open(anon)
        # a peer without credentials opens but reaches nobody: its commands never move the robot
        peer = zenoh.Config()
        for path, value in (("mode", "peer"), ("connect/endpoints", [endpoint]), ("listen/endpoints", []),
                            ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
            peer.insert_json5(path, json.dumps(value))
        attacker = zenoh.open(peer)
        try:
            for seq in range(100):
                cmd = {"seq": seq, "tick": seq, "t": 0.0, "v": 0.5, "omega": 0.0, "wheel_right": 11.1,
                       "wheel_left": 11.1, "stop": False}
                attacker.put("labctl/lab/robot/R1/cmd", orjson.dumps(cmd))
                attacker.put("labctl/lab/estop", orjson.dumps({"active": False, "reason": "attacker", "by": "x"}))
                time.sleep(0.005)
        finally:
            attacker.close()
        cleared = [s for w in estops for s in w.poll()]
        time.sleep(0.3)
        start = poses[-1]
        assert abs(start["x"]) < 1e-6 and abs(start["y"]) < 1e-6, "the robot moved on an unauthenticated command"
        assert not cleared, "an unauthenticated session reached the e-stop key"
        # the CLI e-stop tool without credentials fails too
        tool = subprocess.run(
            [sys.executable, "-m", "labctl.drivers.zenoh_bus.estop", "off", "--mode", "client", "--connect", endpoint,
             "--no-scouting"],
            capture_output=True, text=True, timeout=60, env=ENV,
        )
        assert tool.returncode != 0
        assert not [s for w in estops for s in w.poll()]
        # positive control: the supervisor's own commands do move it
        seq, deadline = 100, time.monotonic() + 20  # until it has moved (a busy machine may take longer)
        while poses[-1]["x"] <= 0.05 and time.monotonic() < deadline:
            cmd = {"seq": seq, "tick": seq, "t": 0.0, "v": 0.3, "omega": 0.0, "wheel_right": 6.7, "wheel_left": 6.7, "stop": False}
            session.put("labctl/lab/robot/R1/cmd", orjson.dumps(cmd))
            seq += 1
            time.sleep(0.005)
        assert poses[-1]["x"] > 0.05
    finally:
        robot.terminate()
        try:
            robot.wait(timeout=10)
        except subprocess.TimeoutExpired:
            robot.kill()
            robot.wait()
        sub.undeclare()
        asyncio.run(pool.release(options))
