"""The agents experiment with the least-privilege policy on, end to end with real processes, and
what a killed supervisor leaves behind.

1. ``labctl run`` (supervisor, the enforcing node), three ``labctl agent`` processes and three
   robot processes, all authenticating with their own credentials (from the environment), run
   experiment 1 to completion; the same run without access control is the control. The
   supervisor-recorded metrics of the two runs agree within a tolerance (not bit for bit: both
   are real-time runs of seven processes on a shared machine, so tick phases, scheduling and the
   first pose each agent sees differ between any two runs, policy or not).
2. A supervisor SIGKILLed mid-run leaves no credentials anywhere in its temp folder (they live
   in a memfd), and the next start leaves none either.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import yaml

from labctl.metrics import profile_metrics
from labctl.session.reader import read_session
from tests.conftest import PROFILES, free_port, stop_processes

PASSWORDS = {"SUP_PW": "sup-secret-1", "OP_PW": "op-secret-1",
             **{f"AGENT_{r}_PW": f"agent-{r}-secret" for r in ("R1", "R2", "R3")},
             **{f"ROBOT_{r}_PW": f"robot-{r}-secret" for r in ("R1", "R2", "R3")}}
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", **PASSWORDS}
DURATION_S = 10.0
WINDOW = (3.0, 9.0)


def access_section() -> dict:
    return {
        "enabled": True, "lab": "lab",
        "users": {"supervisor": {"username": "supervisor", "password_env": "SUP_PW"},
                  **{r: {"username": f"agent-{r.lower()}", "password_env": f"AGENT_{r}_PW"} for r in ("R1", "R2", "R3")}},
        "devices": {f"robot-{r}": {"username": f"robot-{r.lower()}", "password_env": f"ROBOT_{r}_PW", "robot": r}
                    for r in ("R1", "R2", "R3")},
        "operators": {"console": {"username": "operator", "password_env": "OP_PW"}},
    }


def agents_profile(tmp_path, port: int, access: bool, duration_s: float = DURATION_S):
    data = yaml.safe_load((PROFILES / "zenoh-agents-exp1-adrc.yaml").read_text())
    listen, connect = [f"tcp/127.0.0.1:{port}"], [f"tcp/127.0.0.1:{port}"]
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = listen
        data["agents"]["drivers"][key]["connect"] = connect
    data["agents"]["supervisor_bus"]["listen"] = listen
    data["agents"]["bus"]["connect"] = connect
    data["agents"].pop("access_control", None)
    if access:
        data["agents"]["access_control"] = access_section()
    data.pop("insecure", None)
    data["duration_s"] = duration_s
    data["metrics"]["windows_s"] = [list(WINDOW)]
    path = tmp_path / f"agents-{'acl' if access else 'open'}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, data


def _sessions(root):
    return [p for p in root.iterdir() if (p / "session.json").is_file()] if root.exists() else []


def start_lab(tmp_path, path, data, port: int, access: bool, env=ENV, tag: str = ""):
    """The supervisor, three robot processes and three agents; returns (supervisor, procs)."""
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = []
    supervisor = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / f"sup{tag}"), "--no-keyboard"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    procs.append(supervisor)
    time.sleep(1.5)
    for r in data["robots"]:
        name = r["name"]
        pose = ",".join(str(v) for v in r["initial_pose"])
        auth = ["--user", f"robot-{name.lower()}", "--password-env", f"ROBOT_{name}_PW"] if access else []
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", name, "--mode", "client",
             "--connect", endpoint, "--no-scouting", "--pose", pose, "--noise-m", "0", "--noise-rad", "0", *auth],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        ))
    for name in ("R3", "R2", "R1"):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "labctl", "agent", str(path), "--robot", name,
             "--out", str(tmp_path / f"agent{tag}-{name}")],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
        ))
    return supervisor, procs


def run_experiment(tmp_path, access: bool):
    port = free_port()
    path, data = agents_profile(tmp_path, port, access)
    tag = "-acl" if access else "-open"
    supervisor, procs = start_lab(tmp_path, path, data, port, access, tag=tag)
    try:
        _, err = supervisor.communicate(timeout=120)
        agents = procs[-3:]
        codes = [a.wait(timeout=30) for a in agents]
    finally:
        stop_processes(procs)
    assert supervisor.returncode == 0, err[-3000:]
    assert codes == [0, 0, 0], [a.stderr.read()[-2000:] for a in procs[-3:]]
    sup = read_session(_sessions(tmp_path / f"sup{tag}")[0])
    metrics = {m.robot: m for m in profile_metrics(sup.to_runlog(), sup.profile)}
    w = f"{WINDOW[0]:g}-{WINDOW[1]:g}s"
    figures = {"R3 position": metrics["R3"].signals[0].rms[w]}
    for f in ("R2", "R1"):
        figures[f"{f} distance"] = metrics[f].signals[0].rms[w]
        figures[f"{f} angle"] = metrics[f].signals[1].rms[w]
    ticks = [t for t in sup.ticks]
    return figures, err, len(ticks)


def test_agents_experiment_with_the_policy_on_gives_the_metrics_of_the_open_run(tmp_path):
    acl, acl_err, acl_ticks = run_experiment(tmp_path, access=True)
    assert "access control: on" in acl_err
    assert "agent_lost" not in acl_err, acl_err[-3000:]
    open_, _, open_ticks = run_experiment(tmp_path, access=False)
    print(f"\nRMS {WINDOW[0]:g}-{WINDOW[1]:g} s        policy on   open")
    for name in acl:
        print(f"  {name:<14} {acl[name]:10.5f} {open_[name]:10.5f}  [m or rad]")
    print(f"  supervisor ticks {acl_ticks} / {open_ticks}")
    # both held the formation (an idle machine gives ~0.01 m / 0.005 m / 0.02 rad), and agree:
    # a run-to-run spread of real-time runs, not a policy effect, which would be a formation
    # that never started (0 commands) or robots held by lost leaders (far beyond these bounds)
    for figures in (acl, open_):
        assert figures["R3 position"] < 0.15 and figures["R2 distance"] < 0.1 and figures["R1 angle"] < 0.5
    for name in acl:
        # angles: two real-time runs of the same setting gave 0.0002 and 0.040 rad (quiet machine)
        tolerance = 0.5 * max(acl[name], open_[name]) + (0.005 if "angle" not in name else 0.05)
        assert abs(acl[name] - open_[name]) <= tolerance, (name, acl[name], open_[name])


def _open_files(pid: int) -> list[str]:
    """What a process's file descriptors point at (an fd closed while listing is skipped)."""
    found = []
    for n in os.listdir(f"/proc/{pid}/fd"):
        try:
            found.append(os.readlink(f"/proc/{pid}/fd/{n}"))
        except FileNotFoundError:
            continue
    return found


def _readable_secrets(root) -> list[str]:
    """Files under ``root`` that hold any of the passwords."""
    found = []
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            try:
                with open(p, "rb") as fh:
                    text = fh.read()
            except OSError:
                continue
            if any(pw.encode() in text for pw in PASSWORDS.values()):
                found.append(p)
    return found


def test_a_sigkilled_supervisor_leaves_no_credentials_behind(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**ENV, "TMPDIR": str(tmp), "XDG_RUNTIME_DIR": str(tmp)}
    port = free_port()
    path, _ = agents_profile(tmp_path, port, access=True, duration_s=30.0)
    out = tmp_path / "sessions"
    procs = []
    try:
        for attempt in range(2):  # a start, SIGKILL; the next start, SIGKILL
            sup = subprocess.Popen(
                [sys.executable, "-m", "labctl", "run", str(path), "--out", str(out), "--no-keyboard"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
            )
            procs.append(sup)
            deadline = time.monotonic() + 30
            line = ""
            while time.monotonic() < deadline and "access control: on" not in line:
                line = sup.stderr.readline()
                if not line and sup.poll() is not None:
                    break
            assert "access control: on" in line, f"the supervisor did not start (exit {sup.poll()})"
            # while it runs: the dictionary is no file (a memfd of the process), nothing in TMPDIR
            fds = _open_files(sup.pid)
            assert any(fd.startswith("/memfd:labctl-zenoh-users") for fd in fds), fds
            assert _readable_secrets(tmp) == [] and _readable_secrets(out) == []
            sup.send_signal(signal.SIGKILL)
            sup.wait(timeout=10)
            assert _readable_secrets(tmp) == [] and _readable_secrets(out) == []
            assert not [p for p in tmp.iterdir() if p.name.startswith("labctl-zenoh-auth-")]
    finally:
        stop_processes(procs)


def test_a_central_zenoh_run_with_the_policy_on_commands_authenticated_robots(tmp_path):
    """`labctl run` of the Zenoh lab (the daemon is the enforcing node) with three robot
    processes on their device credentials: the run completes and the formation is held."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = yaml.safe_load((PROFILES / "zenoh-lab-exp1-adrc.yaml").read_text())
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = [endpoint]
    data.setdefault("agents", {})["access_control"] = access_section()
    data["duration_s"] = DURATION_S
    data["metrics"]["windows_s"] = [list(WINDOW)]
    path = tmp_path / "central-acl.yaml"
    path.write_text(yaml.safe_dump(data))
    procs = []
    try:
        daemon = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / "run"), "--no-keyboard"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(daemon)
        time.sleep(1.5)
        for r in data["robots"]:
            name = r["name"]
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", name, "--mode", "client",
                 "--connect", endpoint, "--no-scouting", "--pose", ",".join(str(v) for v in r["initial_pose"]),
                 "--user", f"robot-{name.lower()}", "--password-env", f"ROBOT_{name}_PW"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
            ))
        _, err = daemon.communicate(timeout=120)
    finally:
        stop_processes(procs)
    assert daemon.returncode == 0, err[-3000:]
    assert "access control: on" in err
    run = read_session(_sessions(tmp_path / "run")[0])
    metrics = {m.robot: m for m in profile_metrics(run.to_runlog(), run.profile)}
    w = f"{WINDOW[0]:g}-{WINDOW[1]:g}s"
    pos = metrics["R3"].signals[0].rms[w]
    dist = [metrics[f].signals[0].rms[w] for f in ("R2", "R1")]
    print(f"central run, policy on: RMS {w}: R3 position {pos:.5f} m, distances {dist}")
    assert pos < 0.15 and max(dist) < 0.1
