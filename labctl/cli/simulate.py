"""``labctl sim``: profiles closed-loop against the plant simulator on a virtual clock."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from labctl.cli.common import (
    DEFAULT_PROFILE,
    EXIT_DIVERGED,
    AllowUncertified,
    JsonFlag,
    app,
    certificate_gate,
    effort_table,
    err_console,
    fail_with,
    human,
    metrics_brief,
    metrics_table,
    progress_bar,
    resolve_profile,
    sessions_option,
    with_overrides,
    write_figures_progress,
)
from labctl.cli.conventions import emit_json, examples
from labctl.errors import LabctlError
from labctl.settings import DEFAULT_SESSIONS

SIM_KEYS = ("ok", "sessions", "figures")
SIM_SESSION_KEYS = ("profile", "controller", "seed", "duration_s", "tick_s", "ticks", "wall_s", "realtime_factor",
                    "bounded", "robots", "effort", "status", "session")


@app.command(epilog=examples("labctl sim paper-exp1-adrc paper-exp1-pi --figures", "labctl sim profiles/paper-exp2-adrc.yaml --duration 10 --seed 3 --json",
                                json_keys=f"{', '.join(SIM_KEYS)}; each of sessions: {', '.join(SIM_SESSION_KEYS)}."))
def sim(
    profiles: Annotated[Optional[list[str]], typer.Argument(help="Profile files or profile names (default: paper-exp1-adrc).", metavar="PROFILE...")] = None,
    out: Annotated[Path, sessions_option("Sessions folder: one session per profile (log.mcap, summary.json, runlog.npz).")] = DEFAULT_SESSIONS,
    figures: Annotated[bool, typer.Option("--figures", help="Write PNG figures like the paper's Figures 4-8.")] = False,
    duration: Annotated[Optional[float], typer.Option(help="Override duration_s [s].")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Override the noise seed.")] = None,
    controller: Annotated[Optional[str], typer.Option(help="Override the controller: adrc or pi.")] = None,
    record: Annotated[bool, typer.Option(help="Write the session log (log.mcap) as the run goes.")] = True,
    rerun: Annotated[bool, typer.Option("--rerun", help="Also save each run as telemetry.rrd in its session (open with `rerun FILE`).")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    as_json: JsonFlag = False,
    allow_uncertified: AllowUncertified = False,
) -> None:
    """Run profiles closed-loop against the plant simulator on a virtual clock, as fast as the CPU allows."""
    from labctl.cli.sim_interrupt import drain, kept_line, stop_reason
    from labctl.metrics import command_effort, metrics_to_json, profile_metrics, run_is_bounded
    from labctl.runtime.signals import signals_deferred
    from labctl.session.format import SessionError, new_session_dir, status_of
    from labctl.session.recorder import SessionRecorder
    from labctl.sim.experiment import simulate

    refs = profiles or [DEFAULT_PROFILE]
    try:
        loaded = [with_overrides(resolve_profile(r), duration, seed, controller) for r in refs]
        certificates = [certificate_gate(p, allow_uncertified) for p in loaded]
        if rerun:
            from labctl.extras import RERUN, require

            require("--rerun", RERUN)
    except LabctlError as exc:
        raise fail_with(exc) from None
    rows, efforts, summary, logs, ok = [], [], [], [], True
    with signals_deferred() as stop:  # a signal ends the run after the tick in progress (labctl.cli.sim_interrupt)
        for profile, certificate in zip(loaded, certificates):
            try:
                folder = new_session_dir(out, profile.name)
                recorder = SessionRecorder(folder, profile, "sim", {"certificate": certificate}, chunked=True) if record else None
            except (OSError, SessionError) as exc:
                raise fail_with(SessionError(f"cannot create a session under {out}: {exc}")) from None
            stop.on_repeat = None if recorder is None else recorder.abandon  # a second signal abandons the drain
            with progress_bar(profile.name, quiet) as bar:
                task = bar.add_task("sim", total=profile.n_ticks())
                t0 = time.perf_counter()
                log = simulate(profile, lambda done, total: bar.update(task, completed=done), recorder, stop=stop.noted)
                wall = time.perf_counter() - t0
            metrics = profile_metrics(log, profile)
            effort = command_effort(log)
            bounded = run_is_bounded(log)
            cut = int(log.t.size) < profile.n_ticks()  # stopped by a signal
            code = stop.exit_code if cut else 0 if bounded else EXIT_DIVERGED
            ok &= bounded and not cut
            log.save_npz(folder / "runlog.npz")
            result = {
                "profile": profile.name,
                "controller": profile.controller,
                "seed": profile.seed,
                "duration_s": profile.duration_s,
                "tick_s": profile.tick_s,
                "ticks": int(log.t.size),
                "wall_s": wall,
                "realtime_factor": log.t.size * profile.tick_s / wall if wall > 0 else math.inf,
                "bounded": bounded,
                "robots": metrics_to_json(metrics),
                "effort": effort,
                "status": status_of(code),
            }
            (folder / "summary.json").write_text(json.dumps(result, indent=2))
            if recorder is not None:
                if cut:
                    drain(recorder, stop, err_console)
                recorder.finalize(exit_code=code, reason=stop_reason(stop, profile, int(log.t.size)) if cut
                                  else "simulation completed" if bounded else "diverged", metrics=metrics_brief(metrics))
            if rerun and not stop.noted():
                import rerun as rr

                from labctl.telemetry.rerun import log_runlog

                stream = rr.RecordingStream(application_id="labctl", recording_id=folder.name)
                stream.save(str(folder / "telemetry.rrd"))
                log_runlog(stream, log, profile)
                stream.flush()
                stream.disconnect()
            summary.append({**result, "session": str(folder)})
            rows.append((profile.name, metrics))
            efforts.append((profile.name, effort))
            logs.append((profile.name, log))
            if cut:
                err_console.print(kept_line(stop, profile, int(log.t.size), recorder, folder), markup=False, highlight=False)
            else:
                err_console.print(
                    f"{profile.name}: {log.t.size} ticks in {wall:.3f} s ({result['realtime_factor']:.0f}× real time"
                    + (", with recording" if record else "") + f") → {folder}"
                    + ("" if bounded else " — [red]DIVERGED[/]")
                )
            if stop.noted():
                break  # the profiles after it are not run
    human(as_json).print(metrics_table("Tracking errors (simulation)", rows))
    human(as_json).print(effort_table("Control effort (applied commands, whole run)", efforts))
    fig_dir = None
    if figures and stop.noted():
        err_console.print("figures: not drawn (interrupted)")
    elif figures:
        fig_dir = (out / f"comparison-{'-vs-'.join(n for n, _ in logs)}") if len(logs) > 1 else Path(summary[0]["session"]) / "figures"
        paths = write_figures_progress(logs, fig_dir, loaded, quiet)
        err_console.print(f"figures: {fig_dir} ({len(paths)} PNG)")
    if as_json:
        emit_json({"ok": ok, "sessions": summary, "figures": None if fig_dir is None else str(fig_dir)})
    if stop.noted():
        raise typer.Exit(stop.exit_code)
    if not ok:
        raise typer.Exit(EXIT_DIVERGED)
