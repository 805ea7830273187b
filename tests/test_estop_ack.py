"""The e-stop tool's acknowledgement: only an e-stop watcher whose daemon took the state counts.

Real Zenoh sessions on ``tcp/127.0.0.1:<free port>``, scouting off; with access control, the lab's
enforcing router as tests/test_zenoh_access.py builds it (``lab``). A "daemon" is an
:class:`EstopWatcher` polled by a thread (``ticking``). Failing cases wait the tool's ``--wait``
(0.5-1 s); no assertion depends on speed.
"""

from __future__ import annotations

import time

import pytest
from labctl.drivers.zenoh_bus import codec, estop
from labctl.drivers.zenoh_bus import session as zenoh_session
from labctl.drivers.zenoh_bus.estop import Answer, EstopWatcher, acknowledged

from labctl.agents.policy import QUERY, QUERYABLE, REPLY, principals
from tests.conftest import free_port
from tests.test_estop_tool import ticking
from tests.test_zenoh_access import ROLES, SPEC, lab, open_session  # noqa: F401 - fixtures

STATE = "labctl/lab/estop/state/*"


@pytest.fixture
def daemon_host():
    """A peer listening on a free loopback port (where a daemon's session would listen)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh_session.open_session("peer", [endpoint], [], False, False)
    yield endpoint, session
    session.close()


class Forger:
    """A queryable on the state key answering a fixed payload; counts the queries it got."""

    def __init__(self, session, payload: bytes, who: str = "forged") -> None:
        self.key, self.payload, self.queries = f"labctl/lab/estop/state/{who}", payload, 0
        self._queryable = session.declare_queryable(self.key, self._answer)

    def _answer(self, query) -> None:
        self.queries += 1
        query.reply(self.key, self.payload)

    def close(self) -> None:
        self._queryable.undeclare()


@pytest.fixture
def router():
    """A router on a free loopback port, and functions opening peers and clients connected to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened = [zenoh_session.open_session("router", [endpoint], [], False, False)]

    def connect():
        opened.append(zenoh_session.open_session("peer", [], [endpoint], False, False))
        return opened[-1]

    def probe():  # a client, as the tool opens (a peer of the router does not see the others' queryables)
        opened.append(zenoh_session.open_session("client", [], [endpoint], False, False))
        return opened[-1]

    yield endpoint, connect, probe
    for session in reversed(opened):
        session.close()


def wait_answering(session, n: int, timeout_s: float = 5.0) -> None:
    """Until ``n`` queryables answer on the state key (their declarations reached the router)."""
    deadline = time.monotonic() + timeout_s
    while len(estop.query_latches(session, "lab", 0.5)) < n and time.monotonic() < deadline:
        time.sleep(0.05)


def latch(active: bool, t: float | None = 1.0e9, who: str = "x") -> bytes:
    return codec.encode_estop_latch(codec.EstopLatch(active, "r", "b", t, who))


def tool(endpoint: str, *extra: str, state: str = "on", wait: float = 1.0) -> list[str]:
    return [state, "--connect", endpoint, "--wait", f"{wait:g}", *extra]


# -- without access control -------------------------------------------------------------------------

def test_a_plain_subscriber_is_no_acknowledgement(daemon_host, capsys):
    endpoint, session = daemon_host
    recorder = session.declare_subscriber("labctl/**", lambda sample: None)  # matches the e-stop key
    try:
        rc = estop.main(tool(endpoint))
    finally:
        recorder.undeclare()
    err = capsys.readouterr().err
    assert rc == 1 and "not acknowledged" in err and f"no e-stop watcher answered on {STATE}" in err
    assert "no daemon reached" not in err


def test_a_watcher_whose_daemon_never_polls_does_not_acknowledge(daemon_host, capsys):
    endpoint, session = daemon_host
    watcher = EstopWatcher(session, "lab", name="stuck-daemon")
    try:
        rc = estop.main(tool(endpoint, wait=0.5))
    finally:
        watcher.close()
    assert watcher.received == 1 and watcher.answered >= 1
    err = capsys.readouterr().err
    assert rc == 1 and "stuck-daemon (labctl/lab/estop/state/" in err and "has taken no e-stop state yet" in err


@pytest.mark.parametrize("state,payload,said", [
    ("on", latch(False), "clear since"),
    ("off", latch(True), "active since"),
    ("on", b'{"active": "yes"}', "malformed reply (bad field 'active')"),
])
def test_a_watcher_that_answers_another_state_is_named_and_exit_1(daemon_host, capsys, state, payload, said):
    endpoint, session = daemon_host
    subscriber = session.declare_subscriber("labctl/lab/estop", lambda sample: None)
    forger = Forger(session, payload)
    try:
        rc = estop.main(tool(endpoint, state=state))
    finally:
        forger.close()
        subscriber.undeclare()
    err = capsys.readouterr().err
    assert rc == 1 and "not acknowledged" in err and said in err and "labctl/lab/estop/state/forged" in err


def test_one_disagreeing_watcher_among_agreeing_ones_fails(router, capsys):
    endpoint, connect, probe = router
    forger = Forger(connect(), latch(False, who="lagging"), who="lagging")
    with ticking(EstopWatcher(connect(), "lab", name="good")) as took:
        wait_answering(probe(), 2)
        rc = estop.main(tool(endpoint, "--mode", "client"))
    forger.close()
    err = capsys.readouterr().err
    assert took and took[-1].active
    assert rc == 1 and "good (" in err and "active since" in err and "lagging (" in err and "clear since" in err


def test_several_daemons_acknowledge_and_are_all_named(router, capsys):
    endpoint, connect, probe = router
    with ticking(EstopWatcher(connect(), "lab", name="agent-a")), ticking(EstopWatcher(connect(), "lab", name="agent-b")):
        wait_answering(probe(), 2)
        rc = estop.main(tool(endpoint, "--mode", "client", state="off", wait=10))
    out = capsys.readouterr().out
    assert rc == 0 and "acknowledged by 2 watcher(s)" in out and "agent-a (" in out and "agent-b (" in out


def test_a_remote_text_is_never_printed_raw():
    shown = estop.describe(Answer("labctl/lab/estop/state/z", codec.EstopLatch(True, "\x1b[2J", "b", 0.0, "evil\x1b[31m")))
    assert "\x1b" not in shown and "'evil\\x1b[31m' (labctl/lab/estop/state/z): active since 1970-01-01T00:00:00.000+00:00" in shown


def test_acknowledged_needs_every_answer_to_show_the_state_taken():
    def answer(active: bool | None, t: float | None = 5.0, nonce: str = "n1") -> Answer:
        return Answer("k", None if active is None else codec.EstopLatch(active, "", "", t, "w", nonce), "malformed")

    assert acknowledged([answer(True)], True, "n1") and acknowledged([answer(False), answer(False)], False, "n1")
    assert not acknowledged([], True, "n1")
    assert not acknowledged([answer(True), answer(False)], True, "n1")
    assert not acknowledged([answer(False, t=None)], False, "n1")  # never took a state: not an acknowledgement of 'off'
    assert not acknowledged([answer(True), answer(None)], True, "n1")
    assert not acknowledged([answer(True), answer(True, nonce="n0")], True, "n1")  # one took an older put
    assert not acknowledged([answer(True, nonce="")], True, "")  # no nonce acknowledges nothing


def test_the_latch_payload_is_bounded_and_round_trips():
    big = codec.EstopLatch(True, "\U0001f6d1" * 5000, "\x00" * 5000, 1.7e9, "w" * 5000)
    payload = codec.encode_estop_latch(big)
    assert len(payload) <= codec.MAX_PAYLOAD_BYTES
    back = codec.decode_estop_latch(payload)
    assert back.active and back.t == 1.7e9 and len(back.reason) == len(back.who) == codec.MAX_LATCH_TEXT
    assert codec.decode_estop_latch(latch(False, t=None)).t is None
    for bad, cause in ((b"x" * 5000, "oversized"), (b'{"active": true, "who": 3}', "bad field 'reason', 'by' or 'who'"),
                       (b'{"active": true, "t": "now"}', "bad field 't'")):
        with pytest.raises(codec.PayloadError) as info:
            codec.decode_estop_latch(bad)
        assert info.value.cause == cause


def test_an_older_state_is_no_acknowledgement_of_a_new_put(daemon_host, capsys):
    """The tick took a first 'on', then stopped: a second 'on' is received but never taken, and the
    watcher still answers 'active' from the first (before: exit 0 'acknowledged … reason first')."""
    endpoint, session = daemon_host
    watcher = EstopWatcher(session, "lab", name="stops-ticking")
    try:
        with ticking(watcher, close=False):
            assert estop.main(tool(endpoint, "--reason", "first", wait=10)) == 0
        capsys.readouterr()
        rc = estop.main(tool(endpoint, "--reason", "second", wait=0.5))
    finally:
        watcher.close()
    err = capsys.readouterr().err
    assert watcher.received == 2 and watcher.latched.reason == "first"  # the second arrived, unread
    assert rc == 1 and "not acknowledged" in err and "reason 'first'" in err and "not from this put" in err


def test_a_state_the_daemon_takes_from_elsewhere_replaces_the_answer(daemon_host):
    """SIGUSR2 or the keyboard clears in the daemon (Daemon.clear_estop → took_other): the watcher
    answers that, without a nonce, not the e-stop-key sample it took before."""
    endpoint, session = daemon_host
    watcher = EstopWatcher(session, "lab", name="d")
    try:
        with ticking(watcher, close=False) as took:
            assert estop.main(tool(endpoint, "--reason", "key", wait=10)) == 0
        assert [a.latch.nonce for a in estop.query_latches(session, "lab", 1.0)] == [took[-1].nonce]
        watcher.took_other(False, "SIGUSR2")
        (answer,) = estop.query_latches(session, "lab", 1.0)
    finally:
        watcher.close()
    assert answer.latch[:3] == (False, "SIGUSR2", "daemon") and answer.latch.nonce == "" and answer.latch.t is not None


def test_the_estop_payload_with_and_without_a_nonce():
    old = b'{"active":true,"reason":"r","by":"b"}'
    assert codec.encode_estop(True, "r", "b") == old  # without a nonce: the old payload
    assert codec.decode_estop(old) == codec.EstopState(True, "r", "b", "")
    assert codec.decode_estop(codec.encode_estop(False, "", "", "ab12")).nonce == "ab12"
    assert codec.decode_estop_latch(codec.encode_estop_latch(codec.EstopLatch(True, "", "", 1.0, "w", "ab12"))).nonce == "ab12"
    assert codec.decode_estop_latch(latch(True)).nonce == ""
    for bad in (b'{"active":true,"nonce":7}', b'{"active":true,"nonce":"%s"}' % (b"x" * (codec.MAX_NONCE + 1))):
        with pytest.raises(codec.PayloadError) as info:
            codec.decode_estop(bad)
        assert info.value.cause == "bad field 'nonce'"


# -- with access control ------------------------------------------------------------------------------

def operator(lab, monkeypatch, *extra: str, wait: float = 1.0) -> list[str]:  # noqa: F811
    monkeypatch.setenv("J_OP_PW", "op-secret")
    return tool(lab.endpoint, "--mode", "client", "--user", "operator", "--password-env", "J_OP_PW", *extra, wait=wait)


def test_an_agents_watcher_acknowledges_an_operator_through_the_acl(lab, monkeypatch, capsys):  # noqa: F811
    agent = lab.session("R1")
    with ticking(EstopWatcher(agent, "lab", name="agent-R1")) as took:
        rc = estop.main(operator(lab, monkeypatch, "--reason", "acl-ack", wait=10))
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "agent-R1 (" in out and [s.reason for s in took] == ["acl-ack"]


@pytest.mark.parametrize("principal", ["robot-R1", "mocap", "console"])
def test_an_unauthorised_principal_can_neither_answer_nor_forge(lab, monkeypatch, capsys, principal):  # noqa: F811
    """The router's own subscriber on labctl/lab/** (a recorder) makes the e-stop key match; a device
    or the operator itself declares a queryable answering 'active': the ACL forwards it no query
    and accepts none of its replies, so the tool sees no watcher."""
    forger = Forger(lab.session(principal), latch(True, who="forged"))
    time.sleep(0.2)  # the declaration reaches the router (and is refused there)
    rc = estop.main(operator(lab, monkeypatch))
    err = capsys.readouterr().err
    assert rc == 1 and f"no e-stop watcher answered on {STATE}" in err, err
    assert forger.queries == 0
    forger.close()


def test_the_same_forger_as_an_agent_is_answered_the_control(lab, monkeypatch, capsys):  # noqa: F811
    """Shows the harness would see a forged answer: an agent may declare the state queryable (a
    fixed answer does not echo the put's nonce, so it acknowledges nothing)."""
    forger = Forger(lab.session("R1"), latch(True, who="agent-side"))
    rc = estop.main(operator(lab, monkeypatch, wait=1))
    err = capsys.readouterr().err
    assert rc == 1 and forger.queries >= 1 and "agent-side (" in err and "not from this put" in err
    forger.close()


def test_the_policy_grants_of_the_state_key():
    by_id = {p.id: p for p in principals(SPEC, ROLES)}

    def keys(pid: str, flow: str, message: str) -> set[str]:
        return {k for g in by_id[pid].grants if g.flow == flow and message in g.messages for k in g.key_exprs}

    for pid in ("agent-R1", "agent-R2"):
        assert STATE in keys(pid, "ingress", QUERYABLE) & keys(pid, "ingress", REPLY) & keys(pid, "egress", QUERY)
        assert STATE not in keys(pid, "ingress", QUERY)  # an agent without estop: true may not put nor ask
    assert STATE in keys("operator-console", "ingress", QUERY) & keys("operator-console", "egress", REPLY)
    for pid in ("operator-console", "device-robot-R1", "device-mocap"):
        assert STATE not in keys(pid, "ingress", QUERYABLE) | keys(pid, "ingress", REPLY)
    assert STATE not in keys("device-robot-R1", "ingress", QUERY)


def test_the_daemon_tells_its_watchers_of_a_signal_or_the_keyboard():
    """Daemon.estop / clear_estop (SIGUSR1, SIGUSR2, the keyboard) reach the watchers at the tick
    that latches them in the supervisor, after which a watcher's own sample may override."""
    from tests.test_daemon import _profile, _run, _static

    class Watcher:
        def __init__(self) -> None:
            self.told: list[tuple[int, bool, str]] = []
            self.k = 0

        def poll(self) -> list:
            return []

        def took_other(self, active: bool, reason: str) -> None:
            self.told.append((self.k, active, reason))

    watcher = Watcher()

    def at(k, request):
        def hook(daemon, clock):
            daemon._estop_watchers = [watcher]
            watcher.k = k
            request(daemon)
        return hook

    profile = _profile(duration_s=1.0)
    _run(profile, _static(profile), hooks={20: at(20, lambda d: d.estop("SIGUSR1")),
                                           60: at(60, lambda d: d.clear_estop("keyboard"))})
    assert watcher.told == [(20, True, "SIGUSR1"), (60, False, "keyboard")]
