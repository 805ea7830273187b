"""The Rerun writer never competes with the tick for its CPU (issue 12: lateness with Rerun on):
started from a SCHED_FIFO tick thread pinned to one CPU, as ``labctl run`` starts it, every
thread of the writer runs SCHED_OTHER, niced, on the other CPUs."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from labctl.telemetry.rerun import RerunTarget, RerunTelemetry
from labctl.telemetry.rerun.child import WRITER_NICE, writer_cpus
from tests.conftest import load


def test_writer_cpus_are_the_ones_the_tick_is_not_pinned_to():
    assert writer_cpus({1}, 2) == {0}
    assert writer_cpus({3}, 4) == {0, 1, 2}
    assert writer_cpus({0, 1}, 2) == set()  # the tick may run anywhere: leave the writer be
    assert writer_cpus({0}, 1) == set()


def _threads(pid: int) -> list[tuple[int, int, set[int]]]:
    """(policy, nice, CPUs) of every thread of ``pid``."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        tid = int(task.name)
        try:
            nice = int((task / "stat").read_text().rsplit(")", 1)[1].split()[16])
            out.append((os.sched_getscheduler(tid), nice, os.sched_getaffinity(tid)))
        except (OSError, ProcessLookupError):
            continue  # a thread that ended meanwhile
    return out


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_writer_started_by_a_fifo_pinned_tick_thread_runs_niced_on_the_other_cpus(tmp_path):
    tick_cpu = max(os.sched_getaffinity(0))
    profile = load("paper-exp1-adrc", duration_s=1.0)
    sink = RerunTelemetry(profile, RerunTarget(mode="save", path=tmp_path / "w.rrd"))
    fifo: list[bool] = []

    def tick_thread() -> None:  # as labctl run: SCHED_FIFO (if permitted), pinned, then Rerun
        os.sched_setaffinity(0, {tick_cpu})
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            fifo.append(True)
        except OSError:
            fifo.append(False)
        sink.start()

    t = threading.Thread(target=tick_thread)
    t.start()
    t.join()
    try:
        pid = sink._proc.pid
        deadline = time.monotonic() + 20
        threads: list = []
        while time.monotonic() < deadline:  # until the SDK has started its threads
            threads = _threads(pid)
            if len(threads) > 2:
                break
            time.sleep(0.1)
        assert len(threads) > 2, "the writer started no SDK threads"
        base = os.getpriority(os.PRIO_PROCESS, 0)
        for policy, nice, cpus in threads:
            assert policy == os.SCHED_OTHER, (fifo, threads)
            assert nice >= min(base + WRITER_NICE, 19), threads
            assert tick_cpu not in cpus, (tick_cpu, threads)
    finally:
        sink.close()
        assert sink.wait_closed(30)
