"""``labctl run`` (the daemon, or the supervisor of an agents run) and ``labctl agent`` (one
robot's controller): start-up, the run, and a session finalised whatever happened."""

from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from labctl import settings
from labctl.cli.common import (
    EXIT_BAD_INPUT,
    AllowUncertified,
    app,
    certificate_gate,
    console,
    err_console,
    fail_with,
    keep_awake,
    metrics_brief,
    metrics_table,
    rerun_target,
    resolve_profile,
    sessions_option,
    tick_table,
    with_overrides,
)
from labctl.cli.conventions import examples
from labctl.errors import LabctlError, ProfileError
from labctl.runtime.clock import TimerMode
from labctl.runtime.keepawake import KeepAwakeMode
from labctl.runtime.placement import move_off_tick

if TYPE_CHECKING:
    from labctl.metrics import RobotMetrics
    from labctl.profile import Profile

KEEP_AWAKE_HELP = ("Pin the tick to one CPU with a SCHED_IDLE spinner there, so a virtual CPU never halts between ticks "
                   "(auto: only in a virtual machine).")


TIMER_HELP = ("How the tick waits: sleep (the kernel timer alone: ~0.1 ms lateness, no CPU between ticks) | "
              "spin (wakes 0.5 ms early and spins: µs lateness, 10 % of a core at 5 ms).")


def keep_awake_option():
    return typer.Option(envvar=settings.KEEP_CPU_AWAKE, case_sensitive=False, help=KEEP_AWAKE_HELP)

@app.command(epilog=examples("labctl run paper-exp1-adrc --duration 60", "labctl run lab-vicon-bluetooth-exp1-adrc --dry-run",
                                "LABCTL_SESSIONS=/data/sessions labctl run paper-exp1-adrc --virtual"))
def run(
    profile: Annotated[str, typer.Argument(help="Profile file or profile name (labctl profile list).")],
    duration: Annotated[Optional[float], typer.Option(help="Run for this long [s] instead of the profile's duration_s.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Everything but sending commands to the robots.")] = False,
    virtual: Annotated[bool, typer.Option("--virtual", help="Virtual clock: as fast as the CPU allows (simulated lab only).")] = False,
    out: Annotated[Path, sessions_option("Sessions folder; the run's session is created inside it.")] = settings.DEFAULT_SESSIONS,
    realtime_priority: Annotated[bool, typer.Option(help="Try SCHED_FIFO for the tick (needs root or CAP_SYS_NICE).")] = True,
    keyboard: Annotated[bool, typer.Option(help="Keys on a terminal: e/space e-stop, c clear, q quit.")] = True,
    rerun: Annotated[Optional[str], typer.Option(help="Live Rerun: spawn[:PORT] (native viewer; needs a display) | save:PATH.rrd | serve[:HOST:PORT] | connect[:URL] (written off the tick, in a child process).")] = None,
    keep_cpu_awake: Annotated[KeepAwakeMode, keep_awake_option()] = KeepAwakeMode.auto,
    insecure_rerun: Annotated[bool, typer.Option("--insecure-rerun", help="Allow --rerun serve beyond loopback (Rerun's server has no authentication): warned and recorded.")] = False,
    allow_uncertified: AllowUncertified = False,
    timer: Annotated[Optional[TimerMode], typer.Option(case_sensitive=False, help=TIMER_HELP + " Default: sleep when "
                                                       "every robot runs on an agent (the supervisor computes nothing), "
                                                       "else spin.")] = None,
) -> None:
    """Run a profile in real time: poses in, ADRC/PI at the profile's tick, commands out to the links.

    Listens on loopback unless the profile says otherwise; listening beyond it without
    authentication is refused (exit 2) unless the profile says ``insecure: true``.
    SIGINT/SIGTERM stop every robot and exit (130/143) in every phase; SIGUSR1 latches the e-stop,
    SIGUSR2 clears it.
    """
    run_command(profile, duration, dry_run, virtual, out, realtime_priority, keyboard, rerun, keep_cpu_awake, insecure_rerun,
                allow_uncertified, timer=timer)


def security_gate(p: Profile, role: str, rerun_target=None, insecure_rerun: bool = False):
    """The process's security review (labctl.security), before anything opens a socket:
    :class:`labctl.security.InsecureSetupError` (exit 2) when it must not start."""
    from labctl.security import InsecureSetupError, review

    exposure = review(p, role, rerun_target, insecure_rerun)
    refusal = exposure.refusal()
    if refusal is not None:
        raise InsecureSetupError(refusal)
    return exposure


def warn_insecure(exposure) -> None:
    """Every accepted risk, one warning line each, at every start."""
    for line in exposure.warnings():
        err_console.print(f"[bold yellow]WARNING:[/] {escape(line)}", highlight=False)


def run_command(profile, duration, dry_run, virtual, out, realtime_priority, keyboard, rerun, keep_cpu_awake,
                insecure_rerun: bool = False, allow_uncertified: bool = False, timer: TimerMode | None = None) -> None:
    """``labctl run`` after argument parsing. Until the daemon's loop takes them over, SIGINT and
    SIGTERM raise :class:`labctl.runtime.signals.Interrupted` (see ``labctl.__main__``)."""
    import asyncio

    from labctl.runtime.assembly import build_drivers, check_drivers
    from labctl.runtime.clock import VirtualClock, realtime_clock, try_realtime_priority
    from labctl.runtime.daemon import Daemon
    from labctl.runtime.operator import format_event, format_status

    try:
        p = resolve_profile(profile)
        if duration is not None:
            p = with_overrides(p, duration, None, None)
        check_drivers(p)
        certificate = certificate_gate(p, allow_uncertified)
        target = None if rerun is None else rerun_target(rerun)
        if target is not None and target.mode == "spawn" and target.path is None:
            from labctl.telemetry.rerun.viewer import ViewerError, spawn_problem

            if spawn_problem():
                raise ViewerError(spawn_problem())
        exposure = security_gate(p, "run", target, insecure_rerun)
        if timer is None:
            from labctl.agents.supervisor import supervisor_timer

            timer = supervisor_timer(p)
        clock = VirtualClock() if virtual else realtime_clock(timer)
        central = [r for r in p.graph().order if r not in p.agents.robots]
        source, links, context = build_drivers(p, clock, robots=central)
    except LabctlError as exc:
        raise fail_with(exc) from None
    if virtual and (p.drivers.pose_source.driver != "sim"):
        raise fail_with(ProfileError("--virtual needs the simulated lab (drivers.pose_source.driver: sim)"))
    fifo = False if virtual or not realtime_priority else try_realtime_priority()
    mode = "virtual clock" if virtual else f"real time{' (SCHED_FIFO)' if fifo else ''}"
    err_console.print(
        f"[bold]labctl run[/] {p.name}: {len(p.robots)} robots, {p.controller}, tick {p.tick_s * 1e3:g} ms, "
        f"{p.duration_s:g} s, {mode}{', DRY RUN (no commands sent)' if dry_run else ''}"
    )
    warn_insecure(exposure)
    live = err_console.is_terminal

    # plain writes, not rich rendering: these run on the daemon's loop between ticks
    followers = frozenset(r.name for r in p.robots if r.follows is not None)

    def show(status) -> None:
        if live:  # fitted to the terminal's current width, the rest of the old line erased
            line = format_status(status, max(err_console.width - 1, 20), followers)
            sys.stderr.write("\r" + line + "\x1b[K")
        else:
            sys.stderr.write(format_status(status, None, followers) + "\n")
        sys.stderr.flush()

    def event(e) -> None:
        sys.stderr.write(("\r\x1b[K" if live else "") + "  " + format_event(e, p.tick_s) + "\n")
        sys.stderr.flush()

    from labctl.session.format import SessionError, new_session_dir
    from labctl.session.recorder import SessionRecorder

    try:
        folder = new_session_dir(out, p.name)
        meta = {"mode": mode, "dry_run": dry_run, "security": exposure.record(), "certificate": certificate}
        if p.agents.robots:
            meta.update(controlled=central, agents=list(p.agents.robots))
        recorder = SessionRecorder(folder, p, "run", meta)
    except (OSError, SessionError) as exc:
        raise fail_with(SessionError(f"cannot create a session under {out}: {exc}")) from None
    err_console.print(f"session: {folder}")
    started = contextlib.ExitStack()  # what is started from here on, closed (last first) on every way out
    if hasattr(clock, "close"):
        started.callback(clock.close)
    supervisor = None
    try:
        consumers: list = [recorder]
        rerun_sink = None
        if target is not None:
            from labctl.telemetry.rerun import RerunTelemetry

            rerun_sink = RerunTelemetry(p, target, recording_name=folder.name)
            started.callback(rerun_sink.close)  # nothing left to do once the daemon closed it
            consumers.append(rerun_sink)
            err_console.print(f"rerun: {target.describe()}")
        extra: dict = {}
        from labctl.agents.access import install_supervisor_access

        secret = install_supervisor_access(p, context.shared)  # credentials in a memfd, gone with the process
        if secret is not None:
            started.callback(secret.close)
            err_console.print("access control: on (least privilege per principal, derived from the profile)")
        if p.agents.robots:
            from labctl.agents.supervisor import AgentSupervisor

            supervisor = AgentSupervisor(p, context)
            consumers.append(supervisor.faults)  # its bus drops in the run's faults

            async def close_supervisor() -> None:
                supervisor.publish_control(False, "supervisor: run ended")
                await supervisor.close()

            extra = dict(
                controlled=central, merge_out=supervisor.merge, preflight_checks=[supervisor.preflight],
                start_at=supervisor.start_at, on_estop=supervisor.publish_estop,
                open_extra=supervisor.open, close_extra=close_supervisor,
            )
            err_console.print(f"supervisor mode: agents {', '.join(p.agents.robots)} compute their own robots")
        from labctl.security import InsecureSetupError, unenforced

        refusal = unenforced(exposure, context.shared)
        if refusal is not None:
            raise InsecureSetupError(refusal)
        daemon = Daemon(
            p, clock, source, links, dry_run=dry_run, status=None if virtual else show,
            status_period_s=0.5 if live else 5.0, keyboard=keyboard and not virtual, on_event=event,
            telemetry=consumers, context=context, **extra,
        )
        start_placed(started, keep_cpu_awake, virtual, rerun_sink, recorder.writer_pid)
    except BaseException as exc:  # a start-up failure or signal: what started is closed, the session says why
        started.close()
        end_session_early(recorder, exc)
        if isinstance(exc, LabctlError):
            raise fail_with(exc) from None
        raise
    with started:
        outcome = asyncio.run(daemon.run())
    if p.agents.robots and supervisor.start_unix is not None:
        recorder.meta["start_unix"] = supervisor.start_unix  # the run's identity for labctl merge
    from labctl.runtime.signals import signals_deferred

    with signals_deferred() as late_signal:
        finish_run(p, outcome, recorder, rerun_sink, folder, mode, dry_run, live)
    code = outcome.exit_code if late_signal.exit_code is None or outcome.exit_code != 0 else late_signal.exit_code
    exit_clear_of_abandoned_calls(code)


def start_placed(started: contextlib.ExitStack, keep_cpu_awake: KeepAwakeMode, virtual: bool, rerun_sink,
                 session_writer: int | None = None) -> None:
    """The tick's CPU placement first (``--keep-cpu-awake``: this thread pinned, a spinner there),
    then the session writer (pid ``session_writer``, started before) moved off the tick's CPU, then
    the Rerun writer, which reads that placement when it starts and moves off it by itself
    (:func:`labctl.runtime.placement.writer_cpus`); the spinner and the Rerun writer closed by ``started``."""
    awake = keep_awake(keep_cpu_awake, virtual)
    if awake is not None:
        started.callback(awake.stop)
        if session_writer is not None:
            move_off_tick(session_writer)
    if rerun_sink is not None:
        rerun_sink.start()


def end_session_early(recorder, exc: BaseException) -> None:
    """Finalise the session of a run that failed or was interrupted before ticking: exit 2 for a
    user error, the signal's code, else 4 (signals deferred while writing)."""
    from labctl.runtime.outcome import EXIT_FAULT
    from labctl.runtime.signals import Interrupted, signals_deferred

    if isinstance(exc, LabctlError):
        code, reason = EXIT_BAD_INPUT, str(exc)
    elif isinstance(exc, Interrupted):
        code, reason = exc.exit_code, f"{exc} during start-up"
    else:
        code, reason = EXIT_FAULT, f"fault during start-up: {type(exc).__name__}: {exc}"
    with signals_deferred():
        recorder.finalize(exit_code=code, reason=reason)


ABANDONED_CALLS_WAIT_S = 1.0
"""At exit, Zenoh calls abandoned at close get this long [s] to return before the process leaves without them."""


def exit_clear_of_abandoned_calls(code: int) -> None:
    """Exit with ``code`` once no Zenoh call abandoned at close (a ``bounded_call`` thread, named
    "zenoh …", e.g. a link's final stop on a congested link) is still blocked: one that returns
    while the interpreter finalizes re-takes the GIL and the process aborts (exit -6, "FATAL:
    exception not rethrown", seen with 6 agents on 2 cores). Waits up to
    ``ABANDONED_CALLS_WAIT_S``; one still blocked then: the process leaves without finalizing
    (its session was written and closed before)."""
    import logging
    import os
    import threading
    import time

    deadline = time.monotonic() + ABANDONED_CALLS_WAIT_S
    calls = [t for t in threading.enumerate() if t.daemon and t.name.startswith("zenoh ")]
    for thread in calls:
        thread.join(max(0.0, deadline - time.monotonic()))
    if any(thread.is_alive() for thread in calls):
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    raise typer.Exit(code)


RERUN_CLOSE_WAIT_S = 1.0
"""After a run, the Rerun writer gets this long [s] to finish its file before labctl moves on
(it goes on finishing by itself; the session is written independently)."""


def fault_table(faults: dict[str, int]) -> Table:
    """Fault counters of a run, one row per counter (link, pose source, safety, telemetry)."""
    table = Table(title="Faults (counted, by cause)", title_justify="left")
    table.add_column("where")
    table.add_column("cause")
    table.add_column("count", justify="right")
    for key, n in sorted(faults.items()):
        group, _, rest = key.partition(".")
        where, cause = group, rest
        if group in ("link", "telemetry") and "." in rest:
            name, cause = rest.rsplit(".", 1)
            where = f"{group} {name}"
        table.add_row(escape(where), escape(cause), str(n))
    return table


def finish_run(p: Profile, outcome, recorder, rerun_sink, folder: Path, mode: str, dry_run: bool, live: bool) -> None:
    """Finalise the run's session first (whatever fails after it), then report how it ended
    (signals deferred meanwhile)."""
    from labctl.metrics import metrics_to_json, profile_metrics

    metrics: list[RobotMetrics] = []
    try:
        metrics = profile_metrics(outcome.log, p) if outcome.log is not None else []
    finally:
        recorder.finalize(
            exit_code=outcome.exit_code, reason=outcome.reason,
            ticks_stats=None if outcome.stats is None else asdict(outcome.stats),
            rejections=outcome.rejections, telemetry_drops=outcome.telemetry_drops, metrics=metrics_brief(metrics),
            faults=outcome.faults, stop_latency_s=outcome.stop_latency_s, shutdown_s=outcome.shutdown_s,
        )
    if live:
        err_console.file.write("\n")
    if rerun_sink is not None:
        finished = rerun_sink.wait_closed(RERUN_CLOSE_WAIT_S)
        trouble = rerun_sink.trouble()
        if trouble:
            err_console.print(f"rerun: {trouble}", markup=False)  # told, never the exit code
        elif not finished:
            err_console.print(f"rerun: the writer is still finishing after {RERUN_CLOSE_WAIT_S:g} s; it goes on by itself")
    err_console.print(f"run ended: {outcome.reason} (exit {outcome.exit_code}) after {outcome.wall_s:.2f} s", markup=False)
    if outcome.stats is not None:
        console.print(tick_table(outcome.stats))
    if outcome.faults:
        console.print(fault_table(outcome.faults))
    else:
        err_console.print("faults: none counted")
    if outcome.log is not None:
        run_dir = folder
        outcome.log.save_npz(run_dir / "runlog.npz")
        console.print(metrics_table("Tracking errors (run)", [(p.name, metrics)]))
        record = {
            "profile": p.name,
            "mode": mode,
            "dry_run": dry_run,
            "exit_code": outcome.exit_code,
            "reason": outcome.reason,
            "ticks": None if outcome.stats is None else asdict(outcome.stats),
            "events": [{**asdict(e), "control_time_s": e.tick * p.tick_s} for e in outcome.events],  # time_s: the daemon clock
            "rejections": outcome.rejections,
            "faults": outcome.faults,
            "robots": metrics_to_json(metrics),
        }
        (run_dir / "summary.json").write_text(json.dumps(record, indent=2))
        (run_dir / "profile.resolved.json").write_text(p.model_dump_json(indent=2))
        err_console.print(f"summary: {run_dir / 'summary.json'}")



@app.command(epilog=examples("labctl agent zenoh-agents-exp1-adrc --robot R2   # with: labctl run zenoh-agents-exp1-adrc",
                             "labctl agent zenoh-agents-exp1-adrc --robot R2 --robot R1   # two robots, one tick"))
def agent(
    profile: Annotated[str, typer.Argument(help="Profile file or profile name (with an agents: section).")],
    robot: Annotated[list[str], typer.Option("--robot", help="A robot whose controller this agent runs (repeatable: one tick for all).")],
    out: Annotated[Path, sessions_option("Sessions folder for this agent's own session.")] = settings.DEFAULT_SESSIONS,
    duration: Annotated[Optional[float], typer.Option(help="Run for this long [s] instead of the profile's duration_s.")] = None,
    realtime_priority: Annotated[bool, typer.Option(help="Try SCHED_FIFO for the tick.")] = True,
    keep_cpu_awake: Annotated[KeepAwakeMode, typer.Option(
        envvar=settings.KEEP_CPU_AWAKE, case_sensitive=False,
        help="Pin the tick to the CPU with the fewest labctl ticks, with a SCHED_IDLE spinner there unless one runs "
             "already, so a virtual CPU never halts between ticks (auto: only in a virtual machine).")] = KeepAwakeMode.auto,
    timer: Annotated[TimerMode, typer.Option(case_sensitive=False, help=TIMER_HELP)] = TimerMode.sleep,
    allow_uncertified: AllowUncertified = False,
) -> None:
    """Run robots' controllers (leaders or followers) in one process, on the Zenoh bus: one per
    robot, or several with one tick (each robot keeps its own keys and leader rules)."""
    import asyncio

    from labctl.agents.agent import run_agent
    from labctl.runtime.assembly import check_drivers
    from labctl.runtime.clock import realtime_clock, try_realtime_priority
    from labctl.runtime.keepawake import start_if_wanted

    robots = list(dict.fromkeys(robot))
    try:
        p = resolve_profile(profile)
        if duration is not None:
            p = with_overrides(p, duration, None, None)
        from labctl.agents.agent import agent_profile

        check_drivers(agent_profile(p))
        unknown = [r for r in robots if r not in p.agents.robots]
        if unknown:
            raise ProfileError(f"--robot {', '.join(unknown)}: not listed in agents.robots {p.agents.robots}")
        certificate = certificate_gate(p, allow_uncertified)
        exposure = security_gate(p, "agent")
    except LabctlError as exc:
        raise fail_with(exc) from None
    named = " ".join(f"--robot {r}" for r in robots)
    err_console.print(f"[bold]labctl agent[/] {p.name} {named}: tick {p.tick_s * 1e3:g} ms, timer {timer.value}")
    warn_insecure(exposure)

    from labctl.runtime.operator import format_event

    def event(e) -> None:
        err_console.print("  " + format_event(e, p.tick_s), highlight=False, markup=False)

    clock = realtime_clock(timer)
    awake: list = []

    def tick_thread() -> None:
        """Once the bus is open: SCHED_FIFO and the CPU for the tick thread only (Zenoh's
        threads, already started, keep the normal policy and may run on any CPU)."""
        fifo = try_realtime_priority() if realtime_priority else False
        keeper = start_if_wanted(keep_cpu_awake, spread=True)
        where = ""
        if keeper is not None:
            awake.append(keeper)
            shared = "" if keeper.procs else ", sharing the spinner already there"
            where = f", pinned to CPU {keeper.cpus[0]} kept awake by a SCHED_IDLE spinner{shared} (--keep-cpu-awake {keep_cpu_awake.value})"
        err_console.print(f"tick thread: {'SCHED_FIFO' if fifo else 'normal priority'}{where}")

    try:
        outcome, folder = asyncio.run(run_agent(p, robots, clock, out, on_event=event, on_bus_open=tick_thread,
                                                session_meta={"security": exposure.record(), "certificate": certificate}))
    except LabctlError as exc:
        raise fail_with(exc) from None
    finally:
        for keeper in awake:
            keeper.stop()
        clock.close()
    err_console.print(f"agent {', '.join(robots)} ended: {outcome.reason} (exit {outcome.exit_code}); session {folder}")
    exit_clear_of_abandoned_calls(outcome.exit_code)
