"""The e-stop command-line tool: it exits 0 only when the daemons' e-stop watchers acknowledge
the state, and listens nowhere.

Loopback only (``tcp/127.0.0.1:<free port>``), scouting off in every session the tests open.
A daemon is an :class:`EstopWatcher` polled every 10 ms by a thread (:func:`ticking`, its tick).
Waits are bounded by the tool's own ``--wait`` deadline; no assertion depends on speed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from labctl.drivers.zenoh_bus import codec, estop
from labctl.drivers.zenoh_bus import session as zenoh_session
from labctl.drivers.zenoh_bus.estop import EstopWatcher

from tests.conftest import free_port, stop_processes
from tests.test_zenoh_access import lab, open_session  # noqa: F401 - fixtures: the enforcing router and its sessions


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@contextlib.contextmanager
def ticking(watcher: EstopWatcher, close: bool = True):
    """Polls ``watcher`` every 10 ms, as the daemon's tick does; yields the states it took.
    Closes the watcher at the end (unless ``close`` is False: a tick that stops)."""
    took: list[codec.EstopState] = []
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(0.01):
            took.extend(watcher.poll())

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield took
    finally:
        stop.set()
        thread.join(5.0)
        if close:
            watcher.close()


def test_nothing_listening_exits_1_with_no_daemon_reached(capsys):
    rc = estop.main(["on", "--connect", f"tcp/127.0.0.1:{free_port()}", "--wait", "0.3", "--reason", "test"])
    assert rc == estop.EXIT_NOT_REACHED == 1
    assert "no daemon reached" in capsys.readouterr().err


def test_a_router_without_subscriber_is_not_a_daemon(endpoint, capsys):
    router = zenoh_session.open_session("router", [endpoint], [], False, False)
    try:
        rc = estop.main(["on", "--mode", "client", "--connect", endpoint, "--wait", "0.5"])
    finally:
        router.close()
    assert rc == 1 and "no daemon reached" in capsys.readouterr().err


def test_a_daemon_acknowledges_and_the_tool_exits_0_naming_it(endpoint, capsys):
    daemon = zenoh_session.open_session("peer", [endpoint], [], False, False)
    try:
        with ticking(EstopWatcher(daemon, "lab7", name="daemon-7")) as took:
            rc = estop.main(["on", "--lab", "lab7", "--connect", endpoint, "--wait", "10", "--reason", "hand", "--by", "op"])
    finally:
        daemon.close()
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert [state[:3] for state in took] == [(True, "hand", "op")] and len(took[0].nonce) == 16
    assert "acknowledged by 1 watcher(s): daemon-7 (labctl/lab7/estop/state/" in out and "active since" in out


def test_through_a_router_in_client_mode(endpoint):
    router = zenoh_session.open_session("router", [endpoint], [], False, False)
    daemon = zenoh_session.open_session("peer", [], [endpoint], False, False)
    try:
        with ticking(EstopWatcher(daemon, "lab")) as took:
            rc = estop.main(["off", "--mode", "client", "--connect", endpoint, "--wait", "10"])
    finally:
        daemon.close()
        router.close()
    assert rc == 0 and [s.active for s in took] == [False]


def test_another_lab_is_not_reached(endpoint):
    daemon = zenoh_session.open_session("peer", [endpoint], [], False, False)
    try:
        with ticking(EstopWatcher(daemon, "other")):
            rc = estop.main(["on", "--lab", "lab", "--connect", endpoint, "--wait", "0.5"])
    finally:
        daemon.close()
    assert rc == 1


def test_scouting_is_off_by_default_and_warned_when_asked(monkeypatch, capsys):
    opened = []
    monkeypatch.setattr("labctl.drivers.zenoh_bus.session.open_session", lambda *a: opened.append(a) or FakeSession())
    assert estop.main(["on", "--connect", "tcp/127.0.0.1:7460", "--wait", "0.01"]) == 1
    assert estop.main(["on", "--connect", "tcp/127.0.0.1:7460", "--no-scouting", "--wait", "0.01"]) == 1
    _mode, listen, _connect, multicast, gossip, _overlay = opened[0]
    assert (listen, multicast, gossip) == ([], False, False)
    assert opened[1][3:5] == (False, False)
    assert "warning" not in capsys.readouterr().err
    assert estop.main(["on", "--scouting", "--wait", "0.01"]) == 1
    assert opened[2][3:5] == (True, True)
    err = capsys.readouterr().err
    assert "warning: --scouting 'udp/224.0.0.224:7446' listens on every interface" in err


def test_no_endpoint_and_no_scouting_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        estop.main(["on"])
    assert exc.value.code == 2 and "give --connect" in capsys.readouterr().err


def test_help_documents_the_exit_codes(capsys):
    with pytest.raises(SystemExit):
        estop.main(["--help"])
    out = capsys.readouterr().out
    assert "exit status" in out and "no daemon reached" in out and "--scouting" in out


def test_a_bad_endpoint_exits_2_in_one_line(capsys):
    assert estop.main(["on", "--connect", "nonsense", "--wait", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("estop: ") and "nonsense" in err and "\n" not in err


class FakeSession:
    class _Publisher:
        class matching_status:  # mirrors zenoh's MatchingStatus
            matching = False

        def put(self, payload) -> None:
            pass

        def undeclare(self) -> None:
            pass

    def declare_publisher(self, *a, **k):
        return self._Publisher()

    def close(self) -> None:
        pass


# -- with access control (the lab's enforcing router, as tests/test_zenoh_access.py builds it) ----------

def test_an_operator_through_access_control_reaches_the_daemon(lab, monkeypatch):  # noqa: F811
    daemon = lab.session("supervisor")
    monkeypatch.setenv("G_OP_PW", "op-secret")
    with ticking(EstopWatcher(daemon, "lab")) as took:
        rc = estop.main(["on", "--mode", "client", "--connect", lab.endpoint, "--user", "operator",
                         "--password-env", "G_OP_PW", "--wait", "10", "--reason", "acl"])
    states = [s for s in took if s.reason == "acl"]
    assert rc == 0 and states and states[0].active


def test_a_peer_the_access_controlled_router_refuses_reaches_nobody(lab, capsys):  # noqa: F811
    rc = estop.main(["on", "--connect", lab.endpoint, "--wait", "0.5"])  # no credentials: a peer opens, unlinked
    assert rc == 1 and "no daemon reached" in capsys.readouterr().err



# -- a hung daemon, bad input -----------------------------------------------------------------------------

HUNG = """
import sys, time
from labctl.drivers.zenoh_bus.estop import EstopWatcher
from labctl.drivers.zenoh_bus.session import open_session
watcher = EstopWatcher(open_session("peer", [sys.argv[1]], [], False, False), "lab", name="hung")
print("ready", flush=True)
for _ in range(6000):
    watcher.poll()
    time.sleep(0.01)
"""


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_hung_daemon_costs_about_the_wait_and_exits_1(endpoint, capsys, mode):
    """A daemon stopped by SIGSTOP (its TCP port still accepts): Zenoh's open would wait 10 s for
    its handshake and close ~8 s for it to read; both are bounded now (before: ~10 s, client exit 2)."""
    proc = subprocess.Popen([sys.executable, "-c", HUNG, endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("ready")
        os.kill(proc.pid, signal.SIGSTOP)
        started = time.monotonic()
        rc = estop.main(["on", "--mode", mode, "--connect", endpoint, "--wait", "1"])
        took = time.monotonic() - started
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        stop_processes([proc])
    err = capsys.readouterr().err
    assert rc == 1 and ("no daemon reached" in err or "not acknowledged" in err), err
    assert took < 8.0  # open ≤ 1 s, subscriber ≤ 1 s, answers ≤ 1 s, close ≤ 0.3 s; Zenoh's own 10 s before


@pytest.mark.parametrize("argv,said", [
    (["--lab", ""], "--lab '' must be one key-expression chunk"),
    (["--lab", "a/b"], "--lab 'a/b' must be one key-expression chunk"),
    (["--lab", "*"], "--lab '*' must be one key-expression chunk"),
    (["--wait", "nan"], "argument --wait: 'nan': expected seconds in (0, 3600]"),
    (["--wait", "-1"], "argument --wait: '-1': expected seconds in (0, 3600]"),
    (["--wait", "0"], "argument --wait: '0': expected seconds in (0, 3600]"),
    (["--wait", "inf"], "argument --wait: 'inf'"),
    (["--wait", "soon"], "argument --wait: 'soon'"),
])
def test_bad_lab_or_wait_is_a_usage_error_in_one_line(capsys, argv, said):
    with pytest.raises(SystemExit) as exc:
        estop.main(["on", "--connect", "tcp/127.0.0.1:7460", *argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and said in err and "Traceback" not in err
    assert len([line for line in err.splitlines() if not line.startswith(("usage:", " "))]) == 1, err
