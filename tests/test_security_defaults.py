"""Safe defaults on a shared lab network (issue 11, point 1).

The shipped Zenoh profiles, run by ``labctl run`` / ``labctl agent`` as real child processes,
listen on loopback only: read from the kernel (/proc/net/{tcp,udp}{,6} joined with the
sockets in /proc/<pid>/fd of the process tree) while the run sits in pre-flight, then SIGTERM.
A profile listening beyond loopback without authentication is refused (exit 2, naming the
endpoint, the field and the fix, before any socket is bound); ``insecure: true`` runs it,
warns and records it in the session. ``--rerun serve`` binds loopback by default and refuses
0.0.0.0 without ``--insecure-rerun``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from labctl.drivers.zenoh_bus.options import DEFAULT_PORT, SESSION_POOL_KEY, ZenohSessionOptions
from labctl.profile import parse_profile
from labctl.security import endpoint_scope, host_scope, listener_problems, listeners, review, unenforced
from tests.conftest import PROFILES, free_port, load, profile_dict, stop_processes

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
ZENOH_PROFILES = sorted(p.stem for p in PROFILES.glob("*.yaml") if "driver: zenoh" in p.read_text())
BIND_WAIT_S = 40.0  # generous: a busy machine imports zenoh and numpy slowly


# ---- the kernel's view of a process tree's sockets ------------------------------------------------

def _tree(pid: int) -> set[int]:
    """pid and its descendants (from /proc/<n>/stat)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        todo.extend(children.get(p, []))
    return out


def _inodes(pids: set[int]) -> set[int]:
    found = set()
    for pid in pids:
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                found.add(int(target[8:-1]))
    return found


def _address(hex_addr: str) -> tuple[str, int]:
    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    # /proc/net prints each 32-bit word in host (little-endian) order
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(raw)), int(port, 16)


def bound_sockets(pid: int, states: dict[str, str]) -> list[tuple[str, str, int, str]]:
    """(protocol, local address, port, state) of the tree's sockets in ``states`` (per protocol:
    kernel state code; TCP 0A = LISTEN, 01 = ESTABLISHED; UDP 07 = bound, unconnected)."""
    inodes = _inodes(_tree(pid))
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            state, inode = cols[3], int(cols[9])
            if inode in inodes and state in states.get(proto.rstrip("6"), ""):
                host, port = _address(cols[1])
                out.append((proto, host, port, state))
    return out


def listening(pid: int) -> list[tuple[str, str, int, str]]:
    """Every socket of the tree that accepts traffic: TCP LISTEN and bound unconnected UDP."""
    return bound_sockets(pid, {"tcp": "0A", "udp": "07"})


def _loopback(host: str) -> bool:
    ip = ipaddress.ip_address(host)
    return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)


def _ss() -> str:
    if shutil.which("ss") is None:
        return "(ss not installed)"
    return subprocess.run(["ss", "-ltnup"], capture_output=True, text=True, timeout=10).stdout


def wait_until(check, proc: subprocess.Popen, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"{what}: the process exited ({proc.returncode}) first:\n{proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail(f"{what}: not within {timeout_s:g} s\n{_ss()}")


def _tcp_listening_on(pid: int, port: int):
    return [s for s in listening(pid) if s[0].startswith("tcp") and s[2] == port]


def _start(args: list[str], tmp_path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "labctl", *args, "--out", str(tmp_path / "sessions")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)


def _terminate(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    return proc.returncode, err


def _sessions(root: Path) -> list[dict]:
    return [json.loads((p / "session.json").read_text()) for p in sorted(root.glob("*/")) if (p / "session.json").is_file()]


def _shipped_on(name: str, port: int, tmp_path: Path) -> Path:
    """The shipped profile, byte for byte, but for its port (tests never use a fixed port)."""
    text = (PROFILES / f"{name}.yaml").read_text()
    assert f":{DEFAULT_PORT}" in text
    path = tmp_path / f"{name}.yaml"
    path.write_text(text.replace(f":{DEFAULT_PORT}", f":{port}"))
    return path


def _write(data: dict, tmp_path: Path, name: str = "profile.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


# ---- the pure check ---------------------------------------------------------------------------

@pytest.mark.parametrize("endpoint, beyond", [
    ("tcp/127.0.0.1:7460", None), ("tcp/127.8.9.10:1", None), ("tcp/[::1]:7460", None), ("tcp/localhost:7460", None),
    ("tcp/[::ffff:127.0.0.1]:1", None), ("unixsock-stream//tmp/lab.sock", None), ("udp/127.0.0.1:7460", None),
    ("tcp/0.0.0.0:7460", "every IPv4 interface"), ("tcp/[::]:7460", "every interface, IPv4 and IPv6"),
    ("tls/0.0.0.0:7460", "every IPv4 interface"), ("tcp/10.0.0.5:7460", "the network address 10.0.0.5"),
    ("tcp/lab-pc.local:7460", "host name 'lab-pc.local'"), ("tcp/127.0.0.1:7460#iface=eth0", "interface eth0"),
    ("serial//dev/ttyUSB0", "protocol 'serial'"), ("quic/192.168.1.2:7460?x=1", "the network address 192.168.1.2"),
])
def test_endpoint_scope(endpoint, beyond):
    got = endpoint_scope(endpoint)
    assert (got is None) if beyond is None else (got is not None and got.startswith(beyond)), got


def test_shipped_profiles_listen_on_loopback_at_labctls_own_port():
    assert ZENOH_PROFILES == ["zenoh-agents-exp1-adrc", "zenoh-lab-exp1-adrc"]
    for name in [p.stem for p in PROFILES.glob("*.yaml")]:
        profile = load(name)
        assert not profile.insecure, name
        for role in ("run", "agent"):
            found = listeners(profile, role)
            assert all(l.beyond is None for l in found), (name, role, found)
            assert listener_problems(profile, role) == [], (name, role)
            assert all(l.endpoint == f"tcp/127.0.0.1:{DEFAULT_PORT}" for l in found), (name, role, found)
        assert "7447" not in (PROFILES / f"{name}.yaml").read_text(), "7447 is zenohd's / rmw_zenohd's default port"
    assert not ZenohSessionOptions().multicast_scouting and not ZenohSessionOptions().gossip_scouting
    assert ZenohSessionOptions().listen == ()


def _exposed(name: str, endpoint: str = "tcp/0.0.0.0:7460", **top) -> dict:
    data = profile_dict(name)
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = [endpoint]
    if "supervisor_bus" in data.get("agents", {}):
        data["agents"]["supervisor_bus"]["listen"] = [endpoint]
    data.update(top)
    return data


def test_problems_name_the_endpoint_the_fields_and_the_fix():
    (problem,) = listener_problems(parse_profile(_exposed("zenoh-agents-exp1-adrc")))
    for fragment in ("'tcp/0.0.0.0:7460'", "drivers.pose_source.listen[0]", "agents.supervisor_bus.listen[0]",
                     "every IPv4 interface", "no authentication", "tcp/127.0.0.1", "agents.access_control",
                     "insecure: true"):
        assert fragment in problem, (fragment, problem)
    data = profile_dict("zenoh-lab-exp1-adrc")
    data["drivers"]["pose_source"]["multicast_scouting"] = True
    (problem,) = listener_problems(parse_profile(data))
    assert "drivers.pose_source.multicast_scouting" in problem and "multicast_scouting: false" in problem
    data = profile_dict("zenoh-agents-exp1-adrc")
    data["agents"]["bus"] = {"mode": "peer", "listen": ["tcp/[::]:7460"]}
    assert listener_problems(parse_profile(data), "run") == []
    (problem,) = listener_problems(parse_profile(data), "agent")
    assert "agents.bus.listen[0]" in problem and "mode client" in problem


def test_connect_endpoints_may_point_anywhere():
    data = profile_dict("zenoh-lab-exp1-adrc")
    for key in ("pose_source", "default_link"):
        data["drivers"][key] = {"driver": "zenoh", "mode": "client", "connect": ["tcp/10.0.0.5:7460"]}
    assert listeners(parse_profile(data)) == [] and listener_problems(parse_profile(data)) == []


def test_access_control_authenticates_a_listener_beyond_loopback_and_must_really_be_installed():
    data = _exposed("zenoh-agents-exp1-adrc")
    data["agents"]["access_control"] = {
        "enabled": True, "lab": "lab",
        "users": {"supervisor": {"username": "supervisor", "password_env": "SUP_PW"},
                  **{r: {"username": f"agent-{r.lower()}", "password_env": "AGENT_PW"} for r in ("R1", "R2", "R3")}},
    }
    profile = parse_profile(data)
    assert listener_problems(profile, "run") == []
    exposure = review(profile, "run")
    assert exposure.refusal() is None and exposure.record()["listeners"][0]["authentication"]

    class Pool:
        overlay: dict = {}

    refusal = unenforced(exposure, {SESSION_POOL_KEY: Pool()})
    assert refusal is not None and "tcp/0.0.0.0:7460" in refusal
    Pool.overlay = {"transport/auth": {"usrpwd": {"dictionary_file": "/proc/self/fd/9"}}}
    assert unenforced(exposure, {SESSION_POOL_KEY: Pool()}) is None
    data["agents"]["access_control"]["enabled"] = False
    assert listener_problems(parse_profile(data), "run")


def test_rerun_serve_defaults_to_loopback():
    from labctl.session.playback import parse_target
    from labctl.security import rerun_problem

    assert parse_target("serve").host == "127.0.0.1" and parse_target("serve::9000").host == "127.0.0.1"
    assert rerun_problem(parse_target("serve")) is None and rerun_problem(parse_target("serve:[::1]:9000")) is None
    problem = rerun_problem(parse_target("serve:0.0.0.0:9000"))
    assert "serve:0.0.0.0:9000" in problem and "no authentication" in problem and "--insecure-rerun" in problem
    assert host_scope("::") is not None and host_scope("lab-pc") is not None


# ---- labctl run / agent as real child processes ------------------------------------------------

@pytest.mark.parametrize("name", ZENOH_PROFILES)
def test_labctl_run_of_a_shipped_zenoh_profile_listens_on_loopback_only(name, tmp_path):
    port = free_port()
    path = _shipped_on(name, port, tmp_path)
    procs = [_start(["run", str(path), "--no-keyboard"], tmp_path)]
    try:
        run = procs[0]
        wait_until(lambda: _tcp_listening_on(run.pid, port), run, BIND_WAIT_S, f"labctl run {name} listening on {port}")
        agent = None
        if name == "zenoh-agents-exp1-adrc":  # an agent connects to the supervisor; it listens nowhere
            agent = _start(["agent", str(path), "--robot", "R3"], tmp_path)
            procs.append(agent)
            wait_until(lambda: bound_sockets(agent.pid, {"tcp": "01"}), agent, BIND_WAIT_S,
                       "labctl agent connected to the supervisor")
        time.sleep(1.0)  # anything opened late (scouting, a second session) is there by now
        seen = listening(run.pid)
        assert seen and all(_loopback(host) for _, host, _, _ in seen), (seen, _ss())
        assert port in {p for _, _, p, _ in seen}
        if agent is not None:
            assert listening(agent.pid) == [], (listening(agent.pid), _ss())
        for proc in reversed(procs):
            code, err = _terminate(proc)
            assert code in (130, 143), err  # an agent waiting for the start exits 130 on SIGTERM
            assert "WARNING" not in err and "insecure" not in err
    finally:
        stop_processes(procs)
    for meta in _sessions(tmp_path / "sessions"):
        assert meta["security"]["insecure"] is False and meta["security"]["unauthenticated_beyond_loopback"] == []


@pytest.mark.parametrize("command", ["run", "agent"])
def test_listening_beyond_loopback_without_authentication_is_refused(command, tmp_path):
    port = free_port()
    data = _exposed("zenoh-agents-exp1-adrc", f"tcp/0.0.0.0:{port}")
    if command == "agent":
        data["agents"]["bus"] = {"mode": "peer", "listen": [f"tcp/0.0.0.0:{port}"]}
    path = _write(data, tmp_path)
    args = ["run", str(path), "--no-keyboard"] if command == "run" else ["agent", str(path), "--robot", "R1"]
    t0 = time.monotonic()
    proc = _start(args, tmp_path)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        stop_processes([proc])
    assert proc.returncode == 2, err
    flat = " ".join(err.split())
    field = "drivers.pose_source.listen[0]" if command == "run" else "agents.bus.listen[0]"
    for fragment in ("refusing to start", f"'tcp/0.0.0.0:{port}'", field, "no authentication", "fix:", "insecure: true"):
        assert fragment in flat, (fragment, err)
    assert "Traceback" not in err and time.monotonic() - t0 < 60
    assert not (tmp_path / "sessions").exists()  # refused at load: no session, nothing ever bound
    with socket.socket() as s:
        s.bind(("0.0.0.0", port))


def test_insecure_true_runs_warns_at_every_start_and_is_recorded(tmp_path):
    port = free_port()
    data = _exposed("zenoh-lab-exp1-adrc", f"tcp/0.0.0.0:{port}", insecure=True)
    data["drivers"]["preflight_timeout_s"] = 60.0
    path = _write(data, tmp_path)
    for _ in range(2):  # every start
        proc = _start(["run", str(path), "--no-keyboard"], tmp_path)
        try:
            seen = wait_until(lambda: _tcp_listening_on(proc.pid, port), proc, BIND_WAIT_S, "insecure run listening")
            assert [host for _, host, _, _ in seen] == ["0.0.0.0"]  # as the profile asked
            code, err = _terminate(proc)
        finally:
            stop_processes([proc])
        assert code == 143, err
        flat = " ".join(err.split())
        assert "WARNING: insecure: true" in flat and f"'tcp/0.0.0.0:{port}'" in flat and "no authentication" in flat
    metas = _sessions(tmp_path / "sessions")
    assert len(metas) == 2
    for meta in metas:
        sec = meta["security"]
        assert meta["status"] == "interrupted" and sec["insecure"] is True
        assert any(f"tcp/0.0.0.0:{port}" in p for p in sec["unauthenticated_beyond_loopback"])
        assert sec["listeners"][0]["loopback"] is False and sec["listeners"][0]["authentication"] is None


def test_insecure_true_agent_warns_and_records(tmp_path):
    port = free_port()
    data = profile_dict("zenoh-agents-exp1-adrc")
    data.update(insecure=True, duration_s=0.5)
    data["agents"].update(bus={"mode": "peer", "listen": [f"tcp/0.0.0.0:{port}"]}, wait_for_start=False,
                          drivers={"pose_source": {"driver": "sim"}, "default_link": {"driver": "sim"}})
    path = _write(data, tmp_path)
    proc = _start(["agent", str(path), "--robot", "R3"], tmp_path)
    try:
        _, err = proc.communicate(timeout=90)
    finally:
        stop_processes([proc])
    assert "WARNING: insecure: true" in " ".join(err.split()), err
    (meta,) = _sessions(tmp_path / "sessions")
    assert meta["kind"] == "agent" and meta["security"]["insecure"] is True
    assert any(f"tcp/0.0.0.0:{port}" in p for p in meta["security"]["unauthenticated_beyond_loopback"])


def test_rerun_serve_beyond_loopback_is_refused_without_the_flag(tmp_path):
    port = free_port()
    base = ["run", "paper-exp1-adrc", "--virtual", "--duration", "0.2", "--no-keyboard"]
    proc = _start([*base, "--rerun", f"serve:0.0.0.0:{port}"], tmp_path)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    flat = " ".join(err.split())
    assert f"--rerun serve:0.0.0.0:{port}" in flat and "no authentication" in flat and "--insecure-rerun" in flat
    assert not (tmp_path / "sessions").exists()
    proc = _start([*base, "--rerun", f"serve:0.0.0.0:{port}", "--insecure-rerun"], tmp_path)
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        stop_processes([proc])
    assert proc.returncode == 0, err
    assert "WARNING: --insecure-rerun" in " ".join(err.split())
    (meta,) = _sessions(tmp_path / "sessions")
    assert meta["security"]["rerun"]["insecure_rerun"] is True and f"0.0.0.0:{port}" in meta["security"]["rerun"]["problem"]


def test_rerun_serve_listens_on_loopback_by_default(tmp_path):
    port = free_port()
    proc = _start(["run", "paper-exp1-adrc", "--duration", "60", "--no-keyboard", "--rerun", f"serve::{port}"], tmp_path)
    try:
        wait_until(lambda: _tcp_listening_on(proc.pid, port), proc, BIND_WAIT_S, "rerun gRPC server listening")
        time.sleep(0.5)
        seen = listening(proc.pid)
        assert all(_loopback(host) for _, host, _, _ in seen), (seen, _ss())
        code, err = _terminate(proc)
    finally:
        stop_processes([proc])
    assert code == 143, err
