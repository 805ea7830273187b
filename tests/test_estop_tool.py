"""The e-stop command-line tool: it says whether anything received the e-stop, and listens nowhere.

Loopback only (``tcp/127.0.0.1:<free port>``), scouting off in every session the tests open.
Waits are bounded by the tool's own ``--wait`` deadline; no assertion depends on speed.
"""

from __future__ import annotations

import time

import pytest
from labctl.drivers.zenoh_bus import codec, estop
from labctl.drivers.zenoh_bus import session as zenoh_session
from labctl.drivers.zenoh_bus.estop import EstopWatcher

from tests.conftest import free_port
from tests.test_zenoh_access import lab, open_session  # noqa: F401 - fixtures: the enforcing router and its sessions


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def received(watcher: EstopWatcher, timeout_s: float = 5.0) -> list[codec.EstopState]:
    deadline = time.monotonic() + timeout_s
    while not watcher.received and time.monotonic() < deadline:
        time.sleep(0.01)
    return watcher.poll()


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


def test_a_watching_peer_gets_it_and_the_tool_exits_0(endpoint, capsys):
    daemon = zenoh_session.open_session("peer", [endpoint], [], False, False)
    watcher = EstopWatcher(daemon, "lab7")
    try:
        rc = estop.main(["on", "--lab", "lab7", "--connect", endpoint, "--wait", "10", "--reason", "hand", "--by", "op"])
        states = received(watcher)
    finally:
        watcher.close()
        daemon.close()
    assert rc == 0, capsys.readouterr().err
    assert states == [codec.EstopState(True, "hand", "op")]


def test_through_a_router_in_client_mode(endpoint):
    router = zenoh_session.open_session("router", [endpoint], [], False, False)
    daemon = zenoh_session.open_session("peer", [], [endpoint], False, False)
    watcher = EstopWatcher(daemon, "lab")
    try:
        rc = estop.main(["off", "--mode", "client", "--connect", endpoint, "--wait", "10"])
        states = received(watcher)
    finally:
        watcher.close()
        daemon.close()
        router.close()
    assert rc == 0 and [s.active for s in states] == [False]


def test_another_lab_is_not_reached(endpoint):
    daemon = zenoh_session.open_session("peer", [endpoint], [], False, False)
    watcher = EstopWatcher(daemon, "other")
    try:
        rc = estop.main(["on", "--lab", "lab", "--connect", endpoint, "--wait", "0.5"])
    finally:
        watcher.close()
        daemon.close()
    assert rc == 1


def test_scouting_is_off_by_default_and_warned_when_asked(monkeypatch, capsys):
    opened = []
    monkeypatch.setattr("labctl.drivers.zenoh_bus.session.open_session", lambda *a: opened.append(a) or FakeSession())
    assert estop.main(["on", "--connect", "tcp/127.0.0.1:7460", "--wait", "0"]) == 1
    assert estop.main(["on", "--connect", "tcp/127.0.0.1:7460", "--no-scouting", "--wait", "0"]) == 1
    _mode, listen, _connect, multicast, gossip, _overlay = opened[0]
    assert (listen, multicast, gossip) == ([], False, False)
    assert opened[1][3:5] == (False, False)
    assert "warning" not in capsys.readouterr().err
    assert estop.main(["on", "--scouting", "--wait", "0"]) == 1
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
    assert estop.main(["on", "--connect", "nonsense", "--wait", "0"]) == 2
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
    watcher = EstopWatcher(daemon, "lab")
    monkeypatch.setenv("G_OP_PW", "op-secret")
    try:
        rc = estop.main(["on", "--mode", "client", "--connect", lab.endpoint, "--user", "operator",
                         "--password-env", "G_OP_PW", "--wait", "10", "--reason", "acl"])
        states = [s for s in received(watcher) if s.reason == "acl"]
    finally:
        watcher.close()
    assert rc == 0 and states and states[0].active


def test_a_peer_the_access_controlled_router_refuses_reaches_nobody(lab, capsys):  # noqa: F811
    rc = estop.main(["on", "--connect", lab.endpoint, "--wait", "0.5"])  # no credentials: a peer opens, unlinked
    assert rc == 1 and "no daemon reached" in capsys.readouterr().err

