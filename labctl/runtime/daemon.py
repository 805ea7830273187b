"""The daemon: drivers + ControlTick on the tick engine, with a lifecycle that always stops robots.

Lifecycle of :meth:`Daemon.run`:

1. open the pose source and every link (a driver that cannot work → exit 3, nothing moved);
2. pre-flight: wait (bounded) until every robot's body is tracked and every link is up, and
   say what is missing (→ exit 3);
3. tick at ``t0 + k·h`` until the duration ends (exit 0), SIGINT (130), SIGTERM (143), or an
   exception in the tick or any task (exit 4);
4. whatever happened: a stop command to every robot, links and pose source closed
   concurrently under one deadline (:data:`labctl.runtime.shutdown.SHUTDOWN_BUDGET_S`), the
   run log flushed.

The phases before the first tick are :mod:`labctl.runtime.startup`'s, the ones after the last
:mod:`labctl.runtime.shutdown`'s, how a run ended (exit codes, :class:`RunOutcome`)
:mod:`labctl.runtime.outcome`'s; this module holds the tick and the order of the phases.

SIGINT/SIGTERM are honoured in every phase: opening and pre-flight are raced against the
stop request and cancelled at once (a driver stuck in ``open`` cannot hold the process),
the tick loop stops at the next tick boundary, and closing never waits past its budget.

Nothing in a tick waits on I/O: the tick reads the newest frame, computes, and queues one
command per robot on its link; printing, keyboard and signals run in other tasks. Fault
counters of every adapter (``fault_counts()``), the supervisor's rejections and telemetry
drops are totalled off the tick (:meth:`Daemon.fault_counts`) about twice a second into the
telemetry samples and at the end into :attr:`RunOutcome.faults`.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import signal
import sys
import time
from typing import Awaitable, Callable, Mapping

from labctl.errors import ProfileError
from labctl.profile import Profile
from labctl.runlog import RunLogBuilder
from labctl.runtime.assembly import estop_watchers
from labctl.runtime.clock import Clock
from labctl.runtime.control_tick import ControlTick, TickOutput
from labctl.runtime.operator import StatusLine, keyboard_loop
from labctl.runtime.outcome import EXIT_FAULT, EXIT_OK, EXIT_PREFLIGHT, EXIT_SIGINT, EXIT_SIGTERM, RunOutcome
from labctl.runtime.ports import PoseFrame, PoseSource, RobotLink, fault_counts_of
from labctl.runtime.registry import DriverContext
from labctl.runtime.safety import SafetyEvent
from labctl.runtime.shutdown import close_within, stop_every_link
from labctl.runtime.startup import needed_bodies, open_drivers, preflight, unless_stopped
from labctl.runtime.threads import DaemonThreadExecutor
from labctl.runtime.tick_engine import TickEngine
from labctl.telemetry import TelemetryConsumer, TelemetryHub, TelemetrySample

__all__ = [  # the exit codes and the outcome stay importable from here: most callers take them with Daemon
    "EXIT_FAULT",
    "EXIT_OK",
    "EXIT_PREFLIGHT",
    "EXIT_SIGINT",
    "EXIT_SIGTERM",
    "Daemon",
    "RunOutcome",
]

FAULTS_EVERY_S = 0.5
"""Fault totals are gathered off the tick and attached to a telemetry sample this often [s]."""
DRAIN_EVERY_TICKS = 4
"""Telemetry consumers get a slice right after every 4th tick (20 ms at 5 ms), when the most
time is left before the next deadline; the hub's own loop is only a backstop."""


class Daemon:
    """One run of a profile with the given pose source and links on the given clock."""

    def __init__(
        self,
        profile: Profile,
        clock: Clock,
        source: PoseSource,
        links: Mapping[str, RobotLink],
        *,
        dry_run: bool = False,
        status: Callable[[StatusLine], None] | None = None,
        status_period_s: float = 0.5,
        install_signal_handlers: bool = True,
        keyboard: bool = False,
        on_event: Callable[[SafetyEvent], None] | None = None,
        telemetry: list[TelemetryConsumer] | None = None,
        context: DriverContext | None = None,
        controlled: list[str] | None = None,
        leader_chain: str = "full",
        extra_stops: Callable[[int], Mapping[str, str] | None] | None = None,
        tick_hooks: list[Callable[[int], None]] | None = None,
        merge_out: Callable[[TickOutput], TickOutput] | None = None,
        preflight_checks: list[Callable[[], str | None]] | None = None,
        on_estop: Callable[[bool, str], None] | None = None,
        start_at: Callable[[], float | None] | None = None,
        open_extra: Callable[[], Awaitable[None]] | None = None,
        close_extra: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        """``controlled``: robots this daemon commands (default all; an agent: its own robot);
        ``extra_stops(k)``: stops decided outside the supervisor (e.g. leader agent lost);
        ``tick_hooks``: called with k at the start of every tick (must not block);
        ``merge_out``: completes a tick's output for recording (the supervisor adds its agents');
        ``preflight_checks``: more pre-flight conditions (None = ok, else what is missing);
        ``on_estop(active, reason)``: told of local e-stop/clear requests (to publish them);
        ``start_at()``: called after pre-flight, returns the clock time of tick 0 (None: now);
        ``open_extra()`` / ``close_extra()``: more resources opened after the drivers (inside the
        signal-honouring open phase) and closed with them (inside the shutdown budget)."""
        self.profile = profile
        self.clock = clock
        self.source = source
        self.links = dict(links)
        self.dry_run = dry_run
        self.status = status
        self.status_period_s = status_period_s
        self.install_signal_handlers = install_signal_handlers
        self.keyboard = keyboard
        self.on_event = on_event
        self.tick = ControlTick(profile, controlled, leader_chain)
        self.extra_stops = extra_stops
        self.merge_out = merge_out
        self.preflight_checks = list(preflight_checks or [])
        self.on_estop = on_estop
        self.start_at = start_at
        self.open_extra = open_extra
        self.close_extra = close_extra
        self.telemetry = TelemetryHub(list(telemetry or []))
        self.context = context
        self._estop_watchers: list = []
        self._pending_publish: list[tuple[bool, str]] = []
        self._pending_events: list[SafetyEvent] = []
        self.names = list(self.tick.supervisor.robots)
        missing = [n for n in self.names if n not in self.links]
        if missing:
            raise ProfileError(f"robots without a link: {missing}")
        self.log = RunLogBuilder(list(self.tick.graph.order), dict(self.tick.graph.leader_of), profile.controller, profile.tick_s)
        self.events: list[SafetyEvent] = []
        self._hooks = [h for h in [getattr(source, "on_tick", None)] if h is not None]
        self._hooks += [h for h in (getattr(link, "on_tick", None) for link in self.links.values()) if h is not None]
        self._hooks += list(tick_hooks or [])
        self._body_to_robot = {profile.body_of(n): n for n in self.tick.graph.order}
        self._rename = any(b != r for b, r in self._body_to_robot.items())
        self._stop = asyncio.Event()
        self._stop_reason: tuple[int, str] | None = None
        self._last_out: TickOutput | None = None
        self._k = 0
        self._requests: list[tuple[str, str]] = []
        self._engine: TickEngine | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._faults_every = max(1, int(round(FAULTS_EVERY_S / self.tick.h)))
        self._faults_pending: dict[str, int] | None = None
        self._stop_requested_at: float | None = None
        self._closing: asyncio.Event | None = None

    # -- control from outside the tick (signals, keyboard, tests) -------------------------
    def request_stop(self, reason: str, exit_code: int = EXIT_OK) -> None:
        """End the run at the next tick boundary (first reason wins)."""
        if self._stop_reason is None:
            self._stop_reason = (exit_code, reason)
        if self._stop_requested_at is None:
            self._stop_requested_at = time.monotonic()
        elif self._closing is not None:
            self._closing.set()  # asked again while closing: abandon what has not closed yet
        self._stop.set()

    def estop(self, reason: str = "programmatic") -> None:
        """Latch the e-stop (applied at the next tick)."""
        self._requests.append(("estop", reason))

    def clear_estop(self, reason: str = "programmatic") -> None:
        """Clear the e-stop and every latched stop (applied at the next tick)."""
        self._requests.append(("clear", reason))

    # -- the tick ----------------------------------------------------------------------
    def _frame(self) -> PoseFrame | None:
        frame = self.source.latest()
        if frame is None or not self._rename:
            return frame
        rename = self._body_to_robot
        poses = {rename.get(body, body): pose for body, pose in frame.poses.items()}
        stamps = None if frame.stamps is None else {rename.get(b, b): st for b, st in frame.stamps.items()}
        return frame._replace(poses=poses, stamps=stamps)

    def _on_tick(self, k: int, lateness_s: float) -> None:
        started = time.perf_counter()
        now = self.clock.now()
        self._k = k
        for hook in self._hooks:
            hook(k)
        supervisor = self.tick.supervisor
        requests: tuple[tuple[str, str], ...] = ()
        local = bool(self._requests)
        if local:  # the watchers answer the e-stop state the supervisor ends up with (a watcher's poll overrides)
            kind, reason = self._requests[-1]
            for watcher in self._estop_watchers:
                watcher.took_other(kind == "estop", reason)
        for watcher in self._estop_watchers:
            for state in watcher.poll():
                by = getattr(state, "by", "") or "bus"
                self._requests.append(("estop" if state.active else "clear", f"{state.reason or 'e-stop key'} (by {by})"))
        if self._requests:
            requests, self._requests = tuple(self._requests), []
            for i, (kind, reason) in enumerate(requests):
                if kind == "estop":
                    supervisor.estop(k, now, reason)
                else:
                    supervisor.clear(k, now, reason)
                if local and self.on_estop is not None and "(by " not in reason:
                    self._pending_publish.append((kind == "estop", reason))
        frame = self._frame()
        link_up = {name: link.health().up for name, link in self.links.items()}
        extra = self.extra_stops(k) if self.extra_stops is not None else None
        out = self.tick.run(k, frame, link_up, now, extra)
        if not self.dry_run:
            for name, applied in out.applied.items():
                command = self.tick.command(name, k, applied)
                link = self.links.get(name)
                if link is None:
                    continue
                if command.stop:
                    link.stop(command)
                else:
                    link.send(command)
        if self.merge_out is not None:
            out = self.merge_out(out)
        self.log.record(out, out.fresh)
        if out.events:
            self.events.extend(out.events)
            self._pending_events.extend(out.events)
        self._last_out = out
        faults, self._faults_pending = self._faults_pending, None
        self.telemetry.push(
            TelemetrySample(
                k, out.time_s, now, lateness_s, time.perf_counter() - started, frame, link_up, requests, out, extra, faults
            )
        )
        if k % DRAIN_EVERY_TICKS == 0:
            self._loop.call_soon(self._between_ticks, k)

    def _between_ticks(self, k: int) -> None:
        """Right after a tick: fault totals (every ``FAULTS_EVERY_S``, for the next sample),
        telemetry slice, then a young-generation GC (automatic GC is off while ticking so a
        collection never lands inside a tick)."""
        if k % self._faults_every < DRAIN_EVERY_TICKS:
            self._faults_pending = self.fault_counts()
        self.telemetry.drain_once()
        gc.collect(0)

    def fault_counts(self) -> dict[str, int]:
        """Every fault counter so far by flat key; zero counts left out. Never raises."""
        totals: dict[str, int] = {}
        for name, link in self.links.items():
            for cause, n in fault_counts_of(link).items():
                totals[f"link.{name}.{cause}"] = n
        for cause, n in fault_counts_of(self.source).items():
            totals[f"pose_source.{cause}"] = n
        for cause, n in self.tick.supervisor.rejection_counts().items():
            totals[f"safety.{cause}"] = n
        for consumer, n in self.telemetry.drop_counts().items():
            totals[f"telemetry.{consumer}.dropped"] = n
        for consumer in self.telemetry.consumers:
            for cause, n in fault_counts_of(consumer).items():
                totals[cause if "." in cause else f"telemetry.{consumer.name}.{cause}"] = n
        return {key: n for key, n in totals.items() if n}

    # -- lifecycle ---------------------------------------------------------------------
    async def _open_extras(self) -> None:
        if self.context is not None:
            self._estop_watchers = estop_watchers(self.context)
        if self.open_extra is not None:
            await self.open_extra()

    async def _unless_stopped(self, phase: Awaitable[str | None]) -> str | None:
        """Run an opening phase unless a stop (signal, keyboard) is requested first (then its reason)."""
        return await unless_stopped(phase, self._stop, lambda: self._stop_reason[1] if self._stop_reason else "stopped")

    def _preflight(self) -> Awaitable[str | None]:
        """Wait (bounded) until every robot and the leaders it follows are tracked and every link is up."""
        return preflight(
            needed_bodies(self.names, self.tick.graph.leader_of),
            lambda: {self._body_to_robot.get(b, b) for b in self.source.bodies()},
            self.links,
            self.preflight_checks,
            self.profile.body_of,
            self.profile.drivers.preflight_timeout_s,
        )

    async def _close_all(self) -> list[str]:
        """Close links, pose source and extras concurrently (a second stop request abandons the rest)."""
        closers: dict[str, Callable[[], Awaitable[object]]] = {f"link {name}": link.close for name, link in self.links.items()}
        closers["pose source"] = self.source.close
        if self.close_extra is not None:
            closers["extra"] = self.close_extra
        self._closing = asyncio.Event()
        return await close_within(closers, self._closing)

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> list[int]:
        if not self.install_signal_handlers:
            return []
        handlers = {
            signal.SIGINT: lambda: self.request_stop("SIGINT", EXIT_SIGINT),
            signal.SIGTERM: lambda: self.request_stop("SIGTERM", EXIT_SIGTERM),
            signal.SIGUSR1: lambda: self.estop("SIGUSR1"),
            signal.SIGUSR2: lambda: self.clear_estop("SIGUSR2"),
        }
        installed = []
        for sig, handler in handlers.items():
            try:
                loop.add_signal_handler(sig, handler)
                installed.append(sig)
            except (RuntimeError, ValueError, NotImplementedError):
                continue
        return installed

    async def _status_loop(self, t_start: float) -> None:
        while not self._stop.is_set():
            try:
                await asyncio.wait_for(self._stop.wait(), self.status_period_s)
            except asyncio.TimeoutError:
                pass
            self._emit_status(t_start)

    def _report_events(self) -> None:
        publish, self._pending_publish = self._pending_publish, []
        if self.on_estop is not None:
            for active, reason in publish:
                self.on_estop(active, reason)
        pending, self._pending_events = self._pending_events, []
        if self.on_event is not None:
            for event in pending:
                self.on_event(event)

    async def _event_loop(self) -> None:
        while not self._stop.is_set():
            try:
                await asyncio.wait_for(self._stop.wait(), 0.1)
            except asyncio.TimeoutError:
                pass
            self._report_events()

    def _emit_status(self, t_start: float) -> None:
        if self.status is None or self._engine is None:
            return
        out = self._last_out
        errors = {}
        if out is not None:
            errors = {n: r.output.e for n, r in out.results.items()}
        snap = self._engine.stats.snapshot()
        elapsed = max(time.monotonic() - t_start, 1e-9)
        self.status(
            StatusLine(
                self._k * self.tick.h,
                snap.ticks,
                snap,
                errors,
                self.tick.supervisor.stopped_robots(),
                self.tick.supervisor.state.estop_reason,
                snap.ticks / elapsed,
                str(getattr(self.source, "status", "") or ""),
            )
        )

    async def _join_engine(self, engine_task: asyncio.Task) -> None:
        """After a stop request the engine ends at its next tick boundary; one still asleep
        (e.g. waiting for an agreed start time) is cancelled after a few periods."""
        await asyncio.wait({engine_task}, timeout=max(0.1, 20 * self.tick.h))
        if not engine_task.done():
            engine_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await engine_task

    async def run(self, duration_s: float | None = None) -> RunOutcome:
        """Run until the duration [s] (default: the profile's) ends or something stops it."""
        wall0 = time.monotonic()
        loop = asyncio.get_running_loop()
        self._loop = loop
        loop.set_default_executor(DaemonThreadExecutor())
        duration = self.profile.duration_s if duration_s is None else duration_s
        n_ticks = int(round(duration / self.tick.h))
        installed = self._install_signals(loop)
        helpers: list[asyncio.Task] = []
        stats = None
        ticking_since = wall0
        gc_was_enabled = False
        try:
            problem = await self._unless_stopped(open_drivers(self.source, self.links.values(), self._open_extras))
            if problem is None:
                problem = await self._unless_stopped(self._preflight())
            if problem is not None:
                if self._stop_reason is None:
                    self._stop_reason = (EXIT_PREFLIGHT, problem)
            else:
                self._engine = TickEngine(self.clock, self.tick.h, self._on_tick)
                ticking_since = time.monotonic()
                if self.status is not None:
                    helpers.append(asyncio.create_task(self._status_loop(ticking_since)))
                if self.on_event is not None or self.on_estop is not None:
                    helpers.append(asyncio.create_task(self._event_loop()))
                if self.telemetry.consumers:
                    helpers.append(asyncio.create_task(self.telemetry.run(self._stop, period_s=0.1)))
                if self.keyboard and sys.stdin.isatty():
                    helpers.append(asyncio.create_task(keyboard_loop(self.estop, self.clear_estop, self.request_stop)))
                t0 = self.start_at() if self.start_at is not None else None
                gc.collect()
                gc.freeze()
                gc_was_enabled = gc.isenabled()
                gc.disable()
                engine_task = asyncio.create_task(self._engine.run(n_ticks, self._stop, t0))
                stopped = asyncio.ensure_future(self._stop.wait())
                watched = {engine_task, stopped, *helpers}
                done, _ = await asyncio.wait(watched, return_when=asyncio.FIRST_COMPLETED)
                stopped.cancel()
                if engine_task not in done:
                    failed = next((t for t in done if t is not stopped), None)
                    if failed is not None:
                        self.request_stop(f"task failed: {failed.exception()!r}", EXIT_FAULT)
                    await self._join_engine(engine_task)
                if not engine_task.cancelled():
                    engine_task.result()
                if self._stop_reason is None:
                    self._stop_reason = (EXIT_OK, f"duration of {duration:g} s completed")
        except asyncio.CancelledError:
            self._stop_reason = self._stop_reason or (EXIT_FAULT, "cancelled")
            raise
        except Exception as exc:  # the tick or a driver raised: stop robots, report, exit 4
            self._stop_reason = (EXIT_FAULT, f"fault: {type(exc).__name__}: {exc}")
        finally:
            stop_every_link(self.links.values(), self._k, self.tick.h)
            stopped_at = time.monotonic()
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            for task in helpers:
                task.cancel()
            for task in helpers:
                with contextlib.suppress(BaseException):
                    await task
            close_problems = await self._close_all()
            for sig in installed:
                loop.remove_signal_handler(sig)
            self._report_events()
            try:
                self.telemetry.close()
            except Exception as exc:  # a failing recorder must not hide how the run ended
                close_problems.append(f"telemetry: {exc!r}")
            if self._engine is not None:
                stats = self._engine.stats.snapshot()
                self._emit_status(ticking_since)
        code, reason = self._stop_reason or (EXIT_FAULT, "unknown")
        if close_problems:
            reason += "; closing: " + "; ".join(close_problems)
        log = self.log.build(
            {
                "profile": self.profile.name,
                "seed": self.profile.seed,
                "front_point_l": self.profile.geometry.front_point_l,
                "exit_code": code,
                "reason": reason,
            }
        ) if len(self.log) else None
        return RunOutcome(
            code,
            reason,
            stats,
            list(self.events),
            log,
            self.tick.supervisor.rejection_counts(),
            time.monotonic() - wall0,
            self.telemetry.drop_counts(),
            self.fault_counts(),
            None if self._stop_requested_at is None else stopped_at - self._stop_requested_at,
            None if self._stop_requested_at is None else time.monotonic() - self._stop_requested_at,
        )
