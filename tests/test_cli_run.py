"""`labctl run` as a real child process: real time, virtual clock, signals, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from labctl.runlog import RunLog
from tests.conftest import profile_dict

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _only_session(root):
    folders = [p for p in root.iterdir() if (p / "session.json").is_file()]
    assert len(folders) == 1, folders
    return folders[0]


def _labctl(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, env=ENV, **kw)


def test_virtual_run_matches_sim_bit_for_bit(tmp_path):
    sim = _labctl("sim", "paper-exp1-adrc", "--duration", "2", "--out", str(tmp_path / "sim"), "-q")
    run = _labctl("run", "paper-exp1-adrc", "--virtual", "--duration", "2", "--out", str(tmp_path / "run"))
    assert sim.returncode == 0, sim.stderr
    assert run.returncode == 0, run.stderr
    a = RunLog.load_npz(_only_session(tmp_path / "sim") / "runlog.npz")
    b = RunLog.load_npz(_only_session(tmp_path / "run") / "runlog.npz")
    assert a.command.tobytes() == b.command.tobytes()


def test_sigterm_to_a_real_time_run_stops_and_exits_143(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "30", "--out", str(tmp_path),
         "--no-keyboard", "--no-realtime-priority"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        time.sleep(2.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    assert "SIGTERM" in err
    session = _only_session(tmp_path)
    summary = json.loads((session / "summary.json").read_text())
    assert summary["exit_code"] == 143
    assert json.loads((session / "session.json").read_text())["exit_code"] == 143
    log = RunLog.load_npz(session / "runlog.npz")
    assert 0.2 < log.t[-1] < 29.0
    assert np.all(np.isfinite(log.command))


@pytest.mark.parametrize(
    "mutate,expected",
    [
        (lambda d: d.setdefault("drivers", {}).update(pose_source={"driver": "teleport"}), "unknown pose source driver 'teleport'"),
        (lambda d: d.setdefault("drivers", {}).update(links=[{"robot": "R9", "driver": "sim"}]), "drivers.links[0].robot"),
        (lambda d: d.setdefault("drivers", {}).update(links=[{"robot": "R1", "driver": "sim", "baud": 9600}]), "drivers.links[0].baud"),
        (lambda d: d["robots"].append(dict(d["robots"][2])), "duplicate robot names"),
        (lambda d: d.update(safety={"stale_pose_s": 0.001}), "safety.stale_pose_s"),
        (lambda d: d.update(safety={"max_body_speed_mps": 0.5}), "safety.max_body_speed_mps"),
        (lambda d: d.update(safety={"min_distance_m": 0.3}), "safety.min_distance_m"),
        (lambda d: d.update(safety={"geofence": {"x": [-0.3, 0.3], "y": [-2, 2]}}), "geofence"),
        (lambda d: d.update(tick_s="fast"), "tick_s"),
    ],
    ids=["unknown-driver", "link-no-robot", "bad-driver-option", "duplicate-robot", "stale-below-tick",
         "jump-below-top-speed", "min-distance-above-d", "trajectory-outside-fence", "tick-not-number"],
)
def test_run_bad_profile_exits_2_before_anything_runs(tmp_path, mutate, expected):
    data = profile_dict("paper-exp1-adrc")
    mutate(data)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = _labctl("run", str(path), "--duration", "1", "--out", str(tmp_path / "out"), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert expected in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_check_and_schema():
    proc = _labctl("check", "paper-exp2-pi")
    assert proc.returncode == 0, proc.stderr
    assert "R3" in proc.stdout and "link R1: sim" in proc.stdout
    schema = json.loads(_labctl("profile", "schema").stdout)
    assert "robots" in schema["properties"]
