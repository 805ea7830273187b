"""Hosts as Linux network namespaces: a hub namespace with a bridge, each host joined to it by
its own veth pair, every address inside the namespaces (``10.213.<net>.0/24``), nothing in the
namespace this runs in (its interfaces, addresses and routes are never touched).

    with NetnsLab(["sup", "robots", "h1"]) as lab:   # the first host is the hub's own end
        lab.popen("h1", [sys.executable, "-m", "labctl", "agent", ...])
        lab.link("h1", up=False)                       # cut h1 off; lab.link("h1", up=True) heals

The hub namespace holds the bridge ``br0`` at ``10.213.<net>.1``; host ``i`` (from 0) gets
``10.213.<net>.(10 + i)`` on its veth, whose other end is a port of the bridge. A link cut is
``ip link set <port> down`` on the hub's end: the host keeps its address, its sockets stall as on
a pulled cable (no reset). Needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN) and ``ip`` (iproute2).
Cleanup kills what still runs in the namespaces (SIGCONT first: a frozen process cannot die)
and deletes them (their veths go with them), also after a failure; namespaces left by a process that died are removed at the next start.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Self

from labctl.errors import LabctlError

log = logging.getLogger(__name__)

PREFIX = "labctl-ns"
"""Every namespace made here is named ``<PREFIX><pid>-<host>``."""
NET = "10.213"
IP_TIMEOUT_S = 30.0
"""Deadline of one `ip` call [s]: changing a link waits for the kernel's rtnl lock, which a namespace
being torn down (the previous test's) can hold for seconds (10 s was seen in CI)."""


class NetnsUnavailable(LabctlError):
    """Network namespaces cannot be made here (not root, no iproute2, no CAP_NET_ADMIN)."""


def unavailable_reason() -> str | None:
    """Why namespaces cannot be used on this machine, None when they can (tries one)."""
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN, CAP_SYS_ADMIN)"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2) on PATH"
    name = f"{PREFIX}{os.getpid()}-probe"
    made = subprocess.run(["ip", "netns", "add", name], check=False, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    if made.returncode != 0:
        return f"'ip netns add' failed: {made.stderr.strip() or made.returncode}"
    subprocess.run(["ip", "netns", "del", name], check=False, capture_output=True, timeout=IP_TIMEOUT_S)
    return None


def _ip(*args: str) -> str:
    try:
        done = subprocess.run(["ip", *args], check=False, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise NetnsUnavailable(f"ip {' '.join(args)}: no answer within {IP_TIMEOUT_S:g} s") from None
    if done.returncode != 0:
        raise NetnsUnavailable(f"ip {' '.join(args)}: {done.stderr.strip() or f'exit {done.returncode}'}")
    return done.stdout


def _pids_in(ns: str) -> list[int]:
    """The pids in ``ns`` ([] when ``ip`` fails or does not answer in time)."""
    try:
        done = subprocess.run(["ip", "netns", "pids", ns], check=False, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return []
    return [int(p) for p in done.stdout.split()] if done.returncode == 0 else []


def remove_namespace(ns: str) -> None:
    """Kill whatever still runs in ``ns`` and delete it (its veth ends go with it)."""
    for pid in _pids_in(ns):
        try:
            os.kill(pid, signal.SIGCONT)
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        subprocess.run(["ip", "netns", "del", ns], check=False, capture_output=True, timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        log.warning("netns: 'ip netns del %s' did not answer within %g s; left for remove_stale()", ns, IP_TIMEOUT_S)


def remove_stale() -> list[str]:
    """Delete namespaces of this module whose creating process is gone; returns their names."""
    stale = []
    for line in _ip("netns", "list").splitlines():
        name = line.split()[0] if line.strip() else ""
        m = re.fullmatch(rf"{PREFIX}(\d+)-.+", name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            remove_namespace(name)
            stale.append(name)
    return stale


class NetnsLab:
    """Hosts as namespaces joined by a bridge in the first one (the hub); see the module docstring."""

    def __init__(self, hosts: list[str], net: int = 0) -> None:
        if len(hosts) < 2 or len(set(hosts)) != len(hosts):
            raise ValueError(f"hosts: two or more distinct names, got {hosts}")
        self.hosts = list(hosts)
        self.hub = hosts[0]
        self.net = net
        self.tag = f"{os.getpid() % 100000}"
        self.ns = {h: f"{PREFIX}{os.getpid()}-{h}" for h in hosts}
        self.port = {h: f"lc{self.tag}p{i}" for i, h in enumerate(hosts) if h != self.hub}
        """The hub's end of each host's veth (a bridge port); the host's end is ``eth0``."""
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []

    def address(self, host: str) -> str:
        """The host's IPv4 address (the hub's is the bridge's)."""
        return f"{NET}.{self.net}.1" if host == self.hub else f"{NET}.{self.net}.{10 + self.hosts.index(host)}"

    def create(self) -> NetnsLab:
        remove_stale()
        try:
            for host, ns in self.ns.items():
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            hub = self.ns[self.hub]
            _ip("-n", hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", hub, "addr", "add", f"{self.address(self.hub)}/24", "dev", "br0")
            _ip("-n", hub, "link", "set", "br0", "up")
            for host, port in self.port.items():
                ns = self.ns[host]
                _ip("-n", hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("-n", hub, "link", "set", port, "master", "br0")
                _ip("-n", hub, "link", "set", port, "up")
                _ip("-n", ns, "addr", "add", f"{self.address(host)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.close()
            raise
        return self

    def command(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run in ``host``'s namespace (``ip netns exec`` execs it: the pid is the command's)."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def popen(self, host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` in ``host``'s namespace; it is stopped at :meth:`close`."""
        proc = subprocess.Popen(self.command(host, argv), **kwargs)
        self.procs.append(proc)
        return proc

    def wait_listening(self, host: str, address: str, port: int, timeout_s: float = 30.0) -> None:
        """Return once a TCP connect from ``host`` to ``address:port`` succeeds (raise after ``timeout_s``)."""
        probe = ("import socket, sys, time\n"
                 "deadline = time.monotonic() + float(sys.argv[3])\n"
                 "while True:\n"
                 "    try:\n"
                 "        socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=1.0).close()\n"
                 "        break\n"
                 "    except OSError:\n"
                 "        if time.monotonic() > deadline:\n"
                 "            sys.exit(1)\n"
                 "        time.sleep(0.1)\n")
        argv = self.command(host, [sys.executable, "-c", probe, address, str(port), str(timeout_s)])
        if subprocess.run(argv, check=False, capture_output=True, timeout=timeout_s + 10).returncode != 0:
            raise NetnsUnavailable(f"nothing listens on {address}:{port} as seen from {host} after {timeout_s} s")

    def link(self, host: str, up: bool) -> None:
        """Bring the hub's end of ``host``'s veth up or down (a cable plugged in or pulled)."""
        _ip("-n", self.ns[self.hub], "link", "set", self.port[host], "up" if up else "down")

    def freeze(self, host: str, frozen: bool) -> list[int]:
        """SIGSTOP (or SIGCONT) every process in ``host``'s namespace; returns their pids."""
        pids = _pids_in(self.ns[host])
        for pid in pids:
            try:
                os.kill(pid, signal.SIGSTOP if frozen else signal.SIGCONT)
            except ProcessLookupError:
                pass
        return pids

    def close(self) -> None:
        """Kill what still runs in the namespaces (stop processes gracefully before, e.g. with
        tests.conftest.stop_processes), reap the processes started here, delete the namespaces."""
        for ns in reversed(self._made):
            remove_namespace(ns)
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            try:
                p.wait(timeout=IP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("netns: pid %d did not exit within %g s of SIGKILL", p.pid, IP_TIMEOUT_S)
        self._made = []

    def __enter__(self) -> Self:
        return self.create()

    def __exit__(self, *exc) -> None:
        self.close()
