"""A writer process that wedges (SIGSTOPped, real child) at the end of a recording: the wait
for it ends (at once after :meth:`SessionRecorder.abandon`, even while waiting for its result),
it is killed, and the recorder's counts — and session.json — are those of the log on disk,
the rest counted lost (``labctl run``'s path through the recorder, as ``labctl sim``'s)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

from labctl.session.files import log_extent
from labctl.session.recorder import SessionRecorder
from labctl.session.writer import read_result
from tests.conftest import stop_processes


def _wait_on_disk(folder, ticks: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (folder / "log.mcap").exists() or log_extent(folder).ticks < ticks:
        assert time.monotonic() < deadline, "the writer did not write the first half"
        time.sleep(0.05)


def _release(proc: subprocess.Popen) -> None:
    """Continue (if the test failed before the recorder killed it) and reap the writer."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGCONT)
    stop_processes([proc])


def _wedged(tmp_path, one_second_sim) -> tuple[SessionRecorder, int]:
    """A `run` recorder whose writer wrote the first half of the ticks, then was SIGSTOPped
    and handed the second half (in its pipe, never written); returns it and the first half's count."""
    profile, samples = one_second_sim
    half = len(samples) // 2
    recorder = SessionRecorder(tmp_path / "s", profile, "run")
    for i in range(0, half, 4):
        recorder.consume(samples[i:min(i + 4, half)], 0)
    _wait_on_disk(recorder.folder, half)
    os.kill(recorder._proc.pid, signal.SIGSTOP)
    for i in range(half, len(samples), 4):
        recorder.consume(samples[i:i + 4], 0)
    return recorder, half


def test_a_killed_writer_leaves_the_counts_of_the_file(tmp_path, one_second_sim):
    recorder, half = _wedged(tmp_path, one_second_sim)
    try:
        recorder.close(timeout_s=1.0, stall_s=1.0)
        recorder.finalize(exit_code=130, reason="test")
    finally:
        _release(recorder._proc)
    meta = json.loads((recorder.folder / "session.json").read_text())
    assert recorder.ticks == log_extent(recorder.folder).ticks == half == meta["ticks"]
    assert meta["last_tick"] == half - 1 and meta["frames"] == half
    assert meta["recorder_error"] and meta["faults"]["recorder.lost"] == len(one_second_sim[1]) - half


def test_abandon_ends_the_wait_for_the_writers_result(tmp_path, one_second_sim):
    recorder, half = _wedged(tmp_path, one_second_sim)
    threading.Timer(0.5, recorder.abandon).start()  # as the second Ctrl-C's handler does
    t0 = time.monotonic()
    try:
        recorder.close(timeout_s=120.0, stall_s=120.0)
    finally:
        _release(recorder._proc)
    assert time.monotonic() - t0 < 30.0  # ABANDONED_WAIT_S (5 s) after the abandon, not 120 s
    assert recorder.ticks == half and recorder.write_error


def test_read_result_stops_waiting_when_told(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE)
    asked = time.monotonic() + 0.3
    t0 = time.monotonic()
    try:
        out, sent = read_result(proc, 60.0, stop=lambda: time.monotonic() > asked, stop_wait_s=0.2)
    finally:
        stop_processes([proc])
    assert time.monotonic() - t0 < 10.0 and proc.returncode is not None and (out, sent) == (b"", 0)
