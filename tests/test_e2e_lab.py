"""End to end: the paper's experiment 1 through `labctl run` with hardware drivers on loopback.

Zenoh: three robot processes on the bus (their poses close the loop through the Zenoh pose
source). Every process is a real child process, cleaned up whatever happens.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
import yaml

from labctl.session.reader import read_session
from labctl.session.replay import verify
from tests.conftest import PROFILES, free_port, stop_processes

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


def _metric(summary, robot, signal, window):
    rm = next(r for r in summary["robots"] if r["robot"] == robot)
    return next(s for s in rm["signals"] if s["signal"] == signal)["rms"][window]


def test_experiment_1_over_zenoh_with_robot_processes(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = yaml.safe_load((PROFILES / "zenoh-lab-exp1-adrc.yaml").read_text())
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = [endpoint]
    data["duration_s"] = 12.0
    data["metrics"]["windows_s"] = [[0.0, 12.0], [5.0, 12.0]]
    profile_path = tmp_path / "zenoh.yaml"
    profile_path.write_text(yaml.safe_dump(data))
    robots = []
    daemon = None
    try:
        daemon = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(profile_path), "--out", str(tmp_path / "sessions"),
             "--no-keyboard"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        time.sleep(1.5)  # let the daemon bind its endpoint; robots retry anyway
        for r in data["robots"]:
            pose = ",".join(str(v) for v in r["initial_pose"])
            robots.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--connect", endpoint,
                 "--no-scouting", "--pose", pose, "--wheel-radius", "0.045", "--wheel-base", "0.25",
                 "--noise-m", "0.0005", "--noise-rad", "0.002"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
            ))
        out, err = daemon.communicate(timeout=90)
    finally:
        stop_processes(robots + ([daemon] if daemon is not None else []))
    assert daemon.returncode == 0, err
    folder = next(p for p in (tmp_path / "sessions").iterdir() if (p / "session.json").is_file())
    summary = json.loads((folder / "summary.json").read_text())
    ticks = summary["ticks"]
    print(err[-2000:])
    assert ticks["ticks"] + ticks["missed"] == 2400
    # the formation is held (behaviour, not figures: an idle machine gives ~0.005 m / 0.003 m /
    # 0.02 rad, at a load of ~20 missed ticks gave 0.06 rad; a lost formation gives metres and
    # radians): bounds several times the loaded figures
    assert _metric(summary, "R3", "position", "5-12s") < 0.1
    for follower in ("R2", "R1"):
        assert _metric(summary, follower, "distance", "5-12s") < 0.05
        assert _metric(summary, follower, "angle", "5-12s") < 0.3
    session = read_session(folder)
    assert verify(session).identical


def _socat_pair(tmp_path, name):
    host, robot = tmp_path / f"{name}-host", tmp_path / f"{name}-robot"
    proc = subprocess.Popen(
        ["socat", "-d", "-d", f"pty,raw,echo=0,link={host}", f"pty,raw,echo=0,link={robot}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 10
    while not (host.exists() and robot.exists()):
        assert time.monotonic() < deadline, "socat did not create the pty pair"
        time.sleep(0.05)
    return proc, host, robot


@pytest.mark.skipif(not __import__("shutil").which("socat"), reason="socat not installed")
def test_experiment_1_over_bluetooth_ptys_to_emulated_robots(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = yaml.safe_load((PROFILES / "lab-vicon-bluetooth-exp1-adrc.yaml").read_text())
    data["drivers"]["pose_source"] = {"driver": "zenoh", "listen": [endpoint], "multicast_scouting": False, "gossip_scouting": False}
    data["drivers"]["bodies"] = {}
    data["duration_s"] = 12.0
    data["metrics"]["windows_s"] = [[0.0, 12.0], [5.0, 12.0]]
    procs = []
    try:
        links = []
        for i, r in enumerate(data["robots"]):
            socat, host, robot_end = _socat_pair(tmp_path, r["name"])
            procs.append(socat)
            links.append({"robot": r["name"], "driver": "bluetooth", "port": str(host), "robot_id": i + 1})
            x, y, theta = r["initial_pose"]
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.bluetooth.emulator", "--port", str(robot_end), "--robot-id", str(i + 1),
                 "--name", r["name"], "--x", str(x), "--y", str(y), "--theta", str(theta),
                 "--zenoh-pose-key", f"labctl/lab/pose/{r['name']}", "--zenoh-connect", endpoint, "--pose-hz", "200"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
            ))
        data["drivers"]["links"] = links
        profile_path = tmp_path / "bt.yaml"
        profile_path.write_text(yaml.safe_dump(data))
        daemon = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(profile_path), "--out", str(tmp_path / "sessions"), "--no-keyboard"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(daemon)
        out, err = daemon.communicate(timeout=90)
    finally:
        stop_processes(list(reversed(procs)))
    assert daemon.returncode == 0, err
    folder = next(p for p in (tmp_path / "sessions").iterdir() if (p / "session.json").is_file())
    summary = json.loads((folder / "summary.json").read_text())
    print(err[-1500:])
    assert summary["ticks"]["ticks"] + summary["ticks"]["missed"] == 2400
    # behaviour, not figures: on a busy machine a starved pty or emulator trips links (robots stop)
    assert _metric(summary, "R3", "position", "5-12s") < 0.15
    for follower in ("R2", "R1"):
        assert _metric(summary, follower, "distance", "5-12s") < 0.1
        assert _metric(summary, follower, "angle", "5-12s") < 0.5
    assert verify(read_session(folder)).identical
