"""``labctl sessions``, ``labctl replay`` and ``labctl report``: recorded sessions, read defensively."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from labctl.errors import LabctlError
from labctl.cli.common import (
    EXIT_DIVERGED,
    EXIT_INCOMPLETE,
    JsonFlag,
    apply_sets,
    app,
    check_file_writable,
    err_console,
    fail_with,
    human,
    metrics_table,
    progress_bar,
    rerun_target,
    write_figures_progress,
)
from labctl.cli.conventions import emit_json, examples
from labctl.settings import DEFAULT_SESSIONS, SESSIONS

REPLAY_KEYS = ("session", "mode", "state", "reason", "ticks", "truncated", "faults", "identical", "commands",
               "divergence", "read_s", "replay_s")
"""--json of labctl replay (verify); a what-if has session, mode, controller, ticks, largest_command_difference, runs.
read_s [s]: until the inputs are ready, including the tick's imports, which overlap the read (a child reads the log)."""
REPORT_KEYS = ("out", "figures", "sessions")
SESSIONS_KEYS = ("root", "sessions")
SESSION_ITEM_KEYS = ("session", "path", "kind", "profile", "robots", "controller", "duration_s", "ticks",
                     "faults_total", "faults", "state", "problems", "reason")

def open_session(ref: str, inputs_only: bool = False, child=None, provisional: bool = False):
    """A session read back; a damaged one with nothing to use is exit 1, a path that is not a
    session (or one from a newer labctl) exit 2 — both one message, no traceback. ``child``,
    ``provisional``: its log already being read (see :func:`labctl.session.reader.read_session`;
    a provisional session is then settled by :func:`settled`).

    The records read (acyclic dicts and lists, ~1 million objects for a minute at 200 Hz) are
    moved out of the cyclic collector's sight (``gc.freeze``): otherwise the first collection
    after the read scans them all, and the next ones again (~150 ms for a minute). Reference
    counting still frees them; this command's process ends soon after.
    """
    from labctl.session.reader import read_session

    return _usable(lambda: read_session(ref, inputs_only, child, provisional))


def settled(session):
    """A session read ``provisional`` once its whole log is checked (itself if the log is whole;
    else as the full check reads it, warned about as :func:`open_session` does)."""
    return session if session.pending is None else _usable(session.confirmed)


def _usable(read):
    import gc

    from labctl.session.reader import SessionDamaged

    try:
        session = read()
    except SessionDamaged as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(1) from None  # the session's data is unusable: the run's record fails, not the input
    except LabctlError as exc:
        raise fail_with(exc) from None
    gc.freeze()
    if session.truncated:
        err_console.print(f"[yellow]warning:[/] {escape(str(session.path))}: {escape(session.summary_line())}")
    return session


def faults_line(faults: dict[str, int], top: int = 5) -> str:
    """``N faults: cause ×n, ...`` (largest first), or '' without any."""
    total = sum(faults.values())
    if not total:
        return ""
    shown = [f"{cause} ×{n}" for cause, n in list(faults.items())[:top] if n]
    more = len([n for n in faults.values() if n]) - len(shown)
    return f"{total} faults recorded: " + ", ".join(shown) + (f", and {more} more causes" if more > 0 else "")



@app.command(epilog=examples("labctl replay sessions/SESSION --json", "labctl replay sessions/SESSION --controller pi --set leader_gains.wbar=[2,2]",
                                json_keys=f"{', '.join(REPLAY_KEYS)} (verify); session, mode, controller, ticks, "
                                "largest_command_difference, runs (what-if)."))
def replay(
    session: Annotated[str, typer.Argument(help="Session folder.")],
    controller: Annotated[Optional[str], typer.Option(help="What-if: re-run with this controller (adrc or pi).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="What-if: override a profile field, e.g. leader_gains.wbar=[2,2].")] = None,
    rerun: Annotated[Optional[str], typer.Option(help="Play back into Rerun: spawn[:PORT] | save:PATH.rrd | serve:HOST:PORT | connect:URL.")] = None,
    speed: Annotated[float, typer.Option(help="Rerun playback speed: 1 = real time, 10 = ten times, 0 = all at once.")] = 0.0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """Re-run the controllers on a session's recorded inputs.

    Default: verify that they reproduce the recorded commands bit for bit (exit 1 naming the
    first divergent tick and robot otherwise). With --controller/--set: a what-if comparison on
    the same recorded inputs (open loop). With --rerun: play the session back into Rerun.

    Exit codes of a verify: 0 every recorded command reproduced; 1 a command
    differs, or the session is unusable; 2 bad input; 5 the log is cut (damaged,
    or ended early when the run was killed) and its readable part reproduces:
    an incomplete verification.
    """
    if as_json and rerun is not None:
        raise fail_with(LabctlError("--json does not apply to a --rerun playback"))
    if rerun is not None:
        try:
            rerun_target(rerun)  # a bad target or an .rrd that cannot be written: exit 2 before reading
        except LabctlError as exc:
            raise fail_with(exc) from None
    verifying = rerun is None and controller is None and not set_
    t_read = time.perf_counter()
    child = None
    if verifying:  # the log is read in a child while this process imports the tick (on two cores)
        from labctl.session.files import LOG_FILE
        from labctl.session.reader import session_folder
        from labctl.session.replay_inputs import read_in_child

        child = read_in_child(session_folder(session) / LOG_FILE)
    from labctl.session.replay import verify, what_if

    s = open_session(session, inputs_only=verifying, child=child, provisional=True)  # a verify needs the inputs only
    t_read = time.perf_counter() - t_read
    if rerun is not None:
        from labctl.session.playback import play_to_rerun

        try:
            wall = play_to_rerun(s, rerun, speed, None if quiet else err_console)
        except LabctlError as exc:
            raise fail_with(exc) from None
        err_console.print(f"played {s.summary_line()} into Rerun ({rerun}) in {wall:.2f} s")
        return
    if controller is not None or set_:
        from labctl.metrics import metrics_to_json, profile_metrics

        try:
            other = apply_sets(s.profile, set_ or [], controller)
        except LabctlError as exc:
            raise fail_with(exc) from None
        recorded = s.to_runlog()
        with progress_bar("what-if", quiet) as bar:
            task = bar.add_task("what-if", total=s.tick_count)
            t0 = time.perf_counter()
            alt = what_if(s, other, lambda d, t: bar.update(task, completed=d))
            wall = time.perf_counter() - t0
        rows = [("recorded " + s.profile.controller, profile_metrics(recorded, s.profile)),
                (f"what-if {other.controller}", profile_metrics(alt, other))]
        human(as_json).print(metrics_table("Recorded vs what-if on the same recorded poses (open loop)", rows))
        import numpy as np

        diff = float(np.nanmax(np.abs(alt.command - recorded.command))) if recorded.command.size else 0.0
        err_console.print(f"what-if over {len(s.ticks)} ticks in {wall:.3f} s; largest command difference {diff:.4g}")
        if as_json:
            emit_json({"session": str(s.path), "mode": "what-if", "controller": other.controller, "ticks": len(s.ticks),
                       "largest_command_difference": diff,
                       "runs": [{"label": label, "robots": metrics_to_json(m)} for label, m in rows]})
        return
    while True:  # once; again if the rest of the log, checked meanwhile, ends its readable part sooner
        with progress_bar("verify", quiet) as bar:
            task = bar.add_task("verify", total=s.tick_count)
            t0 = time.perf_counter()
            result = verify(s, lambda d, t, task=task: bar.update(task, completed=d))
            wall = time.perf_counter() - t0
        whole = settled(s)
        if whole is s:
            break
        s = whole
    total = wall + t_read
    speedup = s.duration_s / total if total > 0 else math.inf
    agents = s.meta.get("agents") or []
    if agents:
        err_console.print(f"robots with agents ({', '.join(agents)}) are verified from the agents' own sessions")
    faults = faults_line(s.faults)
    err_console.print(f"session {s.state}: {s.meta.get('reason', 'no reason recorded')}" + (f"; {faults}" if faults else "; no faults recorded"),
                      markup=False, highlight=False)
    if s.truncated and not result.identical:
        recorded = s.recorded_ticks
        err_console.print(
            f"replayed the readable part only: {result.ticks} ticks ({s.duration_s:.2f} s)"
            + (f" of {recorded} recorded" if recorded else "") + " (see the warning above)", markup=False, highlight=False,
        )
    d = result.divergence
    if as_json:
        emit_json({
            "session": str(s.path), "mode": "verify", "state": s.state, "reason": s.meta.get("reason"),
            "ticks": result.ticks, "truncated": s.truncated, "faults": s.faults, "identical": result.identical,
            "commands": result.commands, "read_s": t_read, "replay_s": wall,
            "divergence": None if result.identical else {
                "tick": d.tick, "time_s": d.tick * s.profile.tick_s, "robot": d.robot,
                "recorded": d.recorded, "replayed": d.replayed},
        })
    if result.identical:
        err_console.print(
            f"replay reproduces all {result.commands} commands of {'the ' if s.truncated else ''}{result.ticks} "
            f"{'readable ' if s.truncated else ''}ticks bit for bit "
            f"({s.duration_s:.2f} s of session: read with the tick's imports {t_read:.3f} s + replay {wall:.3f} s, "
            f"{speedup:.0f}× real time)"
            + (cut_line(s) if s.truncated else ""), markup=False, highlight=False,
        )
        if s.truncated:
            raise typer.Exit(EXIT_INCOMPLETE)
        return
    err_console.print(f"[red]replay diverges[/] at tick {d.tick} ({d.tick * s.profile.tick_s:.3f} s), robot {d.robot}: recorded {d.recorded}, replayed {d.replayed}")
    raise typer.Exit(EXIT_DIVERGED)


def cut_line(s) -> str:
    """Where a truncated session's log is cut and why, for the end of the replay's summary line."""
    last, recorded = s.last_tick, s.recorded_ticks
    readable = f"{s.tick_count} of the {recorded} recorded ticks readable; " if recorded and recorded > s.tick_count else ""
    return (f"; the log is cut after tick {'-' if last is None else last} ({readable}{s.problem}): "
            f"an incomplete verification, exit {EXIT_INCOMPLETE}")


@app.command(epilog=examples("labctl report sessions/A sessions/B --out figures/",
                                json_keys=f"{', '.join(REPORT_KEYS)} (sessions: what metrics.json holds)."))
def report(
    sessions: Annotated[list[str], typer.Argument(help="One or more session folders (several share the figures' axes).", metavar="SESSION...")],
    out: Annotated[Optional[Path], typer.Option(help="Folder for the PNG figures and metrics.json (default: SESSION/report).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """Paper-style figures (Figs. 4-8, 11-16) and the metrics table of recorded sessions."""
    from labctl.metrics import metrics_to_json, profile_metrics

    try:
        if out is not None:  # before reading: the default, SESSION/report, is checked once it is known
            check_file_writable("--out", out / "metrics.json")
    except LabctlError as exc:
        raise fail_with(exc) from None
    loaded, runs, rows, metrics_json = [], [], [], []
    with progress_bar("report", quiet) as bar:
        task = bar.add_task("report", total=2 * len(sessions))  # read, then metrics, per session
        for ref in sessions:
            bar.update(task, description=f"reading {ref}")
            loaded.append(open_session(ref))
            bar.advance(task)
        for s in loaded:
            label = f"{s.profile.name} ({s.path.name})" if len({x.profile.name for x in loaded}) < len(loaded) else s.profile.name
            bar.update(task, description=f"metrics {label}")
            log = s.to_runlog()
            metrics = profile_metrics(log, s.profile)
            runs.append((label, log))
            rows.append((label, metrics))
            faults = s.faults
            metrics_json.append({"session": str(s.path), "label": label, "state": s.state, "truncated": s.truncated,
                                 "problem": s.problem, "readable_ticks": len(s.ticks), "recorded_ticks": s.recorded_ticks,
                                 "duration_s": s.duration_s, "faults_total": sum(faults.values()), "faults": faults,
                                 "robots": metrics_to_json(metrics)})
            bar.advance(task)
            if faults:
                err_console.print(f"{label}: {faults_line(faults)}", markup=False, highlight=False)
    target = out or (loaded[0].path / "report")
    try:
        check_file_writable("--out", target / "metrics.json")
    except LabctlError as exc:
        raise fail_with(exc) from None
    paths = write_figures_progress(runs, target, [s.profile for s in loaded], quiet)
    (target / "metrics.json").write_text(json.dumps(metrics_json, indent=2))
    human(as_json).print(metrics_table("Tracking errors (recorded)", rows))
    err_console.print(f"report: {target} ({len(paths)} figures, metrics.json)")
    if as_json:
        emit_json({"out": str(target), "figures": [str(p) for p in paths], "sessions": metrics_json})


@app.command("sessions", epilog=examples("labctl sessions", "labctl sessions --check",
                                            "LABCTL_SESSIONS=/data/sessions labctl sessions --json",
                                            json_keys=f"{', '.join(SESSIONS_KEYS)}; each of sessions: {', '.join(SESSION_ITEM_KEYS)}."))
def sessions_list(
    root: Annotated[Path, typer.Argument(help="Sessions folder.", envvar=SESSIONS, metavar="FOLDER")] = DEFAULT_SESSIONS,
    check: Annotated[bool, typer.Option("--check", help="Decode and check every record of each log, as `labctl replay` "
                                        "reads it (slower: every log is read whole); by default only its end records are.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """List every session folder: when, profile, robots, controller, duration (from the log), faults and
    how the run ended (completed, interrupted, fault, preflight failed, unfinished, or damaged and why)."""
    from labctl.session.listing import list_sessions
    from labctl.session.reader import session_state

    try:
        listed = list_sessions(root, check=check)
    except LabctlError as exc:
        raise fail_with(exc) from None
    table = Table(title=escape(f"Sessions in {root}"), header_style="bold")
    items = []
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
        items.append({
            "session": item.folder.name, "path": str(item.folder), "kind": meta.get("kind"), "profile": meta.get("profile"),
            "robots": list(meta.get("robots") or []), "controller": meta.get("controller"), "duration_s": duration,
            "ticks": None if extent is None else extent.ticks, "faults_total": total, "faults": dict(faults),
            "state": item.state, "problems": list(item.problems), "reason": meta.get("reason"),
        })
        table.add_row(
            escape(item.folder.name), escape(str(meta.get("kind", ""))), escape(str(meta.get("profile", ""))),
            escape(", ".join(meta.get("robots") or [])), escape(str(meta.get("controller", ""))),
            "?" if duration is None else f"{duration:.2f}", "?" if extent is None else str(extent.ticks),
            "—" if not total else escape(f"{total} ({top[0]} {top[1]})"), escape(item.state), escape(detail),
        )
    if as_json:
        emit_json({"root": str(root), "sessions": items})
    human(as_json).print(table)
