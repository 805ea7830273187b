"""Supervisor mode of ``labctl run``: robots with agents are computed by their agents.

The supervisor computes nothing for them. It watches the agents' liveliness, collects their
telemetry into the same session recording (and Rerun view) as a central run, owns the e-stop
(published on ``labctl/<lab>/estop`` so every agent latches it) and the start/stop of the
experiment (``labctl/<lab>/control``), and reports which agents are alive. Robots without an
agent are still controlled centrally by the supervisor itself.

The newest control message is also served by a queryable on ``labctl/<lab>/control``, so an
agent restarted during the run learns the common start time and rejoins (KEYS.md).
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import orjson

from labctl.agents.bus import (
    AgentReport,
    DropCounter,
    DropFaults,
    agent_alive_key,
    agent_batch_key,
    agent_telemetry_key,
    control_key,
    decode_batch,
    decode_telemetry,
    release_node_session,
    robot_of_key,
)
from labctl.agents.node import bus_options
from labctl.core.control import ControlOutput
from labctl.core.formation import RobotResult
from labctl.profile import Profile
from labctl.runtime.control_tick import TickOutput
from labctl.runtime.registry import DriverContext
from labctl.runtime.safety import SafetyEvent

LINGER_S = 1.0
"""Longest wait at close [s] for the agents to leave after the stop (two of their control polls;
the stop put is repeated every ``LINGER_PUT_S`` meanwhile). With the undeclare (0.1 s) and the
session's close (0.3 s) it stays within the daemon's close budget (SHUTDOWN_BUDGET_S, 1.5 s),
past which the close would be abandoned and the session left open."""
LINGER_PUT_S = 0.1


def supervisor_timer(profile: Profile):
    """The ``labctl run`` timer when none is given: ``sleep`` when every robot's controller runs
    on an agent (the supervisor computes nothing, and a spinning wait takes 10 % of a core the
    agents share: measured with 30 robots, benchmarks/bench_agents.py), else ``spin``."""
    from labctl.runtime.clock import TimerMode

    robots = [r.name for r in profile.robots]
    on_agents = set(profile.agents.robots)
    return TimerMode.sleep if robots and all(r in on_agents for r in robots) else TimerMode.spin


UNKNOWN_AGENT = "agent token for unknown robot"


class AgentSupervisor:
    """The supervisor's side of the agents' bus. Its drops (fixed causes, each reported once as
    a ``reject`` event) reach the run's fault totals through :attr:`faults` (``agents.<cause>``)."""

    def __init__(self, profile: Profile, context: DriverContext) -> None:
        self.profile = profile
        self.context = context
        self.lab = profile.agents.lab
        self.agents = list(profile.agents.robots)
        self._known = set(self.agents)
        self.options = bus_options(profile, supervisor=True)
        self.drops = DropCounter()
        self.faults = DropFaults("agents", self.drops)
        """Give it to the daemon as a telemetry consumer: its drops then count in the run's faults."""
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self.reports: dict[str, AgentReport] = {}
        self.report_times: dict[str, float] = {}
        self.lost: list[tuple[float, str]] = []
        self.started = False
        self.start_unix: float | None = None
        """The experiment's tick 0 as published to the agents [s, Unix time]."""
        self._last_tick: dict[str, int] = {}
        self._lock = threading.Lock()
        self._session = None
        self._closed = False
        """Set first thing at close: Zenoh's threads may still call in (even while the
        interpreter exits, after a close that timed out); every callback then returns at once."""
        self._declared: list[Any] = []
        self._events: list[tuple[str, str | None, str]] = []
        self._control = orjson.dumps({"run": False, "reason": "supervisor: not started yet", "by": "supervisor"})
        self.control_queries = 0

    async def open(self) -> None:
        from labctl.drivers.zenoh_bus.session import pool_of

        self._session = await pool_of(self.context.shared).acquire(self.options)
        s = self._session
        self._declared.append(
            s.liveliness().declare_subscriber(agent_alive_key(self.lab, "*"), self._on_alive, history=True)
        )
        self._declared.append(s.declare_subscriber(agent_telemetry_key(self.lab, "*"), self._on_telemetry))
        if self.profile.agents.access_control is None:  # with it, one robot per agent process: no batches
            self._declared.append(s.declare_subscriber(agent_batch_key(self.lab, "*"), self._on_batch))
        self._declared.append(s.declare_queryable(control_key(self.lab), self._on_control_query))

    def _on_control_query(self, query) -> None:
        """Answer with the newest control message (Zenoh's thread; one small reply)."""
        if self._closed:
            return
        import zenoh

        self.control_queries += 1
        try:
            query.reply(control_key(self.lab), self._control)
        except zenoh.ZError:
            self.drops.drop("control query reply failed")

    def _on_alive(self, sample) -> None:
        if self._closed:
            return
        import zenoh

        robot = robot_of_key(sample.key_expr)
        if robot not in self._known:  # its token's end is no event either (a peer could grow the lists)
            if sample.kind == zenoh.SampleKind.PUT:
                self.drops.drop(UNKNOWN_AGENT)
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(robot)
                self.ever_alive.add(robot)
                self._events.append(("agent_alive", robot, "liveliness token declared"))
            else:
                self.alive.discard(robot)
                self.lost.append((time.monotonic(), robot))
                self._events.append(("agent_lost", robot, "liveliness token dropped (agent died or cut off)"))

    def _on_telemetry(self, sample) -> None:
        session = self._session
        if session is None or self._closed:  # a sample that raced the close
            return
        robot = robot_of_key(sample.key_expr)
        local = session.new_timestamp().get_time_as_ntp64().as_nanos()
        report = decode_telemetry(
            bytes(sample.payload), robot, self._known, self._last_tick, local,
            self.profile.agents.future_tolerance_s, self.drops,
        )
        if report is not None:
            self._store([report])

    def _on_batch(self, sample) -> None:
        """An agent process's telemetry batch (bus.decode_batch), stored report by report."""
        session = self._session
        if session is None or self._closed:
            return
        local = session.new_timestamp().get_time_as_ntp64().as_nanos()
        reports = decode_batch(
            bytes(sample.payload), robot_of_key(sample.key_expr), self._known, self._last_tick, local,
            self.profile.agents.future_tolerance_s, self.drops,
        )
        self._store(reports)

    def _store(self, reports: list[AgentReport]) -> None:
        now = time.monotonic()
        with self._lock:
            for report in reports:
                self._last_tick[report.robot] = report.tick
                self.reports[report.robot] = report
                self.report_times[report.robot] = now

    def preflight(self) -> str | None:
        """None when every agent is alive, else what is missing."""
        missing = [r for r in self.agents if r not in self.alive]
        return None if not missing else f"agents not alive: {', '.join(missing)}"

    def publish_control(self, run: bool, reason: str) -> None:
        session = self._session
        if session is not None:
            self._control = orjson.dumps({"run": run, "reason": reason, "by": "supervisor"})
            self._put(session, control_key(self.lab), self._control)
            self.started = self.started or run

    def _put(self, session, key: str, payload: bytes) -> None:
        """One put that never blocks the loop (DROP: a peer that stops reading loses it)."""
        import zenoh

        try:
            session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError:
            self.drops.drop(f"put on {key} failed")

    def publish_estop(self, active: bool, reason: str) -> None:
        session = self._session
        if session is not None:
            payload = orjson.dumps({"active": active, "reason": reason, "by": "supervisor"})
            self._put(session, f"labctl/{self.lab}/estop", payload)

    def start_at(self, lead_s: float = 1.0) -> float:
        """After pre-flight (every agent alive): publish the experiment start ``lead_s`` ahead as
        Unix time; return it on this process's monotonic clock (the supervisor's tick 0)."""
        start_unix = self.start_unix = time.time() + lead_s
        payload = {"run": True, "start_unix": start_unix, "reason": "supervisor: all agents alive", "by": "supervisor"}
        self._control = orjson.dumps(payload)
        session = self._session
        if session is not None:
            self._put(session, control_key(self.lab), self._control)
        self.started = True
        return time.monotonic() + lead_s

    def drain_events(self, tick: int, time_s: float) -> list[SafetyEvent]:
        with self._lock:
            events, self._events = self._events, []
        causes = self.drops.new_causes()
        out = [SafetyEvent(tick, time_s, kind, robot, reason) for kind, robot, reason in events]
        out += [SafetyEvent(tick, time_s, "reject", None, cause) for cause in causes]
        return out

    def merge(self, out: TickOutput) -> TickOutput:
        """The supervisor's tick with the agents' newest reports filled in (for recording and Rerun)."""
        with self._lock:
            reports = dict(self.reports)
        results = dict(out.results)
        applied = dict(out.applied)
        fresh = dict(out.fresh)
        for robot, rep in reports.items():
            d = rep.data
            applied[robot] = tuple(d["applied"])
            if d.get("pose") is not None and robot not in fresh:
                from labctl.core.kinematics import Pose

                fresh[robot] = Pose(*d["pose"])
            if "u" in d:
                output = ControlOutput(
                    tuple(d["u"]), tuple(d["e"]), tuple(d["z_hat"]), d["status"], ((0.0, 0.0), (0.0, 0.0)), tuple(d["ref"])
                )
                results[robot] = RobotResult(output, applied[robot], bool(d["sat"]), tuple(d["meas"]))
        events = list(out.events) + self.drain_events(out.tick, out.time_s)
        return TickOutput(out.tick, out.time_s, fresh, results, applied, events)

    def status(self) -> str:
        with self._lock:
            alive = sorted(self.alive)
        return f"agents alive: {', '.join(alive) or 'none'} of {', '.join(self.agents)}"

    async def close(self, linger_s: float = LINGER_S) -> None:
        """Undeclare (bounded: a stuck session is left to its pool) and release the session;
        after a stop, first wait up to ``linger_s`` [s] for every agent's token to go, so an
        agent that lost the stop put (DROP) still hears it, from the control queryable or the
        put repeated meanwhile."""
        deadline = time.monotonic() + linger_s
        next_put = time.monotonic() + LINGER_PUT_S
        while self.started and self.alive and not self._closed and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
            session = self._session
            if session is not None and time.monotonic() >= next_put:  # each put may be dropped (DROP): repeat it
                self._put(session, control_key(self.lab), self._control)
                next_put += LINGER_PUT_S
        self._closed = True
        declared, self._declared = list(self._declared), []
        session, self._session = self._session, None
        await release_node_session(self.context, self.options, session, declared, self.drops, "supervisor")
