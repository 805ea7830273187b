"""``labctl agent PROFILE --robot NAME [--robot NAME …]``: robots' controllers in one agent process.

The agent runs the same tick engine, ControlTick and safety supervisor as the daemon, for its
own robots only (``controlled = robots``, leader chain 'direct': each needs its own pose and its
leader's), one tick for all of them. Poses come from the profile's pose source (Zenoh in a
distributed lab), commands go to each robot's own link (any driver). On the bus
(labctl.agents.bus) each robot declares its liveliness token and its telemetry goes out every
tick (on its own key when another agent process follows it, else in the process's one batch
message); the process follows the supervisor's start/stop; a robot whose leader runs in another
agent process stops when that leader's agent is gone or silent longer than
``agents.leader_timeout_s`` (:class:`AgentNode`). It writes its own session, which
``labctl replay`` verifies bit for bit like any other.

The supervisor's stop is one put that a congested link may drop (DROP congestion control: a
peer that stops reading never stalls the supervisor), so the agent also asks the supervisor's
queryable on ``labctl/<lab>/control`` every ``CONTROL_QUERY_PERIOD_S`` for the whole run (a
thread of its own, off the tick): a stop it missed arrives with the next reply, and a
supervisor that has answered nothing for ``agents.supervisor_timeout_s`` ends the run (robots
stopped, exit 4) instead of leaving the agent to run out its own duration.

Joining a running experiment (an agent restarted mid-run): the same replies carry the
experiment's start time, so its ticks keep the common index
``k = (t − start)/h``. While its controller has no state for a robot (observers initialised
from fresh poses) that robot is held stopped (``agent_joining``); its followers hold theirs
while it reports that reason (``leader_agent_joining``; in the same process they stop with it,
``leader_stopped``). All then resume through the safety supervisor's normal rule
(``resume_hold_s`` of all clear).

Robots in one process share one reference clock τ (ControlTick's: it pauses while any of them
is stopped, as in the central daemon); robots in separate processes each have their own.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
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
from labctl.errors import ProfileError
from labctl.profile import Profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.daemon import EXIT_FAULT, Daemon, RunOutcome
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


@dataclass
class LeaderWatch:
    """What this process knows of one leader whose controller runs in another agent process.
    Written on Zenoh's threads, read by the tick."""

    alive: bool = False
    report: AgentReport | None = None
    seen_at: float | None = None
    """When its last valid telemetry arrived [s, time.monotonic]."""

    def stop_reason(self, now: float, timeout_s: float) -> str | None:
        """Why its followers must stop at ``now`` [s], None when they may move."""
        if not self.alive or self.seen_at is None or now - self.seen_at > timeout_s:
            return LEADER_AGENT_LOST
        report = self.report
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
        self._batch_publisher = None
        self.options = bus_options(profile)
        self.drops = DropCounter()
        self.started = not profile.agents.wait_for_start
        self.start_unix: float | None = None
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
            while not self._poll_stop.is_set():
                self.query_control()
                self._poll_stop.wait(CONTROL_QUERY_PERIOD_S)

        self._poller = threading.Thread(target=poll, name="agent-control-poll", daemon=True)
        self._poller.start()

    def end_reason(self, now: float) -> tuple[str, int] | None:
        """Why the run must end at ``now`` [s, monotonic] and its exit code, None while it goes on:
        the supervisor stopped the experiment (0), or after the start it has been silent longer
        than ``agents.supervisor_timeout_s`` (:data:`EXIT_FAULT`)."""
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
            if isinstance(start, (int, float)):
                self.start_unix = float(start)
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
            self.drops.drop(f"telemetry from robot {leader!r} that no robot here follows")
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

    # TelemetryConsumer: publish each tick off the tick path: a robot another agent process follows
    # on its own key, the others in one batch (one put per tick instead of one per robot)
    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        session = self._session
        if session is None:
            return
        batch = self._batch_publisher
        for s in samples:
            hlc = session.new_timestamp().get_time_as_ntp64().as_nanos()
            for robot, publisher in self._publishers.items():
                publisher.put(encode_telemetry(robot, hlc, s))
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


class StartWait:
    """The agent's pre-flight condition "the supervisor gave the start time" (the node's control
    poll asks for it). A stop from the supervisor that arrives meanwhile (the experiment ended
    before this agent was ready) is passed to ``request_stop`` at once, instead of waiting out
    the pre-flight."""

    def __init__(self, node: AgentNode, request_stop: Callable[[str], None]) -> None:
        self.node = node
        self.request_stop = request_stop

    def __call__(self) -> str | None:
        if self.node.stop_requested:
            self.request_stop(_from_supervisor(self.node.stop_requested))
        if self.node.start_unix is not None:
            return None
        return "no start time from the supervisor yet"


def _from_supervisor(reason: str) -> str:
    """The supervisor's stop reason as the agent's run ends with it (its reasons name it already)."""
    return reason if reason.startswith("supervisor") else f"supervisor: {reason}"


def _tick_zero(node: AgentNode, tick_s: float) -> float:
    """Tick 0 of the experiment on this process's monotonic clock [s]; marks a late join
    (tick 0 more than a tick ago) so the robots are held until their controller has state."""
    start = time.monotonic() + (node.start_unix - time.time())
    if start < time.monotonic() - tick_s:
        node.mark_joining()
    return start


def agent_folder_name(profile_name: str, robots: list[str]) -> str:
    """The session folder stem of an agent: its robots, the first and a count beyond three."""
    names = "-".join(robots) if len(robots) <= 3 else f"{robots[0]}-and-{len(robots) - 1}-more"
    return f"{profile_name}-agent-{names}"


async def run_agent(profile: Profile, robots: list[str] | str, clock, session_root: Path, status=None, on_event=None,
                    session_meta=None, on_bus_open: Callable[[], None] | None = None) -> tuple[RunOutcome, Path]:
    """Run one agent process for ``robots`` (one tick for all of them) until the profile's
    duration ends, the supervisor stops it, or a signal; ``session_meta``: extra session.json
    keys (e.g. the CLI's security review); ``on_bus_open()``: called once the bus session is
    open, before its subscribers and the drivers (the CLI raises the tick thread to SCHED_FIFO
    and pins it there: Zenoh's network threads, started by the first open, keep the normal
    policy and every CPU; the Python callback threads, started later, inherit the tick's
    policy so none holds the GIL at a lower priority than the tick).

    Start: the bus session opens first (retried while the supervisor's router is not up yet,
    for ``drivers.preflight_timeout_s``), then the drivers; only then does each robot declare
    its liveliness token, so the supervisor's "every agent alive" means every agent is ready
    and its start lead covers only the pose check. Pre-flight then waits for poses, links and
    the supervisor's start time (with ``wait_for_start``: 3 × ``preflight_timeout_s`` in all).
    """
    from labctl.agents.access import install_agent_access
    from labctl.session.format import new_session_dir
    from labctl.session.recorder import SessionRecorder

    robots = [robots] if isinstance(robots, str) else list(dict.fromkeys(robots))
    unknown = [r for r in robots if r not in profile.agents.robots]
    if not robots or unknown:
        raise ProfileError(f"--robot {', '.join(unknown) or '(none)'}: not in agents.robots {profile.agents.robots}")
    profile = agent_profile(profile)
    if profile.agents.access_control is not None and len(robots) > 1:
        raise ProfileError("agents.access_control: one robot per agent process (each agent authenticates as its robot); "
                           f"got --robot {', '.join(robots)}")
    source, links, context = build_drivers(profile, clock, robots=robots)
    install_agent_access(profile, context.shared, robots[0])
    node = AgentNode(profile, robots, context)
    folder = new_session_dir(session_root, agent_folder_name(profile.name, robots))
    single = {"robot": robots[0]} if len(robots) == 1 else {}
    recorder = SessionRecorder(
        folder, profile, "agent", {**single, "controlled": robots, "leader_chain": "direct", **(session_meta or {})}
    )
    wait = profile.agents.wait_for_start
    run_profile = profile
    if wait:  # the supervisor's start is one more pre-flight condition: as long as before for it
        drivers = profile.drivers.model_copy(update={"preflight_timeout_s": 3 * profile.drivers.preflight_timeout_s})
        run_profile = profile.model_copy(update={"drivers": drivers})
    daemon = Daemon(
        run_profile, clock, source, links, controlled=robots, leader_chain="direct", extra_stops=node.extra_stops,
        telemetry=[recorder, node], context=context, status=status, on_event=on_event,
        tick_hooks=[lambda k: daemon.request_stop(*end) if (end := node.end_reason(time.monotonic())) else None],
        preflight_checks=[StartWait(node, lambda reason: daemon.request_stop(reason))] if wait else None,
        open_extra=node.announce,
        start_at=(lambda: _tick_zero(node, profile.tick_s)) if wait else None,
    )
    node.has_state = lambda robot: robot in daemon.tick.state
    try:
        await node.open_session(profile.drivers.preflight_timeout_s)
        if on_bus_open is not None:
            on_bus_open()
        node.declare()
        node.start_control_poll()
        outcome = await daemon.run()
    finally:
        await node.release()
    if node.start_unix is not None:
        recorder.meta["start_unix"] = node.start_unix  # the supervisor's run this agent took part in
    recorder.finalize(exit_code=outcome.exit_code, reason=outcome.reason, bus_drops=node.drops.counts,
                      ticks_stats=None if outcome.stats is None else asdict(outcome.stats))
    return outcome, folder
