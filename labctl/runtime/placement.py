"""Where a writer process runs beside the tick: SCHED_OTHER, niced, off the tick's CPU.

Shared by the Rerun writer (:data:`labctl.telemetry.rerun.child.ENTRY`, which places itself
before any import starts a thread) and the session log's writer (:mod:`labctl.session.writer`,
which yields its policy and priority itself and is moved by ``labctl run`` when the tick is
pinned: it starts before the pin). Only ``os``: importing this starts no thread.
"""

from __future__ import annotations

import os
from pathlib import Path

WRITER_NICE = 10
"""Niceness a writer adds to itself (threads it makes afterwards inherit it): telemetry and the
session log yield the CPU to the control loop."""


def writer_cpus(tick: set[int], online: int) -> set[int]:
    """CPUs for a writer: all ``online`` CPUs but those of a tick thread pinned to fewer (the
    keep-awake pin, :mod:`labctl.runtime.keepawake`), so the writer never shares its CPU; the
    empty set (leave it where it is) when the tick may run anywhere. CPUs outside the process's
    cpuset are ignored by the kernel; none allowed at all leaves the writer where it is."""
    return set(range(online)) - tick


def yield_cpu(nice: int = WRITER_NICE, cpus: set[int] | None = None) -> None:
    """The calling thread back to SCHED_OTHER (a child of a SCHED_FIFO tick inherits SCHED_FIFO,
    where nice counts for nothing), ``nice`` added, then onto ``cpus`` when given; never raises."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError):
            pass


def move_off_tick(pid: int, online: int | None = None) -> set[int]:
    """Move every thread of process ``pid`` off the CPU the calling (tick) thread is pinned to
    (:func:`writer_cpus`); the CPUs it was moved to, empty when the tick is not pinned or the
    move failed (process gone, cpuset, no affinity here). Never raises."""
    try:
        cpus = writer_cpus(os.sched_getaffinity(0), online or os.cpu_count() or 1)
    except AttributeError:
        return set()
    if not cpus:
        return set()
    try:
        tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        tids = [pid]
    moved = False
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
            moved = True
        except OSError:
            continue  # a thread that ended meanwhile, or CPUs the cpuset does not allow
    return cpus if moved else set()
