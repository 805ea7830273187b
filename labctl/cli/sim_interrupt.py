"""SIGINT (Ctrl-C) or SIGTERM of ``labctl sim``: the run stops after the tick in progress, the
recording's backlog is handed to its writer process, and the session is finalised as
``interrupted`` with exit 130 / 143, as ``labctl run`` does.

The drain waits as long as the writer takes blocks (a full backlog is ``queue_length`` ticks, 60 s
of log at 200 Hz) but gives it up after ``LOSSLESS_STALL_S`` without progress, as the run's own
wait does, and then gives the writer up to ``LOSSLESS_STALL_S`` to end the file; a second signal
abandons either wait within ~0.1 s (:meth:`SessionRecorder.abandon`: the writer then gets
``ABANDONED_WAIT_S``). What was not written is counted in the session's ``recorder.writer_drops``
(never handed over) or ``recorder.lost`` (handed over, not in the file: the writer was killed);
the session's ``ticks`` are those the file holds. ``runlog.npz`` holds every simulated tick either way.
"""

from __future__ import annotations

import signal

from labctl.profile import Profile
from labctl.runtime.signals import DeferredSignals


def signal_name(signals: DeferredSignals) -> str:
    return "a signal" if signals.signum is None else signal.Signals(signals.signum).name


def stop_reason(signals: DeferredSignals, profile: Profile, ticks: int) -> str:
    """The session's reason: which signal, after which tick, how much of the run was simulated."""
    return (f"{signal_name(signals)}: stopped after tick {ticks - 1} ({ticks} of {profile.n_ticks()} ticks, "
            f"{ticks * profile.tick_s:.2f} of {profile.duration_s:g} s simulated)")


def drain(recorder, signals: DeferredSignals, console) -> None:
    """Hand the backlog to the writer process and end the log (see the module's docstring)."""
    from labctl.session.recorder import LOSSLESS_STALL_S

    if recorder.backlog_ticks:
        again = "Ctrl-C again" if signals.signum == signal.SIGINT else "a second signal"
        console.print(f"{signal_name(signals)}: writing the {recorder.backlog_ticks} queued ticks to the log "
                      f"({again} abandons them)", markup=False, highlight=False)
    recorder.close(timeout_s=LOSSLESS_STALL_S, stall_s=LOSSLESS_STALL_S)


def kept_line(signals: DeferredSignals, profile: Profile, ticks: int, recorder, folder) -> str:
    """What an interrupted run kept: every simulated tick in the log, or how many it holds (the
    recorder's counts are those of the file) and why the rest is missing."""
    head = f"{profile.name}: {stop_reason(signals, profile, ticks)}"
    if recorder is None:
        return f"{head}; not recorded (--no-record), runlog.npz → {folder}"
    if recorder.ticks == ticks and not recorder.write_error:
        kept = f"the log keeps all {ticks}"
    else:
        last = "-" if recorder.last_tick is None else recorder.last_tick
        why = (f"the recording failed ({recorder.write_error})" if recorder.write_error
               else "the drain was abandoned or the writer stalled")
        kept = (f"the log keeps {recorder.ticks} (to tick {last}; {ticks - recorder.ticks} not written: "
                f"{why}), runlog.npz all {ticks}")
    return f"{head}; {kept} → {folder}; session interrupted (exit {signals.exit_code})"
