"""``labctl agent PROFILE --robot NAME [--robot NAME …]``: robots' controllers in one agent process.

The agent runs the same tick engine, ControlTick and safety supervisor as the daemon, for its
own robots only (``controlled = robots``, leader chain 'direct': each needs its own pose and its
leader's), one tick for all of them. Poses come from the profile's pose source (Zenoh in a
distributed lab), commands go to each robot's own link (any driver). On the bus
(labctl.agents.bus) each robot declares its liveliness token and its telemetry goes out every
tick (on its own key when another agent process follows it, else in the process's one batch
message); the process follows the supervisor's start/stop; a robot whose leader runs in another
agent process stops when that leader's agent is gone or silent longer than
``agents.leader_timeout_s`` (:class:`labctl.agents.node.AgentNode`, its presence on the bus). It writes its own session, which
``labctl replay`` verifies bit for bit like any other.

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

import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from labctl.agents.node import (  # noqa: F401 - the node's names, as callers import them from here
    JOINING,
    LEADER_AGENT_LOST,
    LEADER_JOINING,
    NOT_STARTED,
    SUPERVISOR_LOST,
    AgentNode,
    bus_options,
    start_wait_s,
)
from labctl.errors import ProfileError
from labctl.profile import Profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.daemon import Daemon, RunOutcome


def agent_profile(profile: Profile) -> Profile:
    """The profile as an agent uses it: ``agents.drivers`` in place of ``drivers`` when given,
    and its Zenoh links ``express: false`` unless they say otherwise (:func:`queued_links`)."""
    drivers = profile.drivers if profile.agents.drivers is None else profile.agents.drivers
    drivers = queued_links(drivers)
    return profile if drivers is profile.drivers else profile.model_copy(update={"drivers": drivers})


def queued_links(drivers):
    """``drivers`` with every Zenoh link that does not set ``express`` set to ``express: false``:
    an express put costs 45–80 µs against 8–10 µs at the same latency (measured,
    ``ZenohLinkOptions.express``), and an agent puts one command per robot every tick on a host
    it shares with other agents."""
    def queued(section):
        if section.driver != "zenoh" or "express" in (section.model_extra or {}):
            return section
        return section.model_copy(update={"express": False})

    default, links = queued(drivers.default_link), [queued(link) for link in drivers.links]
    if default is drivers.default_link and all(a is b for a, b in zip(links, drivers.links)):
        return drivers
    return drivers.model_copy(update={"default_link": default, "links": links})


class StartWait:
    """The agent's pre-flight condition "the supervisor gave the start time" (the node's control
    poll asks for it). A stop from the supervisor that arrives meanwhile (the experiment ended
    before this agent was ready) or a failed poll thread is passed to ``request_stop(reason,
    exit code)`` at once, instead of waiting out the pre-flight."""

    def __init__(self, node: AgentNode, request_stop: Callable[[str, int], None]) -> None:
        self.node = node
        self.request_stop = request_stop

    def __call__(self) -> str | None:
        if self.node.poll_failure or self.node.stop_requested:
            self.request_stop(*self.node.end_reason(time.monotonic()))
        if self.node.start_unix is not None:
            return None
        rejected = self.node.start_rejected
        return "no start time from the supervisor yet" + (f" (refused: {rejected})" if rejected else "")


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
        drivers = profile.drivers.model_copy(update={"preflight_timeout_s": start_wait_s(profile)})
        run_profile = profile.model_copy(update={"drivers": drivers})
    daemon = Daemon(
        run_profile, clock, source, links, controlled=robots, leader_chain="direct", extra_stops=node.extra_stops,
        telemetry=[recorder, node], context=context, status=status, on_event=on_event,
        tick_hooks=[lambda k: daemon.request_stop(*end) if (end := node.end_reason(time.monotonic())) else None],
        preflight_checks=[StartWait(node, lambda reason, code: daemon.request_stop(reason, code))] if wait else None,
        open_extra=node.announce,
        start_at=(lambda: _tick_zero(node, profile.tick_s)) if wait else None, merge_out=node.note_tick,
    )
    node.has_state = lambda robot: robot in daemon.tick.state
    node.holding = daemon.tick.supervisor.holding_robots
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
