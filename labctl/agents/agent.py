"""``labctl agent PROFILE --robot NAME``: one robot's controller in its own process.

The agent runs the same tick engine, ControlTick and safety supervisor as the daemon, for its
own robot only (``controlled = [robot]``, leader chain 'direct': it needs its own pose and its
leader's). Poses come from the profile's pose source (Zenoh in a distributed lab), commands go
to the robot's own link (any driver). On the bus (labctl.agents.bus) it declares a liveliness
token, publishes its telemetry every tick, follows the supervisor's start/stop, and stops its
robot when its leader's agent is gone or silent longer than ``agents.leader_timeout_s``.
It writes its own session, which ``labctl replay`` verifies bit for bit like any other.

Joining a running experiment (an agent restarted mid-run): the agent asks the supervisor's
queryable on ``labctl/<lab>/control`` for the experiment's start time (every
``CONTROL_QUERY_PERIOD_S`` until it has one), so its ticks keep the common index
``k = (t − start)/h``. While its controller has no state for its robot (observers initialised
from fresh poses) the robot is held stopped (``agent_joining``); its followers' agents hold
theirs while it reports that reason (``leader_agent_joining``). Both then resume through the
safety supervisor's normal rule (``resume_hold_s`` of all clear).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any, Callable

from labctl.agents.bus import (
    release_node_session,
    AgentReport,
    DropCounter,
    agent_alive_key,
    agent_telemetry_key,
    control_key,
    decode_telemetry,
    encode_telemetry,
)
from labctl.errors import ProfileError
from labctl.profile import Profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.daemon import Daemon, RunOutcome
from labctl.runtime.registry import DriverContext
from labctl.runtime.safety import LEADER_STOPPED
from labctl.telemetry import TelemetrySample

LEADER_AGENT_LOST = "leader_agent_lost"
NOT_STARTED = "waiting_for_supervisor_start"
JOINING = "agent_joining"
LEADER_JOINING = "leader_agent_joining"
CONTROL_QUERY_PERIOD_S = 0.5
"""How often [s] an agent without a start time asks the supervisor's control queryable."""


def bus_options(profile: Profile, supervisor: bool = False):
    """The Zenoh session settings of agents (``agents.bus``) or of the supervisor (``agents.supervisor_bus``)."""
    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions

    raw = profile.agents.supervisor_bus if supervisor else profile.agents.bus
    data = dict(raw)
    data.setdefault("lab", profile.agents.lab)
    return ZenohSessionOptions.model_validate(data)


def agent_profile(profile: Profile) -> Profile:
    """The profile as an agent uses it: ``agents.drivers`` in place of ``drivers`` when given."""
    if profile.agents.drivers is None:
        return profile
    return profile.model_copy(update={"drivers": profile.agents.drivers})


class AgentNode:
    """One agent's presence on the bus. Callbacks store; the tick reads (never blocks)."""

    name = "agent-bus"
    queue_length = 400

    def __init__(self, profile: Profile, robot: str, context: DriverContext) -> None:
        self.profile = profile
        self.robot = robot
        self.context = context
        self.lab = profile.agents.lab
        self.leader = profile.graph().leader_of[robot]
        self.leader_has_agent = self.leader is not None and self.leader in profile.agents.robots
        self.options = bus_options(profile)
        self.drops = DropCounter()
        self.leader_alive = False
        self.leader_report: AgentReport | None = None
        self.leader_seen_at: float | None = None
        self.started = not profile.agents.wait_for_start
        self.start_unix: float | None = None
        self.stop_requested: str | None = None
        self.joining = False
        """True for an agent that started ticking after the experiment's start (restarted mid-run)."""
        self.has_state: Callable[[], bool] = lambda: True
        """Whether the controller has state for this robot (set by run_agent)."""
        self._session = None
        self._declared: list[Any] = []
        self._last_tick: dict[str, int] = {}

    async def open(self) -> None:
        from labctl.drivers.zenoh_bus.session import pool_of

        self._session = await pool_of(self.context.shared).acquire(self.options)
        s = self._session
        self._declared.append(s.liveliness().declare_token(agent_alive_key(self.lab, self.robot)))
        self._publisher = s.declare_publisher(agent_telemetry_key(self.lab, self.robot))
        self._declared.append(self._publisher)
        self._declared.append(s.declare_subscriber(control_key(self.lab), self._on_control))
        if self.leader_has_agent:
            self._declared.append(
                s.liveliness().declare_subscriber(agent_alive_key(self.lab, self.leader), self._on_leader_alive, history=True)
            )
            self._declared.append(s.declare_subscriber(agent_telemetry_key(self.lab, self.leader), self._on_leader_telemetry))

    def query_control(self) -> None:
        """Ask the supervisor's control queryable for the experiment's state (the reply comes
        on Zenoh's thread; never blocks: a full queue drops the query, the next one follows)."""
        import zenoh

        session = self._session
        if session is None:
            return
        try:
            session.get(
                control_key(self.lab), self._on_control_reply, timeout=CONTROL_QUERY_PERIOD_S,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        except zenoh.ZError:
            self.drops.drop("control query failed")

    def _on_control_reply(self, reply) -> None:
        sample = reply.ok
        if sample is None:
            self.drops.drop("control query answered with an error")
            return
        self._on_control(sample)

    def _on_control(self, sample) -> None:
        import orjson

        try:
            data = orjson.loads(bytes(sample.payload))
            run = bool(data["run"])
        except (orjson.JSONDecodeError, KeyError, TypeError):
            self.drops.drop("undecodable control payload")
            return
        if run:
            self.started = True
            start = data.get("start_unix")
            if isinstance(start, (int, float)):
                self.start_unix = float(start)
        elif self.started:
            self.stop_requested = str(data.get("reason", "supervisor stopped the experiment"))

    def _on_leader_alive(self, sample) -> None:
        import zenoh

        self.leader_alive = sample.kind == zenoh.SampleKind.PUT

    def _on_leader_telemetry(self, sample) -> None:
        session = self._session
        if session is None:  # a sample that raced the close
            return
        local = session.new_timestamp().get_time_as_ntp64().as_nanos()
        report = decode_telemetry(
            bytes(sample.payload), self.leader, {self.leader}, self._last_tick, local,
            self.profile.agents.future_tolerance_s, self.drops,
        )
        if report is not None:
            self._last_tick[self.leader] = report.tick
            self.leader_report = report
            self.leader_seen_at = time.monotonic()

    def extra_stops(self, k: int) -> dict[str, str] | None:
        """Stops decided on the bus for this tick (read by the tick, never blocks)."""
        if not self.started:
            return {self.robot: NOT_STARTED}
        if self.joining:  # this robot's own state first: its leader's reasons follow once it has one
            if not self.has_state():
                return {self.robot: JOINING}
            self.joining = False
        if self.leader_has_agent:
            seen = self.leader_seen_at
            silent = seen is None or time.monotonic() - seen > self.profile.agents.leader_timeout_s
            if not self.leader_alive or silent:
                return {self.robot: LEADER_AGENT_LOST}
            report = self.leader_report
            if report is not None and JOINING in (report.data.get("stopped") or ()):
                return {self.robot: LEADER_JOINING}
            if report is not None and report.data.get("stopped"):  # followers of a stopped robot stop
                return {self.robot: LEADER_STOPPED}
        return None

    # TelemetryConsumer: publish each tick off the tick path
    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        session = self._session
        if session is None:
            return
        for s in samples:
            hlc = session.new_timestamp().get_time_as_ntp64().as_nanos()
            self._publisher.put(encode_telemetry(self.robot, hlc, s))

    async def close(self) -> None:
        """Undeclare (bounded: a stuck session is left to its pool) and release the session."""
        declared, self._declared = list(self._declared), []
        session, self._session = self._session, None
        await release_node_session(self.context, self.options, session, declared, self.drops, "agent")


async def _wait_for_start(node: AgentNode, timeout_s: float) -> None:
    """Until the start time is known (from the control key or the supervisor's queryable) or
    ``timeout_s`` [s] passed; asks the queryable every ``CONTROL_QUERY_PERIOD_S``."""
    deadline = time.monotonic() + timeout_s
    next_query = 0.0
    while node.start_unix is None and time.monotonic() < deadline:
        if time.monotonic() >= next_query:
            node.query_control()
            next_query = time.monotonic() + CONTROL_QUERY_PERIOD_S
        await asyncio.sleep(0.01)


def _tick_zero(node: AgentNode, tick_s: float) -> float:
    """Tick 0 of the experiment on this process's monotonic clock [s]; marks a late join
    (tick 0 more than a tick ago) so the robot is held until its controller has state."""
    start = time.monotonic() + (node.start_unix - time.time())
    if start < time.monotonic() - tick_s:
        node.joining = True
    return start


async def run_agent(profile: Profile, robot: str, clock, session_root: Path, status=None, on_event=None,
                    session_meta=None) -> tuple[RunOutcome, Path]:
    """Run one agent until the profile's duration ends, the supervisor stops it, or a signal;
    ``session_meta``: extra session.json keys (e.g. the CLI's security review)."""
    from labctl.session.recorder import SessionRecorder, new_session_dir

    if robot not in profile.agents.robots:
        raise ProfileError(f"--robot {robot!r}: not in agents.robots {profile.agents.robots}")
    from labctl.agents.access import install_agent_access

    profile = agent_profile(profile)
    source, links, context = build_drivers(profile, clock, robots=[robot])
    install_agent_access(profile, context.shared, robot)
    node = AgentNode(profile, robot, context)
    folder = new_session_dir(session_root, f"{profile.name}-agent-{robot}")
    recorder = SessionRecorder(
        folder, profile, "agent", {"robot": robot, "controlled": [robot], "leader_chain": "direct", **(session_meta or {})}
    )
    daemon = Daemon(
        profile, clock, source, links, controlled=[robot], leader_chain="direct", extra_stops=node.extra_stops,
        telemetry=[recorder, node], context=context, status=status, on_event=on_event,
        tick_hooks=[lambda k: daemon.request_stop(f"supervisor: {node.stop_requested}") if node.stop_requested else None],
    )
    node.has_state = lambda: robot in daemon.tick.state
    try:
        await node.open()
        if profile.agents.wait_for_start:
            await _wait_for_start(node, 3 * profile.drivers.preflight_timeout_s)
            if node.start_unix is not None:
                daemon.start_at = lambda: _tick_zero(node, profile.tick_s)
        outcome = await daemon.run()
    finally:
        await node.close()
    recorder.finalize(exit_code=outcome.exit_code, reason=outcome.reason, bus_drops=node.drops.counts)
    return outcome, folder
