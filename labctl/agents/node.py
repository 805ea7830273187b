"""An agent process's presence on the bus (:class:`AgentNode`): its robots' liveliness tokens and
telemetry, the supervisor's start/stop (a put, and the control queryable polled on a thread of
its own every ``CONTROL_QUERY_PERIOD_S``), and the leaders it follows in other agent processes.

Zenoh's callbacks and the poll thread only store into plain attributes; the tick reads them
(:meth:`AgentNode.extra_stops`, :meth:`AgentNode.end_reason`) and never blocks. The run around
it is :func:`labctl.agents.agent.run_agent`; the keys and payloads are :mod:`labctl.agents.bus`.

The supervisor's stop is one put that a congested link may drop (DROP congestion control: a
peer that stops reading never stalls the supervisor), so the agent also asks the supervisor's
queryable on ``labctl/<lab>/control`` every ``CONTROL_QUERY_PERIOD_S`` for the whole run (a
thread of its own, off the tick): a stop it missed arrives with the next reply, and a
supervisor that has answered nothing for ``agents.supervisor_timeout_s`` ends the run (robots
stopped, exit 4) instead of leaving the agent to run out its own duration.
An exception in the poll thread other than Zenoh's own ends the run too, at the next tick,
with that exception as its reason (:data:`POLL_FAILED`, exit 4, robots stopped): a thread that
ended silently would leave the agent to the supervisor timeout, with the wrong reason.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import orjson

from labctl.agents.bus import (
    AgentReport,
    DropCounter,
    agent_alive_key,
    agent_batch_key,
    agent_telemetry_key,
    control_key,
    decode_telemetry,
    encode_batch,
    encode_telemetry,
    release_node_session,
    robot_of_key,
)
from labctl.profile import Profile
from labctl.runtime.daemon import EXIT_FAULT
from labctl.runtime.ports import DriverError
from labctl.runtime.registry import DriverContext
from labctl.runtime.safety import LEADER_STOPPED
from labctl.telemetry import TelemetrySample

log = logging.getLogger(__name__)

LEADER_AGENT_LOST = "leader_agent_lost"
NOT_STARTED = "waiting_for_supervisor_start"
JOINING = "agent_joining"
LEADER_JOINING = "leader_agent_joining"
CONTROL_QUERY_PERIOD_S = 0.5
"""How often [s] an agent asks the supervisor's control queryable (start time, stop, presence)."""
SUPERVISOR_LOST = "supervisor unreachable"
OPEN_RETRY_S = 0.25
"""Pause [s] between attempts to reach the bus at start."""
BUS_NOT_UP = "bus not reachable yet at start (retried)"
POLL_FAILED = "control poll thread failed"
START_WAIT_FACTOR = 3
"""With ``wait_for_start`` the agent's pre-flight (poses, links, the supervisor's start) may take
this many ``drivers.preflight_timeout_s`` in all: its start wait deadline."""
START_NOT_FINITE = "control start_unix not a finite number"
START_TOO_FAR_AHEAD = "control start_unix too far ahead (beyond the agent's start wait)"
START_TOO_FAR_BEHIND = "control start_unix too far behind (an experiment that ended)"


def start_wait_s(profile: Profile) -> float:
    """The agent's start wait deadline [s]: how long its pre-flight waits for the start in all."""
    return START_WAIT_FACTOR * profile.drivers.preflight_timeout_s


def start_problem(start: object, now_unix: float, ahead_s: float, behind_s: float) -> str | None:
    """Why a control message's ``start_unix`` [s, Unix time] must not be used at ``now_unix``, or
    None: it must be a finite number at most ``ahead_s`` ahead (the agent would wait longer for
    it than its own start wait deadline: never ticking) and at most ``behind_s`` behind (a
    start longer ago than the run's duration is an experiment that has ended)."""
    if isinstance(start, bool) or not isinstance(start, (int, float)) or not math.isfinite(start):
        return START_NOT_FINITE
    if start - now_unix > ahead_s:
        return START_TOO_FAR_AHEAD
    if now_unix - start > behind_s:
        return START_TOO_FAR_BEHIND
    return None


def bus_options(profile: Profile, supervisor: bool = False):
    """The Zenoh session settings of agents (``agents.bus``) or of the supervisor (``agents.supervisor_bus``)."""
    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions

    raw = profile.agents.supervisor_bus if supervisor else profile.agents.bus
    data = dict(raw)
    data.setdefault("lab", profile.agents.lab)
    return ZenohSessionOptions.model_validate(data)


@dataclass
class LeaderWatch:
    """What this process knows of one leader whose controller runs in another agent process.
    Written on Zenoh's threads, read by the tick."""

    alive: bool = False
    report: AgentReport | None = None
    seen_at: float | None = None
    """When its last valid telemetry arrived [s, time.monotonic]."""

    def stop_reason(self, now: float, timeout_s: float) -> str | None:
        """Why its followers must stop at ``now`` [s], None when they may move (their own resume
        hold follows). A leader in its resume hold (``holding``) has no reason left: its followers'
        reason goes, as in one process (:mod:`labctl.runtime.safety`), so they wait out their
        holds with it instead of starting theirs when its hold ends (one more hold per process)."""
        if not self.alive or self.seen_at is None or now - self.seen_at > timeout_s:
            return LEADER_AGENT_LOST
        report = self.report
        if report is not None and report.data.get("holding") is True:
            return None
        if report is not None and JOINING in (report.data.get("stopped") or ()):
            return LEADER_JOINING
        if report is not None and report.data.get("stopped"):  # followers of a stopped robot stop
            return LEADER_STOPPED
        return None


class AgentNode:
    """One agent process's presence on the bus, for one or several robots. Callbacks store;
    the tick reads (never blocks).

    Each robot keeps its own keys (liveliness token, telemetry). A robot whose leader runs in
    another agent process watches that leader on the bus (its token, its telemetry, silence
    longer than ``agents.leader_timeout_s``); a robot whose leader is in this process reads it
    directly: the safety supervisor of the shared tick stops a follower on the tick its leader
    stops (:data:`labctl.runtime.safety.LEADER_STOPPED`). Either way every robot's controller
    uses only its own measurements (its pose and its leader's, eq. 3).
    """

    name = "agent-bus"
    queue_length = 400

    def __init__(self, profile: Profile, robots: list[str] | str, context: DriverContext) -> None:
        self.profile = profile
        self.robots = [robots] if isinstance(robots, str) else list(robots)
        self.context = context
        self.lab = profile.agents.lab
        leader_of = profile.graph().leader_of
        self.external_leader = {
            r: leader for r in self.robots
            if (leader := leader_of[r]) is not None and leader in profile.agents.robots and leader not in self.robots
        }
        """Robot → its leader, for robots whose leader's controller runs in another agent process."""
        self.leaders = {leader: LeaderWatch() for leader in self.external_leader.values()}
        watched = {leader_of[r] for r in profile.agents.robots if r not in self.robots}
        batched = [r for r in self.robots if r not in watched]
        self.batched = batched if len(batched) > 1 else []
        """Robots whose telemetry goes in one message per tick (``agent/<first>/batch``): no other agent process follows them."""
        self.solo = [r for r in self.robots if r not in self.batched]
        """Robots whose telemetry goes on their own key (followed from another agent process, or alone)."""
        self.followed = frozenset(r for r in self.robots if r in watched)
        """Robots another agent process follows: their telemetry says when they are in their resume hold."""
        self.holding: Callable[[], frozenset[str]] = frozenset
        """Robots in their resume hold after the tick just run (set by run_agent: the safety supervisor's)."""
        self._held: collections.deque[tuple[int, frozenset[str]]] = collections.deque(maxlen=self.queue_length)
        self._batch_publisher = None
        self.options = bus_options(profile)
        self.drops = DropCounter()
        self.started = not profile.agents.wait_for_start
        self.start_unix: float | None = None
        self.start_rejected: str | None = None
        """Why the last ``start_unix`` heard was refused (:func:`start_problem`), None if none was."""
        self.stop_requested: str | None = None
        self.heard_run = False
        """Whether the supervisor has said the experiment runs (only then is ``run: false`` a stop:
        before its start the supervisor answers ``run: false``, also to agents that do not wait)."""
        self.control_seen_at: float | None = None
        """When the last valid control message (put or query reply) arrived [s, time.monotonic]."""
        self.joining: set[str] = set()
        """Robots held until their controller has state (the agent started after the experiment's start)."""
        self.has_state: Callable[[str], bool] = lambda robot: True
        """Whether the controller has state for a robot (set by run_agent)."""
        self._session = None
        self._closed = False
        self._declared: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._last_tick: dict[str, int] = {}
        self._poll_stop = threading.Event()
        self._poller: threading.Thread | None = None
        self.poll_failure: str | None = None
        """Why the control poll thread ended by an exception (None while it runs or after a normal end)."""

    async def open(self, timeout_s: float = 0.0) -> None:
        """Open the bus session, retrying for up to ``timeout_s`` [s] while its endpoint cannot
        be reached (the supervisor's router may come up after its agents), and declare the keys
        (:meth:`declare`)."""
        await self.open_session(timeout_s)
        self.declare()

    async def open_session(self, timeout_s: float = 0.0) -> None:
        """Only the session of :meth:`open` (this starts Zenoh's network threads)."""
        from labctl.drivers.zenoh_bus.session import pool_of

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._session = await pool_of(self.context.shared).acquire(self.options)
                break
            except DriverError as exc:
                if time.monotonic() + OPEN_RETRY_S > deadline:
                    raise
                if BUS_NOT_UP not in self.drops.counts:
                    log.info("agent: %s; retrying for up to %.0f s", exc, timeout_s)
                self.drops.drop(BUS_NOT_UP)
                await asyncio.sleep(OPEN_RETRY_S)

    def declare(self) -> None:
        """Publishers and subscribers of :meth:`open` (Zenoh runs the callbacks on threads
        started here: they inherit this thread's scheduling policy and CPUs)."""
        s = self._session
        for robot in self.solo:
            self._publishers[robot] = s.declare_publisher(agent_telemetry_key(self.lab, robot))
            self._declared.append(self._publishers[robot])
        if self.batched:
            self._batch_publisher = s.declare_publisher(agent_batch_key(self.lab, self.batched[0]))
            self._declared.append(self._batch_publisher)
        self._declared.append(s.declare_subscriber(control_key(self.lab), self._on_control))
        for leader in self.leaders:
            self._declared.append(s.liveliness().declare_subscriber(
                agent_alive_key(self.lab, leader), self._on_leader_alive, history=True))
            self._declared.append(s.declare_subscriber(agent_telemetry_key(self.lab, leader), self._on_leader_telemetry))

    async def announce(self) -> None:
        """Declare each robot's liveliness token: this agent is ready (its drivers are open)."""
        session = self._session
        if session is None:
            return
        for robot in self.robots:
            self._declared.append(session.liveliness().declare_token(agent_alive_key(self.lab, robot)))

    def start_control_poll(self) -> None:
        """Ask the control queryable every ``CONTROL_QUERY_PERIOD_S`` on a thread of its own until :meth:`release`."""
        def poll() -> None:
            try:
                while not self._poll_stop.is_set():
                    self.query_control()
                    self._poll_stop.wait(CONTROL_QUERY_PERIOD_S)
            except Exception as exc:  # noqa: BLE001 - any end of this thread must end the run, with its reason
                log.exception("agent: %s", POLL_FAILED)
                self.poll_failure = f"{POLL_FAILED}: {type(exc).__name__}: {exc}"

        self._poller = threading.Thread(target=poll, name="agent-control-poll", daemon=True)
        self._poller.start()

    def end_reason(self, now: float) -> tuple[str, int] | None:
        """Why the run must end at ``now`` [s, monotonic] and its exit code, None while it goes on:
        the control poll thread failed (:data:`EXIT_FAULT`), the supervisor stopped the experiment
        (0), or after the start it has been silent longer than ``agents.supervisor_timeout_s``
        (:data:`EXIT_FAULT`)."""
        if self.poll_failure:
            return self.poll_failure, EXIT_FAULT
        if self.stop_requested:
            return _from_supervisor(self.stop_requested), 0
        seen, timeout = self.control_seen_at, self.profile.agents.supervisor_timeout_s
        if self.started and seen is not None and now - seen > timeout:
            return f"{SUPERVISOR_LOST}: no control reply for {now - seen:.1f} s (agents.supervisor_timeout_s {timeout:g} s)", EXIT_FAULT
        return None

    def query_control(self) -> None:
        """Ask the supervisor's control queryable for the experiment's state (the reply comes
        on Zenoh's thread; never blocks: a full queue drops the query, the next one follows)."""
        import zenoh

        session = self._session
        if session is None or self._closed:
            return
        try:
            session.get(
                control_key(self.lab), self._on_control_reply, timeout=CONTROL_QUERY_PERIOD_S,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        except zenoh.ZError:
            self.drops.drop("control query failed")

    def _on_control_reply(self, reply) -> None:
        if self._closed:
            return
        sample = reply.ok
        if sample is None:
            self.drops.drop("control query answered with an error")
            return
        self._on_control(sample)

    def _on_control(self, sample) -> None:
        if self._closed:  # Zenoh's threads may call in after close, even while the interpreter exits
            return
        try:
            data = orjson.loads(bytes(sample.payload))
            run = bool(data["run"])
        except (orjson.JSONDecodeError, KeyError, TypeError):
            self.drops.drop("undecodable control payload")
            return
        self.control_seen_at = time.monotonic()
        if run:
            self.started = self.heard_run = True
            start = data.get("start_unix")
            problem = start_problem(start, time.time(), start_wait_s(self.profile), self.profile.duration_s)
            if problem is None:
                self.start_unix = float(start)
            elif start is not None:
                self.start_rejected = problem
                self.drops.drop(problem)
        elif self.heard_run:
            self.stop_requested = str(data.get("reason", "supervisor stopped the experiment"))

    def _on_leader_alive(self, sample) -> None:
        if self._closed:
            return
        import zenoh

        watch = self.leaders.get(robot_of_key(sample.key_expr))
        if watch is not None:
            watch.alive = sample.kind == zenoh.SampleKind.PUT

    def _on_leader_telemetry(self, sample) -> None:
        session = self._session
        if session is None or self._closed:  # a sample that raced the close
            return
        leader = robot_of_key(sample.key_expr)
        watch = self.leaders.get(leader)
        if watch is None:
            self.drops.drop("telemetry from a robot that no robot here follows")
            return
        local = session.new_timestamp().get_time_as_ntp64().as_nanos()
        report = decode_telemetry(
            bytes(sample.payload), leader, {leader}, self._last_tick, local,
            self.profile.agents.future_tolerance_s, self.drops,
        )
        if report is not None:
            self._last_tick[leader] = report.tick
            watch.report = report
            watch.seen_at = time.monotonic()

    def mark_joining(self) -> None:
        """Hold every robot of this process until its controller has state (a late join)."""
        self.joining = set(self.robots)

    def extra_stops(self, k: int) -> dict[str, str] | None:
        """Stops decided on the bus for this tick, per robot (read by the tick, never blocks)."""
        if not self.started:
            return dict.fromkeys(self.robots, NOT_STARTED)
        stops: dict[str, str] = {}
        if self.joining:  # a robot's own state first: its leader's reasons follow once it has one
            self.joining = {r for r in self.joining if not self.has_state(r)}
            stops.update(dict.fromkeys(self.joining, JOINING))
        now = time.monotonic()
        timeout = self.profile.agents.leader_timeout_s
        for robot, leader in self.external_leader.items():
            if robot not in stops and (reason := self.leaders[leader].stop_reason(now, timeout)) is not None:
                stops[robot] = reason
        return stops or None

    def note_tick(self, out):
        """After tick ``out.tick`` (on the tick, the daemon's ``merge_out``): remember which followed
        robots are in their resume hold, for their telemetry. Nothing while no robot is stopped."""
        if out.stopped and self.followed:
            held = self.holding() & self.followed
            if held:
                self._held.append((out.tick, held))
        return out

    def _held_at(self, tick: int) -> frozenset[str]:
        """The robots noted in their resume hold after ``tick`` (older notes are dropped: ticks come in order)."""
        held = self._held
        while held and held[0][0] < tick:
            held.popleft()
        if held and held[0][0] == tick:
            return held.popleft()[1]
        return frozenset()

    # TelemetryConsumer: publish each tick off the tick path: a robot another agent process follows
    # on its own key, the others in one batch (one put per tick instead of one per robot)
    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        session = self._session
        if session is None:
            return
        batch = self._batch_publisher
        for s in samples:
            hlc = session.new_timestamp().get_time_as_ntp64().as_nanos()
            held = self._held_at(s.tick)
            for robot, publisher in self._publishers.items():
                publisher.put(encode_telemetry(robot, hlc, s, (robot in held) if robot in self.followed else None))
            if batch is not None:
                batch.put(encode_batch(self.batched, hlc, s))

    def close(self) -> None:
        """TelemetryConsumer close: nothing here (the bus session is released by :meth:`release`)."""

    async def release(self) -> None:
        """Undeclare (bounded: a stuck session is left to its pool) and release the session."""
        self._closed = True
        self._poll_stop.set()
        if self._poller is not None:
            await asyncio.to_thread(self._poller.join, 2 * CONTROL_QUERY_PERIOD_S)
        declared, self._declared = list(self._declared), []
        session, self._session = self._session, None
        self._publishers = {}
        self._batch_publisher = None
        await release_node_session(self.context, self.options, session, declared, self.drops, "agent")


def _from_supervisor(reason: str) -> str:
    """The supervisor's stop reason as the agent's run ends with it (its reasons name it already)."""
    return reason if reason.startswith("supervisor") else f"supervisor: {reason}"
