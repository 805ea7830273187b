"""Agent telemetry on the bus: what a receiver drops, counts and reports once per cause."""

from __future__ import annotations

import orjson

from labctl.agents.bus import DropCounter, decode_telemetry, hlc_seconds

NOW_NS = 1_800_000_000 * 10**9


def _msg(**over):
    data = {"robot": "R2", "tick": 10, "t": 0.05, "hlc": NOW_NS, "applied": [0.1, 0.2], "u": [0.1, 0.2],
            "e": [0.0, 0.0], "z_hat": [0.0, 0.0], "meas": [0.25, 1.5], "ref": [0.25, 1.57], "status": "ok", "sat": False}
    data.update(over)
    return orjson.dumps(data)


def _decode(payload, key_robot="R2", last=None, drops=None):
    drops = drops if drops is not None else DropCounter()
    return decode_telemetry(payload, key_robot, {"R1", "R2", "R3"}, last or {}, NOW_NS, 0.5, drops), drops


def test_valid_message_is_used():
    report, drops = _decode(_msg())
    assert report is not None and report.tick == 10 and not drops.counts
    assert hlc_seconds(NOW_NS) == 1_800_000_000.0


def test_bad_messages_are_dropped_counted_and_reported_once_per_cause():
    drops = DropCounter()
    cases = [
        (_msg(), "R9", {}, "telemetry from unknown robot"),
        (b"\x00not json", "R2", {}, "undecodable telemetry payload"),
        (_msg(robot="R3"), "R2", {}, "telemetry of the wrong shape"),
        (_msg(hlc="yesterday"), "R2", {}, "telemetry without an HLC timestamp"),
        (_msg(hlc=NOW_NS + 2 * 10**9), "R2", {}, "telemetry timestamp from the future"),
        (_msg(tick=9), "R2", {"R2": 10}, "telemetry tick went backwards"),
        (_msg(tick=10), "R2", {"R2": 10}, "telemetry tick went backwards"),
        (_msg(u=[float("nan"), 0.0]), "R2", {}, "telemetry field 'u' not a list of finite numbers"),
    ]
    for payload, robot, last, cause in cases:
        report, _ = _decode(payload, robot, last, drops)
        assert report is None, cause
        assert cause in drops.counts, (cause, drops.counts)
    assert drops.counts["telemetry tick went backwards"] == 2
    first = drops.new_causes()
    assert len(first) == len(set(first)) == 7
    _decode(b"junk", drops=drops)
    assert drops.new_causes() == []  # the same cause again is counted, not re-reported
    assert drops.counts["undecodable telemetry payload"] == 2


def test_a_slightly_fast_sender_clock_is_tolerated():
    report, drops = _decode(_msg(hlc=NOW_NS + 2 * 10**8))
    assert report is not None and not drops.counts


class _Sample:
    def __init__(self, payload: bytes) -> None:
        self.payload = payload


def test_a_missed_stop_arrives_with_a_control_reply_and_a_silent_supervisor_ends_the_run():
    """The supervisor's stop is one put a congested link may drop: the same message from the
    control queryable (polled all run long) stops the agent; after the start, a supervisor that
    answers nothing for ``agents.supervisor_timeout_s`` ends the run with exit 4."""
    from labctl.agents.agent import SUPERVISOR_LOST, AgentNode
    from labctl.runtime.daemon import EXIT_FAULT
    from labctl.runtime.registry import DriverContext
    from tests.conftest import load

    profile = load("zenoh-agents-exp1-adrc")
    timeout = profile.agents.supervisor_timeout_s
    node = AgentNode(profile, ["R3"], DriverContext(profile, None))
    t0 = 1000.0
    assert node.end_reason(t0 + 10 * timeout) is None  # no supervisor heard yet: pre-flight waits for it
    node._on_control(_Sample(orjson.dumps({"run": False, "reason": "supervisor: not started yet"})))
    assert node.stop_requested is None  # a stop before the start is no stop
    node._on_control(_Sample(orjson.dumps({"run": True, "start_unix": 1.7e9})))
    seen = node.control_seen_at
    assert node.started and node.end_reason(seen + 0.9 * timeout) is None
    reason, code = node.end_reason(seen + 1.1 * timeout)
    assert code == EXIT_FAULT and reason.startswith(SUPERVISOR_LOST)
    node._on_control(_Sample(b"\xff not json"))  # garbage refreshes nothing
    assert node.control_seen_at == seen and node.drops.counts["undecodable control payload"] == 1
    node._on_control_reply(type("Reply", (), {"ok": _Sample(orjson.dumps({"run": False, "reason": "duration reached"}))})())
    assert node.end_reason(node.control_seen_at) == ("supervisor: duration reached", 0)


def test_an_agent_that_does_not_wait_takes_the_supervisors_not_started_yet_for_no_stop():
    """With ``wait_for_start: false`` the agent runs from the start, and the supervisor answers its
    control queries with ``run: false`` until the experiment starts: that is no stop; a stop after
    the supervisor said the experiment runs is."""
    from labctl.agents.agent import AgentNode
    from labctl.runtime.registry import DriverContext
    from tests.conftest import load

    base = load("zenoh-agents-exp1-adrc")
    profile = base.model_copy(update={"agents": base.agents.model_copy(update={"wait_for_start": False})})
    node = AgentNode(profile, ["R3"], DriverContext(profile, None))
    assert node.started
    node._on_control(_Sample(orjson.dumps({"run": False, "reason": "supervisor: not started yet"})))
    assert node.stop_requested is None and node.end_reason(node.control_seen_at) is None
    node._on_control(_Sample(orjson.dumps({"run": True, "start_unix": 1.7e9})))
    node._on_control(_Sample(orjson.dumps({"run": False, "reason": "supervisor: run ended"})))
    assert node.end_reason(node.control_seen_at) == ("supervisor: run ended", 0)


def test_an_exception_in_the_control_poll_thread_ends_the_run_with_its_reason():
    """Not a ZError: the thread used to end silently and the agent ran on until the supervisor
    timeout; now the next tick (or the pre-flight) ends the run with the exception as its reason."""
    import threading

    from labctl.agents.agent import StartWait
    from labctl.agents.node import POLL_FAILED, AgentNode
    from labctl.runtime.daemon import EXIT_FAULT
    from labctl.runtime.registry import DriverContext
    from tests.conftest import load

    profile = load("zenoh-agents-exp1-adrc")
    node = AgentNode(profile, ["R3"], DriverContext(profile, None))
    asked = threading.Event()

    def broken() -> None:
        asked.set()
        raise RuntimeError("injected")

    node.query_control = broken
    assert node.end_reason(0.0) is None
    node.start_control_poll()
    assert asked.wait(10.0)
    node._poller.join(10.0)
    assert not node._poller.is_alive()
    expected = (f"{POLL_FAILED}: RuntimeError: injected", EXIT_FAULT)
    assert node.end_reason(0.0) == expected
    stops = []
    assert StartWait(node, lambda reason, code: stops.append((reason, code)))() is not None  # still no start time
    assert stops == [expected]
