"""The session log's writer beside the tick: in ``labctl run --keep-cpu-awake on`` it runs
SCHED_OTHER, niced as the Rerun writer, off the pinned tick's CPU (it starts before the pin and is
moved when the pin happens: ``labctl.runtime.placement.move_off_tick``); before, it stayed on every
CPU, the tick's included, at nice 0. A simulation's writer keeps its priority (not niced)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from labctl.runtime.placement import WRITER_NICE, move_off_tick
from labctl.session.recorder import SessionRecorder
from tests.conftest import load, stop_processes
from tests.test_run_writer_placement import ENV, _affinity_settable, _alive, _children

WRITER = "labctl.session.writer"


def _nice(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def _writer_ready(recorder: SessionRecorder) -> None:
    """Until the writer read its parameters (and placed itself): it has begun ``log.mcap``."""
    log = recorder.folder / "log.mcap"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (log.exists() and log.stat().st_size):
        time.sleep(0.02)
    assert log.exists() and log.stat().st_size, "the session writer never began its log"


@pytest.mark.parametrize("kind, niced", [("run", True), ("sim", False)])
def test_a_real_time_runs_session_writer_is_niced_a_simulations_is_not(tmp_path, kind, niced):
    recorder = SessionRecorder(tmp_path / kind, load("paper-exp1-adrc", duration_s=1.0), kind)
    try:
        _writer_ready(recorder)
        base = os.getpriority(os.PRIO_PROCESS, 0)
        assert _nice(recorder.writer_pid) == (min(base + WRITER_NICE, 19) if niced else base)
        assert os.sched_getscheduler(recorder.writer_pid) == os.SCHED_OTHER
    finally:
        recorder.close()


@pytest.mark.skipif(_affinity_settable() is not None, reason=str(_affinity_settable()))
def test_move_off_tick_moves_a_running_writer_off_the_cpu_the_calling_thread_is_pinned_to(tmp_path):
    recorder = SessionRecorder(tmp_path / "s", load("paper-exp1-adrc", duration_s=1.0), "run")
    tick_cpu = max(os.sched_getaffinity(0))
    moved: list[set[int]] = []

    def tick_thread() -> None:  # as labctl run's pin, in a thread of its own: the test's threads keep their CPUs
        os.sched_setaffinity(0, {tick_cpu})
        moved.append(move_off_tick(recorder.writer_pid))

    try:
        _writer_ready(recorder)
        t = threading.Thread(target=tick_thread)
        t.start()
        t.join()
        assert moved[0] and tick_cpu not in moved[0], moved
        assert tick_cpu not in os.sched_getaffinity(recorder.writer_pid)
    finally:
        recorder.close()
    assert recorder.write_error == "" and recorder.ticks == 0


@pytest.mark.skipif(_affinity_settable() is not None, reason=str(_affinity_settable()))
def test_the_session_writer_of_labctl_run_runs_niced_off_the_pinned_tick_cpu(tmp_path):
    log = (tmp_path / "run.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "60", "--out", str(tmp_path / "out"),
         "--no-keyboard", "--no-realtime-priority", "--keep-cpu-awake", "on"],
        stdout=log, stderr=subprocess.STDOUT, env=ENV,
    )
    writer = spinner = None
    seen: tuple = ()
    try:
        deadline = time.monotonic() + 60  # start-up on a loaded machine; once pinned, 5 s more at most
        while time.monotonic() < deadline and proc.poll() is None:
            kids = _children(proc.pid)
            writer = next((pid for pid, cmd in kids.items() if WRITER in cmd), writer)
            spinner = next((pid for pid, cmd in kids.items() if "labctl.runtime.keepawake" in cmd), spinner)
            try:
                tick = os.sched_getaffinity(proc.pid)
                placed = (os.sched_getaffinity(writer), _nice(writer)) if writer is not None else None
            except OSError:
                placed = None
            seen = (tick, placed)
            if placed is not None and len(tick) == 1 and spinner is not None:
                if not placed[0] & tick and placed[1] > 0:
                    break
                deadline = min(deadline, time.monotonic() + 5.0)  # it is moved within ms of the pin
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "run.log").read_text()
        assert writer is not None and spinner is not None, _children(proc.pid)
        tick, placed = seen
        assert len(tick) == 1, f"the tick was never pinned: {tick}"
        assert placed is not None and not placed[0] & tick, f"session writer on {placed[0]}, tick pinned to {tick}"
        assert placed[1] >= min(os.getpriority(os.PRIO_PROCESS, 0) + WRITER_NICE, 19), f"session writer at nice {placed[1]}"
        assert os.sched_getscheduler(writer) == os.SCHED_OTHER
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 130, (tmp_path / "run.log").read_text()
        assert not _alive(spinner), "the keep-awake spinner outlived the run"
        assert not _alive(writer), "the session writer outlived the run"  # the run waits for it to end the log
    finally:
        stop_processes([proc])
        log.close()
        for pid, marker in ((writer, WRITER), (spinner, "labctl.runtime.keepawake")):
            if pid is not None and _alive(pid) and marker in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                os.kill(pid, signal.SIGKILL)
