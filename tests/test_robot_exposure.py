"""The robot process exposes nothing by default (drivers/zenoh_bus/robot.py): no scouting unless
``--scouting`` (warned), no ``--listen`` beyond loopback without mutual TLS unless
``--insecure-listen`` (warned). Real robot processes on loopback; their sockets read from /proc."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from labctl.drivers.zenoh_bus.robot import exposure_warnings, parse_args
from tests.conftest import free_port, stop_processes

ROBOT = [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", "R1", "--pose", "0,0,0"]
MTLS = "tls/0.0.0.0:7461#root_ca_certificate_file=/ca.pem;listen_certificate_file=/c.pem;listen_private_key_file=/k.pem;enable_mtls=true"


def test_listen_beyond_loopback_is_refused_unless_mutual_tls_or_accepted(capsys):
    for endpoint in ("tcp/0.0.0.0:0", "tcp/192.168.1.5:7460", "tls/0.0.0.0:7461", "udp/[::]:7460"):
        with pytest.raises(SystemExit) as exit_info:
            parse_args(["--robot", "R1", "--listen", endpoint])
        assert exit_info.value.code == 2 and f"--listen {endpoint!r} listens on" in capsys.readouterr().err
    assert parse_args(["--robot", "R1", "--listen", "tcp/127.0.0.1:0"]).listen == ["tcp/127.0.0.1:0"]
    assert exposure_warnings(parse_args(["--robot", "R1", "--listen", MTLS])) == []
    accepted = parse_args(["--robot", "R1", "--listen", "tcp/0.0.0.0:0", "--insecure-listen"])
    assert [w.split(":")[0] for w in exposure_warnings(accepted)] == ["--insecure-listen"]
    scouting = parse_args(["--robot", "R1", "--scouting"])
    assert scouting.scouting and exposure_warnings(scouting)[0].startswith("--scouting")
    for argv in (["--robot", "R1"], ["--robot", "R1", "--scouting", "--no-scouting", "--connect", "tcp/127.0.0.1:1"]):
        with pytest.raises(SystemExit):
            parse_args(argv)
    assert not parse_args(["--robot", "R1", "--connect", "tcp/127.0.0.1:1", "--no-scouting"]).scouting  # older command lines


def _udp_ports(pid: int) -> set[int]:
    """Local UDP ports of the process's sockets (its fds' inodes in /proc/net/udp and udp6)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[9] in inodes:
                    ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def test_the_readme_robot_command_binds_no_scouting_socket_and_a_wide_listen_never_starts():
    from labctl.drivers.zenoh_bus.session import open_session

    port = free_port()
    router = open_session("router", [f"tcp/127.0.0.1:{port}"], [], False, False)
    robot = subprocess.Popen([*ROBOT, "--connect", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert robot.stdout.readline().strip() == "ready R1"
        time.sleep(0.5)
        assert 7446 not in _udp_ports(robot.pid) and _udp_ports(robot.pid) == set()  # before: 224.0.0.224:7446 and a UDP port
    finally:
        stop_processes([robot])
        robot.stdout.close()
        robot.stderr.close()
        router.close()
    wide = subprocess.run([*ROBOT, "--listen", "tcp/0.0.0.0:0", "--no-scouting"], capture_output=True, text=True, timeout=60)
    assert wide.returncode == 2 and "ready" not in wide.stdout and "listens on every IPv4 interface" in wide.stderr
