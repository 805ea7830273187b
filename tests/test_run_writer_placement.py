"""``labctl run --keep-cpu-awake on --rerun ...``: the tick is pinned before the Rerun writer
starts, so the writer moves off the tick's CPU (it reads the placement when it starts:
``labctl.telemetry.rerun.child.writer_cpus``); started the other way round it stayed on every
CPU, the tick's included. Every process the run started is gone after a Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.conftest import stop_processes

ENV = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}


def _affinity_settable() -> str | None:
    """Why a thread here cannot pin itself to one CPU, or None when it can."""
    if len(os.sched_getaffinity(0)) < 2:
        return "needs two CPUs: the writer moves to a CPU the tick is not pinned to"
    problem: list[str] = []

    def pin() -> None:  # in a thread of its own: the test's threads keep their CPUs
        try:
            os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        except OSError as exc:
            problem.append(f"CPU affinity cannot be set here: {exc}")

    t = threading.Thread(target=pin)
    t.start()
    t.join()
    return problem[0] if problem else None


def _children(pid: int) -> dict[int, str]:
    """Child processes of ``pid``: pid → command line."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(_affinity_settable() is not None, reason=str(_affinity_settable()))
def test_the_rerun_writer_of_labctl_run_runs_off_the_pinned_tick_cpu(tmp_path):
    log = (tmp_path / "run.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "60", "--out", str(tmp_path / "out"),
         "--no-keyboard", "--no-realtime-priority", "--keep-cpu-awake", "on", "--rerun", f"save:{tmp_path / 'w.rrd'}"],
        stdout=log, stderr=subprocess.STDOUT, env=ENV,
    )
    writer = spinner = None
    seen: tuple = ()
    try:
        deadline = time.monotonic() + 60  # start-up on a loaded machine; once both are there, 5 s more at most
        while time.monotonic() < deadline and proc.poll() is None:
            kids = _children(proc.pid)
            writer = next((pid for pid, cmd in kids.items() if "writer_process_main" in cmd), writer)
            spinner = next((pid for pid, cmd in kids.items() if "labctl.runtime.keepawake" in cmd), spinner)
            try:
                tick = os.sched_getaffinity(proc.pid)
                placed = os.sched_getaffinity(writer) if writer is not None else None
            except OSError:
                placed = None
            seen = (tick, placed)
            if placed is not None and len(tick) == 1 and spinner is not None:
                if not placed & tick:
                    break
                deadline = min(deadline, time.monotonic() + 5.0)  # the writer moves within ms of its start
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "run.log").read_text()
        assert writer is not None and spinner is not None, _children(proc.pid)
        tick, placed = seen
        assert len(tick) == 1, f"the tick was never pinned: {tick}"
        assert placed is not None and not placed & tick, f"writer on {placed}, tick pinned to {tick}"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 130, (tmp_path / "run.log").read_text()
        assert not _alive(spinner), "the keep-awake spinner outlived the run"
        end = time.monotonic() + 30
        while _alive(writer) and time.monotonic() < end:  # it finishes the .rrd by itself, bounded
            time.sleep(0.1)
        assert not _alive(writer), "the Rerun writer did not finish within 30 s"
    finally:
        stop_processes([proc])
        log.close()
        for pid, marker in ((writer, "writer_process_main"), (spinner, "labctl.runtime.keepawake")):
            if pid is not None and _alive(pid) and marker in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                os.kill(pid, signal.SIGKILL)
