"""A leader in its resume hold, seen from another agent process: its telemetry says ``holding``
and its followers' ``leader_stopped`` goes then (as in one process), so a stop upstream costs
each process below one hold in all, not one more hold per process boundary."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from labctl.agents.bus import AgentReport, encode_telemetry
from labctl.agents.node import LeaderWatch
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.safety import LEADER_STOPPED
from labctl.telemetry import TelemetrySample
from tests.tick_formations import formation_poses, formation_profile, frame_of

HOLD_S = 0.05
PROCESSES = [["R0", "R1"], ["R2", "R3"], ["R4", "R5"]]
STOP_TICKS = range(10, 30)
"""Ticks the root robot R0 is stopped (an outside reason) in :func:`_chain_resumes`."""


def _watch(data: dict, now: float) -> LeaderWatch:
    return LeaderWatch(alive=True, report=AgentReport(data["robot"], data["tick"], 0, 0, data), seen_at=now)


def test_a_leader_in_its_resume_hold_does_not_stop_its_followers():
    stopped = {"robot": "R1", "tick": 3, "stopped": ["stale_pose"]}
    assert _watch(stopped, 1.0).stop_reason(1.0, 0.1) == LEADER_STOPPED
    assert _watch({**stopped, "holding": False}, 1.0).stop_reason(1.0, 0.1) == LEADER_STOPPED
    assert _watch({**stopped, "holding": True}, 1.0).stop_reason(1.0, 0.1) is None
    assert _watch({**stopped, "holding": "yes"}, 1.0).stop_reason(1.0, 0.1) == LEADER_STOPPED  # only a real true
    assert _watch({**stopped, "holding": True}, 1.0).stop_reason(1.5, 0.1) is not None  # silence still stops


def _chain_resumes(path: str, holding: bool) -> dict[str, int]:
    """A six-robot chain in three "processes" (ControlTicks of two robots, leader chain direct),
    each boundary follower watching its leader through that leader's telemetry payload of the
    previous tick; R0 is stopped for STOP_TICKS. The tick each robot resumes on."""
    profile = formation_profile(6, "chain", seed=1, safety={"resume_hold_s": HOLD_S})
    ticks = [ControlTick(profile, robots, "direct", path=path) for robots in PROCESSES]
    names = list(ticks[0].graph.order)
    xyt = formation_poses(profile, np.random.default_rng(1))
    h = profile.tick_s
    payload: dict[int, dict] = {}
    resumed: dict[str, int] = {}
    for k in range(80):
        now = k * h
        frame = frame_of(names, xyt, k, now)
        for p, tick in enumerate(ticks):
            robots = PROCESSES[p]
            extra = {"R0": "not_started"} if p == 0 and k in STOP_TICKS else {}
            if p > 0 and p - 1 in payload:
                reason = _watch(payload[p - 1], now).stop_reason(now, 0.1)
                if reason is not None:
                    extra[robots[0]] = reason
            out = tick.run(k, frame, dict.fromkeys(names, True), now, extra or None)
            held = tick.supervisor.holding_robots() if holding else frozenset()
            sample = TelemetrySample(k, now, 0.0, 0.0, 0.0, None, {}, (), out, extra or None)
            last = robots[-1]
            payload[p] = orjson.loads(encode_telemetry(last, k, sample, (last in held) if holding else None))
            resumed.update({e.robot: k for e in out.events if e.kind == "resume"})
    return resumed


@pytest.mark.parametrize("path", ["scalar", "array"])
def test_a_stop_upstream_costs_each_process_below_one_hold_not_one_per_boundary(path):
    hold_ticks = round(HOLD_S / formation_profile(6, "chain").tick_s)
    with_holding = _chain_resumes(path, holding=True)
    without = _chain_resumes(path, holding=False)  # the old telemetry: a held leader looks stopped
    root = with_holding["R0"]
    assert without["R0"] == root == STOP_TICKS[-1] + hold_ticks + 1
    for p, robots in enumerate(PROCESSES):
        for robot in robots:
            assert root <= with_holding[robot] <= root + p  # one tick of bus delay per boundary at most
            assert without[robot] >= root + p * hold_ticks  # a new hold at every boundary


def test_scalar_and_array_supervisors_hold_the_same_robots():
    profile = formation_profile(40, "tree", seed=3, safety={"resume_hold_s": HOLD_S, "min_distance_m": 0.005})
    a, b = (ControlTick(profile, None, "full", path=p) for p in ("scalar", "array"))
    assert (a.path, b.path) == ("scalar", "array")
    names = list(a.graph.order)
    xyt = formation_poses(profile, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    seen = 0
    for k in range(120):
        now = k * profile.tick_s
        extra = {str(n): "not_started" for n in rng.choice(names, size=2)} if rng.random() < 0.2 else None
        frame = frame_of(names, xyt, k, now)
        a.run(k, frame, dict.fromkeys(names, True), now, extra)
        b.run(k, frame, dict.fromkeys(names, True), now, extra)
        held = a.supervisor.holding_robots()
        assert held == b.supervisor.holding_robots(), k
        assert held <= set(a.supervisor.stopped_robots()), k
        seen += bool(held)
    assert seen > 10


class _Publisher:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(orjson.loads(payload))


class _Session:
    class _Stamp:
        def get_time_as_ntp64(self):
            return self

        def as_nanos(self) -> int:
            return 1

    def new_timestamp(self):
        return self._Stamp()


def test_the_node_publishes_holding_for_the_tick_its_robot_was_in_its_resume_hold():
    from labctl.agents.node import AgentNode
    from labctl.runtime.control_tick import TickOutput
    from labctl.runtime.registry import DriverContext
    from tests.conftest import load

    profile = load("zenoh-agents-exp1-adrc")
    node = AgentNode(profile, ["R3"], DriverContext(profile, None))
    assert node.followed == {"R3"}  # R2's agent follows it
    node._session, publisher = _Session(), _Publisher()
    node._publishers = {"R3": publisher}
    held: frozenset[str] = frozenset()
    node.holding = lambda: held
    samples = []
    for k, hold in ((5, True), (6, False), (7, True), (8, False)):
        held = frozenset({"R3"}) if hold else frozenset()
        out = TickOutput(k, k * 0.005, {}, {}, {"R3": (0.0, 0.0)}, [], 0.0, {"R3": frozenset({"stale_pose"})})
        assert node.note_tick(out) is out
        if k != 5:  # tick 5's sample dropped from the telemetry queue: its note goes unused
            samples.append(TelemetrySample(k, k * 0.005, 0.0, 0.0, 0.0, None, {}, (), out, None))
    node.consume(samples, 1)
    assert [(m["tick"], m["holding"], m["stopped"]) for m in publisher.sent] == [
        (6, False, ["stale_pose"]), (7, True, ["stale_pose"]), (8, False, ["stale_pose"])]
    assert not node._held
