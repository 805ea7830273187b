"""Command-line interface: ``labctl sim``, ``labctl check``, ``labctl profile schema``.

Exit codes: 0 success; 1 the run failed its own checks (diverged); 2 bad input (profile,
path, option) — reported as one message, no traceback.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from labctl import __version__
from labctl.errors import LabctlError, ProfileError
from labctl.metrics import RobotMetrics, metrics_to_json, profile_metrics
from labctl.profile import Profile, load_profile, parse_profile
from labctl.runtime.keepawake import KeepAwakeMode
from labctl.runlog import RunLog

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Real-time lab control for formations of differential-drive robots.")
profile_app = typer.Typer(no_args_is_help=True, help="Profile utilities.")
app.add_typer(profile_app, name="profile")

DEFAULT_PROFILE = "paper-exp1-adrc"
EXIT_DIVERGED = 1
EXIT_BAD_INPUT = 2

console = Console()
if not console.is_terminal:
    console = Console(width=200)
err_console = Console(stderr=True, soft_wrap=True)


def bundled_profiles() -> dict[str, Path]:
    """Built-in profiles shipped in ``labctl.profiles`` (the repository's ``profiles/``)."""
    root = resources.files("labctl.profiles")
    return {Path(p.name).stem: Path(str(p)) for p in root.iterdir() if p.name.endswith((".yaml", ".yml"))}


def resolve_profile(ref: str) -> Profile:
    """A profile from a file path or the name of a built-in profile."""
    path = Path(ref)
    try:
        exists = path.exists()
    except (OSError, ValueError) as exc:
        raise ProfileError(f"profile {ref[:80]!r}: not a usable path ({getattr(exc, 'strerror', None) or exc})") from None
    if path.suffix in (".yaml", ".yml") or exists:
        return load_profile(path)
    builtin = bundled_profiles()
    if ref in builtin:
        return load_profile(builtin[ref])
    raise ProfileError(
        f"profile {ref[:80]!r}: no such file and no built-in profile of that name; built-in: {', '.join(sorted(builtin))}"
    )


def _fail(exc: LabctlError) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {escape(str(exc))}", markup=True, highlight=False)
    return typer.Exit(EXIT_BAD_INPUT)


def _with_overrides(profile: Profile, duration: float | None, seed: int | None, controller: str | None) -> Profile:
    update = {}
    if duration is not None:
        update["duration_s"] = duration
    if seed is not None:
        update["seed"] = seed
    if controller is not None:
        update["controller"] = controller
    if not update:
        return profile
    return parse_profile({**profile.model_dump(mode="json"), **update}, f"{profile.name} (with command-line overrides)")


def _fmt(v: float | None, scale: float = 1.0) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{v * scale:.2f}"


def metrics_table(title: str, rows: list[tuple[str, list[RobotMetrics]]]) -> Table:
    """One row per (run, robot, signal): RMS and max per window, settling per reference segment."""
    table = Table(title=title, header_style="bold")
    first = rows[0][1][0].signals[0]
    table.add_column("run")
    table.add_column("robot")
    table.add_column("error")
    for key in first.rms:
        table.add_column(f"RMS {key}", justify="right")
    for key in first.max_abs:
        table.add_column(f"max {key}", justify="right")
    table.add_column(escape("settling [s] per segment"), justify="right")
    for run, robots in rows:
        for rm in robots:
            label = rm.robot if rm.leader is None else f"{rm.robot}→{rm.leader}"
            for sig in rm.signals:
                scale, unit = (1000.0, "mm") if sig.unit == "m" else (1000.0, "mrad")
                settle = ", ".join(_fmt(v) for v in sig.settling_s.values())
                table.add_row(
                    run,
                    label,
                    escape(f"{sig.signal} [{unit}]"),
                    *[_fmt(v, scale) for v in sig.rms.values()],
                    *[_fmt(v, scale) for v in sig.max_abs.values()],
                    settle,
                )
    return table


def _bounded(log: RunLog) -> bool:
    """True when every recorded error is finite and below 10 (m or rad): the run did not diverge."""
    e = log.error
    finite = e[np.isfinite(e)]
    return bool(finite.size) and bool(np.all(np.abs(finite) < 10.0))


def _progress(label: str, quiet: bool) -> Progress:
    return Progress(
        TextColumn(f"[bold]{escape(label)}[/]"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
        TimeRemainingColumn(), console=err_console, disable=quiet, transient=True,
    )


@app.command()
def sim(
    profiles: Annotated[Optional[list[str]], typer.Argument(help="Profile files or built-in names (default: paper-exp1-adrc).")] = None,
    out: Annotated[Path, typer.Option(help="Sessions folder: one session per profile (log.mcap, summary.json, runlog.npz).")] = Path("sessions"),
    figures: Annotated[bool, typer.Option("--figures", help="Write PNG figures like the paper's Figures 4-8.")] = False,
    duration: Annotated[Optional[float], typer.Option(help="Override duration_s [s].")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Override the noise seed.")] = None,
    controller: Annotated[Optional[str], typer.Option(help="Override the controller: adrc or pi.")] = None,
    record: Annotated[bool, typer.Option(help="Write the session log (log.mcap) as the run goes.")] = True,
    rerun: Annotated[bool, typer.Option("--rerun", help="Also save each run as telemetry.rrd in its session (open with `rerun FILE`).")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Run profiles closed-loop against the plant simulator on a virtual clock, as fast as the CPU allows."""
    from labctl.session.recorder import SessionError, SessionRecorder, new_session_dir
    from labctl.sim.experiment import simulate

    refs = profiles or [DEFAULT_PROFILE]
    try:
        loaded = [_with_overrides(resolve_profile(r), duration, seed, controller) for r in refs]
    except LabctlError as exc:
        raise _fail(exc) from None
    rows, summary, logs, ok = [], [], [], True
    for profile in loaded:
        try:
            folder = new_session_dir(out, profile.name)
            recorder = SessionRecorder(folder, profile, "sim") if record else None
        except (OSError, SessionError) as exc:
            raise _fail(SessionError(f"cannot create a session under {out}: {exc}")) from None
        with _progress(profile.name, quiet) as bar:
            task = bar.add_task("sim", total=profile.n_ticks())
            t0 = time.perf_counter()
            log = simulate(profile, lambda done, total: bar.update(task, completed=done), recorder)
            wall = time.perf_counter() - t0
        metrics = profile_metrics(log, profile)
        bounded = _bounded(log)
        ok &= bounded
        log.save_npz(folder / "runlog.npz")
        result = {
            "profile": profile.name,
            "controller": profile.controller,
            "seed": profile.seed,
            "duration_s": profile.duration_s,
            "tick_s": profile.tick_s,
            "ticks": int(log.t.size),
            "wall_s": wall,
            "realtime_factor": profile.duration_s / wall if wall > 0 else math.inf,
            "bounded": bounded,
            "robots": metrics_to_json(metrics),
        }
        (folder / "summary.json").write_text(json.dumps(result, indent=2))
        if recorder is not None:
            recorder.finalize(exit_code=0 if bounded else EXIT_DIVERGED, reason="simulation completed" if bounded else "diverged",
                              metrics=_metrics_brief(metrics))
        if rerun:
            import rerun as rr

            from labctl.telemetry.rerun_sink import log_runlog

            stream = rr.RecordingStream(application_id="labctl", recording_id=folder.name)
            stream.save(str(folder / "telemetry.rrd"))
            log_runlog(stream, log, profile)
            stream.flush()
            stream.disconnect()
        summary.append({**result, "session": str(folder)})
        rows.append((profile.name, metrics))
        logs.append((profile.name, log))
        err_console.print(
            f"{profile.name}: {log.t.size} ticks in {wall:.3f} s ({result['realtime_factor']:.0f}× real time"
            + (", with recording" if record else "") + f") → {folder}"
            + ("" if bounded else " — [red]DIVERGED[/]")
        )
    console.print(metrics_table("Tracking errors (simulation)", rows))
    if figures:
        from labctl.figures import write_figures

        fig_dir = (out / f"comparison-{'-vs-'.join(n for n, _ in logs)}") if len(logs) > 1 else Path(summary[0]["session"]) / "figures"
        paths = write_figures(logs, fig_dir)
        err_console.print(f"figures: {fig_dir} ({len(paths)} PNG)")
    if not ok:
        raise typer.Exit(EXIT_DIVERGED)


def _metrics_brief(metrics: list[RobotMetrics]) -> dict:
    """RMS per robot and signal over the first window, for session listings."""
    brief = {}
    for rm in metrics:
        for sig in rm.signals:
            first = next(iter(sig.rms.values()))
            brief[f"{rm.robot}.{sig.signal}_rms"] = first
    return brief


def _tick_table(stats) -> Table:
    table = Table(title="Tick timing", header_style="bold")
    for col in ("ticks", "missed", "late > 1 ms", "lateness median [µs]", "p99 [µs]", "max [µs]", "compute median [µs]", "p99 [µs] "):
        table.add_column(escape(col), justify="right")
    table.add_row(
        str(stats.ticks), str(stats.missed), str(stats.late_over_threshold),
        f"{stats.lateness_median_s * 1e6:.0f}", f"{stats.lateness_p99_s * 1e6:.0f}", f"{stats.lateness_max_s * 1e6:.0f}",
        f"{stats.compute_median_s * 1e6:.0f}", f"{stats.compute_p99_s * 1e6:.0f}",
    )
    return table


@app.command()
def run(
    profile: Annotated[str, typer.Argument(help="Profile file or built-in name.")] = DEFAULT_PROFILE,
    duration: Annotated[Optional[float], typer.Option(help="Run for this long [s] instead of the profile's duration_s.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Everything but sending commands to the robots.")] = False,
    virtual: Annotated[bool, typer.Option("--virtual", help="Virtual clock: as fast as the CPU allows (simulated lab only).")] = False,
    out: Annotated[Path, typer.Option(help="Sessions folder; the run's session is created inside it.")] = Path("sessions"),
    realtime_priority: Annotated[bool, typer.Option(help="Try SCHED_FIFO for the tick (needs root or CAP_SYS_NICE).")] = True,
    keyboard: Annotated[bool, typer.Option(help="Keys on a terminal: e/space e-stop, c clear, q quit.")] = True,
    rerun: Annotated[Optional[str], typer.Option(help="Live Rerun: spawn | save:PATH.rrd | serve[:HOST:PORT] | connect[:URL] (written off the tick, in a child process).")] = None,
    keep_cpu_awake: Annotated[KeepAwakeMode, typer.Option(help="Pin the tick to one CPU with a SCHED_IDLE spinner there, so a virtual CPU never halts between ticks (auto: only in a virtual machine).")] = KeepAwakeMode.auto,
) -> None:
    """Run a profile in real time: poses in, ADRC/PI at the profile's tick, commands out to the links.

    SIGINT/SIGTERM stop every robot and exit (130/143) in every phase; SIGUSR1 latches the e-stop,
    SIGUSR2 clears it.
    """
    _run_command(profile, duration, dry_run, virtual, out, realtime_priority, keyboard, rerun, keep_cpu_awake)


def _run_command(profile, duration, dry_run, virtual, out, realtime_priority, keyboard, rerun, keep_cpu_awake) -> None:
    """``labctl run`` after argument parsing. Until the daemon's loop takes them over, SIGINT and
    SIGTERM raise :class:`labctl.runtime.signals.Interrupted` (see ``labctl.__main__``)."""
    import asyncio

    from labctl.runtime.assembly import build_drivers, check_drivers
    from labctl.runtime.clock import RealTimeClock, VirtualClock, try_realtime_priority
    from labctl.runtime.daemon import Daemon
    from labctl.runtime.operator import format_status

    try:
        p = resolve_profile(profile)
        if duration is not None:
            p = _with_overrides(p, duration, None, None)
        check_drivers(p)
        clock = VirtualClock() if virtual else RealTimeClock()
        central = [r for r in p.graph().order if r not in p.agents.robots]
        source, links, context = build_drivers(p, clock, robots=central)
    except LabctlError as exc:
        raise _fail(exc) from None
    if virtual and (p.drivers.pose_source.driver != "sim"):
        raise _fail(ProfileError("--virtual needs the simulated lab (drivers.pose_source.driver: sim)"))
    fifo = False if virtual or not realtime_priority else try_realtime_priority()
    mode = "virtual clock" if virtual else f"real time{' (SCHED_FIFO)' if fifo else ''}"
    err_console.print(
        f"[bold]labctl run[/] {p.name}: {len(p.robots)} robots, {p.controller}, tick {p.tick_s * 1e3:g} ms, "
        f"{p.duration_s:g} s, {mode}{', DRY RUN (no commands sent)' if dry_run else ''}"
    )
    live = err_console.is_terminal

    # plain writes, not rich rendering: these run on the daemon's loop between ticks
    def show(status) -> None:
        line = format_status(status)
        if live:
            sys.stderr.write("\r" + line[: max(err_console.width - 1, 40)])
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def event(e) -> None:
        sys.stderr.write(("\n" if live else "") + f"  [{e.kind}] tick {e.tick} ({e.time_s:.3f} s) {e.robot or 'all'}: {e.reason}\n")
        sys.stderr.flush()

    from labctl.session.recorder import SessionError, SessionRecorder, new_session_dir

    try:
        folder = new_session_dir(out, p.name)
        meta = {"mode": mode, "dry_run": dry_run}
        if p.agents.robots:
            meta.update(controlled=central, agents=list(p.agents.robots))
        recorder = SessionRecorder(folder, p, "run", meta)
    except (OSError, SessionError) as exc:
        raise _fail(SessionError(f"cannot create a session under {out}: {exc}")) from None
    err_console.print(f"session: {folder}")
    consumers: list = [recorder]
    rerun_sink = None
    if rerun is not None:
        from labctl.session.playback import parse_target
        from labctl.telemetry.rerun_sink import RerunTelemetry

        try:
            target = parse_target(rerun)
        except LabctlError as exc:
            raise _fail(exc) from None
        rerun_sink = RerunTelemetry(p, target, recording_name=folder.name)
        rerun_sink.start()
        consumers.append(rerun_sink)
        err_console.print(f"rerun: {target.describe()}")
    extra: dict = {}
    if p.agents.robots:
        import shutil
        import tempfile

        from labctl.agents.access import install_supervisor_access
        from labctl.agents.supervisor import AgentSupervisor

        secrets = Path(tempfile.mkdtemp(prefix="labctl-zenoh-auth-"))
        try:
            if install_supervisor_access(p, context.shared, secrets):
                err_console.print("access control: on (only the supervisor and named agents may command)")
        except LabctlError as exc:
            shutil.rmtree(secrets, ignore_errors=True)
            raise _fail(exc) from None
        supervisor = AgentSupervisor(p, context)

        async def close_supervisor() -> None:
            try:
                supervisor.publish_control(False, "supervisor: run ended")
                await supervisor.close()
            finally:
                shutil.rmtree(secrets, ignore_errors=True)

        extra = dict(
            controlled=central, merge_out=supervisor.merge, preflight_checks=[supervisor.preflight],
            start_at=supervisor.start_at, on_estop=supervisor.publish_estop,
            open_extra=supervisor.open, close_extra=close_supervisor,
        )
        err_console.print(f"supervisor mode: agents {', '.join(p.agents.robots)} compute their own robots")
    daemon = Daemon(
        p, clock, source, links, dry_run=dry_run, status=None if virtual else show,
        status_period_s=0.5 if live else 5.0, keyboard=keyboard and not virtual, on_event=event,
        telemetry=consumers, context=context, **extra,
    )

    awake = _keep_awake(keep_cpu_awake, virtual)
    try:
        outcome = asyncio.run(daemon.run())
    finally:
        if awake is not None:
            awake.stop()
        if hasattr(clock, "close"):
            clock.close()
    from labctl.runtime.signals import signals_deferred

    with signals_deferred() as late_signal:
        _finish_run(p, outcome, recorder, rerun_sink, folder, mode, dry_run, live)
    code = outcome.exit_code if late_signal.exit_code is None or outcome.exit_code != 0 else late_signal.exit_code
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


def _finish_run(p: Profile, outcome, recorder, rerun_sink, folder: Path, mode: str, dry_run: bool, live: bool) -> None:
    """Finalise the run's session first (whatever fails after it), then report how it ended
    (signals deferred meanwhile)."""
    metrics: list[RobotMetrics] = []
    try:
        metrics = profile_metrics(outcome.log, p) if outcome.log is not None else []
    finally:
        recorder.finalize(
            exit_code=outcome.exit_code, reason=outcome.reason,
            ticks_stats=None if outcome.stats is None else asdict(outcome.stats),
            rejections=outcome.rejections, telemetry_drops=outcome.telemetry_drops, metrics=_metrics_brief(metrics),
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
        console.print(_tick_table(outcome.stats))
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
            "events": [asdict(e) for e in outcome.events],
            "rejections": outcome.rejections,
            "faults": outcome.faults,
            "robots": metrics_to_json(metrics),
        }
        (run_dir / "summary.json").write_text(json.dumps(record, indent=2))
        (run_dir / "profile.resolved.json").write_text(p.model_dump_json(indent=2))
        err_console.print(f"summary: {run_dir / 'summary.json'}")


def _keep_awake(mode: KeepAwakeMode, virtual: bool):
    """Start the keep-awake spinner (and pin the tick thread) if ``mode`` asks for it on this machine."""
    from labctl.runtime.keepawake import start_if_wanted

    awake = None if virtual else start_if_wanted(mode)
    if awake is None:
        return None
    err_console.print(f"tick pinned to CPU {awake.cpus[0]}, kept awake by a SCHED_IDLE spinner (--keep-cpu-awake {mode.value}; see --help)")
    return awake


def _read_session(ref: str):
    """A session read back; a damaged one with nothing to use is exit 1, a path that is not a
    session (or one from a newer labctl) exit 2 — both one message, no traceback."""
    from labctl.session.reader import SessionDamaged, read_session

    try:
        session = read_session(ref)
    except SessionDamaged as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(1) from None  # the session's data is unusable: the run's record fails, not the input
    except LabctlError as exc:
        raise _fail(exc) from None
    if session.truncated:
        err_console.print(f"[yellow]warning:[/] {escape(str(session.path))}: {escape(session.summary_line())}")
    return session


def _faults_line(faults: dict[str, int], top: int = 5) -> str:
    """``N faults: cause ×n, ...`` (largest first), or '' without any."""
    total = sum(faults.values())
    if not total:
        return ""
    shown = [f"{cause} ×{n}" for cause, n in list(faults.items())[:top] if n]
    more = len([n for n in faults.values() if n]) - len(shown)
    return f"{total} faults recorded: " + ", ".join(shown) + (f", and {more} more causes" if more > 0 else "")


def _apply_sets(profile: Profile, sets: list[str], controller: str | None) -> Profile:
    """Profile with ``key.path=value`` overrides (values in YAML, list items by index, e.g.
    ``robots.1.formation.0.d=0.3``) and optionally another controller; validated like a file."""
    from labctl.profile_loading import load_yaml_text

    data = profile.model_dump(mode="json")
    for item in sets:
        shown = repr(item if len(item) <= 80 else item[:77] + "...")
        if "=" not in item:
            raise ProfileError(f"--set {shown}: expected key.path=value, e.g. follower_gains.wbar=[2,2]")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node: object = data
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            if isinstance(node, dict) and (part in node or (last and part)):
                slot: object = part
            elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
                slot = int(part)
            else:
                raise ProfileError(f"--set {shown}: the profile has no field {'.'.join(parts[: depth + 1])!r}")
            if not last:
                node = node[slot]  # type: ignore[index]
        node[slot] = load_yaml_text(raw, f"--set {key.strip()}")  # type: ignore[index]
    if controller is not None:
        data["controller"] = controller
    data["name"] = f"{profile.name[:56]}-what-if"
    return parse_profile(data, "what-if profile (--set/--controller)")


@app.command()
def agent(
    profile: Annotated[str, typer.Argument(help="Profile file or built-in name (with an agents: section).")],
    robot: Annotated[str, typer.Option("--robot", help="The robot whose controller this agent runs.")],
    out: Annotated[Path, typer.Option(help="Sessions folder for this agent's own session.")] = Path("sessions"),
    duration: Annotated[Optional[float], typer.Option(help="Run for this long [s] instead of the profile's duration_s.")] = None,
    realtime_priority: Annotated[bool, typer.Option(help="Try SCHED_FIFO for the tick.")] = True,
    keep_cpu_awake: Annotated[KeepAwakeMode, typer.Option(help="Pin the tick to one CPU with a SCHED_IDLE spinner there, so a virtual CPU never halts between ticks (auto: only in a virtual machine).")] = KeepAwakeMode.auto,
) -> None:
    """Run one robot's controller (leader or follower) in its own process, on the Zenoh bus."""
    import asyncio

    from labctl.agents.agent import run_agent
    from labctl.runtime.assembly import check_drivers
    from labctl.runtime.clock import RealTimeClock, try_realtime_priority

    try:
        p = resolve_profile(profile)
        if duration is not None:
            p = _with_overrides(p, duration, None, None)
        from labctl.agents.agent import agent_profile

        check_drivers(agent_profile(p))
        if robot not in p.agents.robots:
            raise ProfileError(f"--robot {robot!r}: not listed in agents.robots {p.agents.robots}")
    except LabctlError as exc:
        raise _fail(exc) from None
    fifo = try_realtime_priority() if realtime_priority else False
    err_console.print(f"[bold]labctl agent[/] {p.name} --robot {robot}: tick {p.tick_s * 1e3:g} ms{' (SCHED_FIFO)' if fifo else ''}")

    def event(e) -> None:
        err_console.print(f"  [{e.kind}] tick {e.tick} ({e.time_s:.3f} s) {e.robot or 'all'}: {e.reason}", highlight=False, markup=False)

    clock = RealTimeClock()
    awake = _keep_awake(keep_cpu_awake, False)
    try:
        outcome, folder = asyncio.run(run_agent(p, robot, clock, out, on_event=event))
    except LabctlError as exc:
        raise _fail(exc) from None
    finally:
        if awake is not None:
            awake.stop()
        clock.close()
    err_console.print(f"agent {robot} ended: {outcome.reason} (exit {outcome.exit_code}); session {folder}")
    raise typer.Exit(outcome.exit_code)


@app.command()
def replay(
    session: Annotated[str, typer.Argument(help="Session folder.")],
    controller: Annotated[Optional[str], typer.Option(help="What-if: re-run with this controller (adrc or pi).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="What-if: override a profile field, e.g. leader_gains.wbar=[2,2].")] = None,
    rerun: Annotated[Optional[str], typer.Option(help="Play back into Rerun: spawn | save:PATH.rrd | serve:HOST:PORT | connect:URL.")] = None,
    speed: Annotated[float, typer.Option(help="Rerun playback speed: 1 = real time, 10 = ten times, 0 = all at once.")] = 0.0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Re-run the controllers on a session's recorded inputs.

    Default: verify that they reproduce the recorded commands bit for bit (exit 1 naming the
    first divergent tick and robot otherwise). With --controller/--set: a what-if comparison on
    the same recorded inputs (open loop). With --rerun: play the session back into Rerun.
    """
    from labctl.session.replay import verify, what_if

    t_read = time.perf_counter()
    s = _read_session(session)
    t_read = time.perf_counter() - t_read
    if rerun is not None:
        from labctl.session.playback import play_to_rerun

        try:
            wall = play_to_rerun(s, rerun, speed, None if quiet else err_console)
        except LabctlError as exc:
            raise _fail(exc) from None
        err_console.print(f"played {s.summary_line()} into Rerun ({rerun}) in {wall:.2f} s")
        return
    if controller is not None or set_:
        try:
            other = _apply_sets(s.profile, set_ or [], controller)
        except LabctlError as exc:
            raise _fail(exc) from None
        recorded = s.to_runlog()
        with _progress("what-if", quiet) as bar:
            task = bar.add_task("what-if", total=len(s.ticks))
            t0 = time.perf_counter()
            alt = what_if(s, other, lambda d, t: bar.update(task, completed=d))
            wall = time.perf_counter() - t0
        rows = [("recorded " + s.profile.controller, profile_metrics(recorded, s.profile)),
                (f"what-if {other.controller}", profile_metrics(alt, other))]
        console.print(metrics_table("Recorded vs what-if on the same recorded poses (open loop)", rows))
        diff = np.nanmax(np.abs(alt.command - recorded.command)) if recorded.command.size else 0.0
        err_console.print(f"what-if over {len(s.ticks)} ticks in {wall:.3f} s; largest command difference {diff:.4g}")
        return
    with _progress("verify", quiet) as bar:
        task = bar.add_task("verify", total=len(s.ticks))
        t0 = time.perf_counter()
        result = verify(s, lambda d, t: bar.update(task, completed=d))
        wall = time.perf_counter() - t0
    total = wall + t_read
    speedup = s.duration_s / total if total > 0 else math.inf
    agents = s.meta.get("agents") or []
    if agents:
        err_console.print(f"robots with agents ({', '.join(agents)}) are verified from the agents' own sessions")
    faults = _faults_line(s.faults)
    err_console.print(f"session {s.state}: {s.meta.get('reason', 'no reason recorded')}" + (f"; {faults}" if faults else "; no faults recorded"),
                      markup=False, highlight=False)
    if s.truncated:
        recorded = s.recorded_ticks
        err_console.print(
            f"replayed the readable part only: {result.ticks} ticks ({s.duration_s:.2f} s)"
            + (f" of {recorded} recorded" if recorded else "") + " (see the warning above)", markup=False, highlight=False,
        )
    if result.identical:
        err_console.print(
            f"replay reproduces all {result.commands} commands of {result.ticks} ticks bit for bit "
            f"({s.duration_s:.2f} s of session: read {t_read:.3f} s + replay {wall:.3f} s, {speedup:.0f}× real time)"
        )
        return
    d = result.divergence
    err_console.print(f"[red]replay diverges[/] at tick {d.tick} ({d.tick * s.profile.tick_s:.3f} s), robot {d.robot}: recorded {d.recorded}, replayed {d.replayed}")
    raise typer.Exit(EXIT_DIVERGED)


@app.command()
def report(
    sessions: Annotated[list[str], typer.Argument(help="One or more session folders (several share the figures' axes).")],
    out: Annotated[Optional[Path], typer.Option(help="Folder for the PNG figures and metrics.json (default: SESSION/report).")] = None,
) -> None:
    """Paper-style figures (Figs. 4-8, 11-16) and the metrics table of recorded sessions."""
    from labctl.figures import write_figures

    loaded = [_read_session(ref) for ref in sessions]
    runs, rows, metrics_json = [], [], []
    for s in loaded:
        label = f"{s.profile.name} ({s.path.name})" if len({x.profile.name for x in loaded}) < len(loaded) else s.profile.name
        log = s.to_runlog()
        metrics = profile_metrics(log, s.profile)
        runs.append((label, log))
        rows.append((label, metrics))
        faults = s.faults
        metrics_json.append({"session": str(s.path), "label": label, "state": s.state, "truncated": s.truncated,
                             "problem": s.problem, "readable_ticks": len(s.ticks), "recorded_ticks": s.recorded_ticks,
                             "duration_s": s.duration_s, "faults_total": sum(faults.values()), "faults": faults,
                             "robots": metrics_to_json(metrics)})
        if faults:
            err_console.print(f"{label}: {_faults_line(faults)}", markup=False, highlight=False)
    target = out or (loaded[0].path / "report")
    paths = write_figures(runs, target)
    (target / "metrics.json").write_text(json.dumps(metrics_json, indent=2))
    console.print(metrics_table("Tracking errors (recorded)", rows))
    err_console.print(f"report: {target} ({len(paths)} figures, metrics.json)")


@app.command("sessions")
def sessions_list(root: Annotated[Path, typer.Argument(help="Sessions folder.")] = Path("sessions")) -> None:
    """List every session folder: when, profile, robots, controller, duration (from the log), faults and
    how the run ended (completed, interrupted, fault, preflight failed, unfinished, or damaged and why)."""
    from labctl.session.listing import list_sessions
    from labctl.session.reader import session_state

    try:
        listed = list_sessions(root)
    except LabctlError as exc:
        raise _fail(exc) from None
    table = Table(title=escape(f"Sessions in {root}"), header_style="bold")
    for col in ("session", "kind", "profile", "robots", "controller", "duration [s]", "ticks", "faults", "state", "detail"):
        table.add_column(escape(col), justify="right" if col in ("duration [s]", "ticks") else "left")
    for item in listed:
        meta = item.meta or {}
        extent = item.extent
        duration = item.duration_s
        faults = item.faults
        total = sum(faults.values())
        top = next(iter(faults.items()), None)
        if item.problems:
            readable = "" if extent is None else f" — readable: {extent.ticks} ticks, {extent.messages} messages"
            ended = f"; run {session_state(meta)}: {meta.get('reason', 'no reason recorded')}" if item.meta else ""
            detail = "; ".join(item.problems) + readable + ended
        else:
            detail = str(meta.get("reason", ""))
        table.add_row(
            escape(item.folder.name), escape(str(meta.get("kind", ""))), escape(str(meta.get("profile", ""))),
            escape(", ".join(meta.get("robots") or [])), escape(str(meta.get("controller", ""))),
            "?" if duration is None else f"{duration:.2f}", "?" if extent is None else str(extent.ticks),
            "—" if not total else escape(f"{total} ({top[0]} {top[1]})"), escape(item.state), escape(detail),
        )
    console.print(table)


@app.command()
def check(profile: Annotated[str, typer.Argument(help="Profile file or built-in name.")]) -> None:
    """Validate a profile; print it resolved (with defaults) and its formation graph."""
    from labctl.runtime.assembly import check_drivers

    try:
        p = resolve_profile(profile)
        check_drivers(p)
    except LabctlError as exc:
        raise _fail(exc) from None
    console.print_json(p.model_dump_json())
    graph = p.graph()
    console.print(f"[bold]formation[/] (leader {graph.root}, tracks {p.robot(graph.root).trajectory.kind}):")
    stack = [(graph.root, 1)]  # depth first, without recursion: a formation may be a 500-robot chain
    while stack:
        name, depth = stack.pop()
        console.print("  " * min(depth, 40) + ("└─ " if depth else "") + name, markup=False)
        stack.extend((child, depth + 1) for child in reversed(graph.children[name]))
    console.print(f"[bold]pose source[/]: {p.drivers.pose_source.driver}")
    for name in graph.order:
        console.print(f"[bold]link[/] {name}: {p.link_section(name).driver} (body {escape(repr(p.body_of(name)))})")


@profile_app.command("schema")
def profile_schema() -> None:
    """Print the JSON Schema of profiles (for editor completion and validation)."""
    console.print_json(json.dumps(Profile.model_json_schema()))


@app.command()
def drivers() -> None:
    """List the installed pose-source and robot-link drivers (entry points)."""
    from labctl.runtime.registry import POSE_SOURCES, ROBOT_LINKS, available

    for group, label in ((POSE_SOURCES, "pose sources"), (ROBOT_LINKS, "robot links")):
        console.print(f"[bold]{label}[/] ({group}):")
        for name, target in sorted(available(group).items()):
            console.print(f"  {name:12s} [dim]{target}[/]")


@profile_app.command("list")
def profile_list() -> None:
    """List the built-in profiles."""
    for name, path in sorted(bundled_profiles().items()):
        console.print(f"{name}  [dim]{path}[/]")


@app.command()
def version() -> None:
    """Print the labctl version."""
    console.print(__version__)


def main() -> None:
    """Entry point: run the CLI; user errors exit 2 without a traceback."""
    try:
        app()
    except LabctlError as exc:
        err_console.print(f"error: {exc}", highlight=False, markup=False)
        sys.exit(EXIT_BAD_INPUT)
