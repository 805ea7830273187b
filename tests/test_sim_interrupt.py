"""SIGINT/SIGTERM of a real ``labctl sim`` child: the run stops after the tick in progress, every
simulated tick reaches the log (the backlog is drained), the session is finalised as
interrupted with 130/143, and a second signal abandons the drain instead of waiting for a
stalled writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labctl.session.files import log_extent
from labctl.session.reader import read_session
from labctl.session.recorder import ABANDONED_WAIT_S, LOSSLESS_STALL_S
from tests.conftest import stop_processes

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


def _start_sim(out: Path) -> subprocess.Popen:
    """A 10-minute 3-robot sim (it never ends by itself within a test) recording under ``out``."""
    return subprocess.Popen([sys.executable, "-m", "labctl", "sim", "paper-exp1-adrc", "--duration", "600", "-q",
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)


def _writer_of(proc: subprocess.Popen, out: Path, timeout_s: float = 60.0) -> int:
    """The pid of the sim's writer process, once its log has its first block on disk."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        logs = list(out.glob("*/log.mcap"))
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        pids = children.read_text().split() if children.exists() else []
        if logs and logs[0].stat().st_size > 20_000 and pids:
            return int(pids[0])
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    raise AssertionError("the sim wrote no log within 60 s")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _let_ticks_queue_up(pid: int, cpu_s: float = 1.0, timeout_s: float = 30.0) -> None:
    """Until the sim has run ``cpu_s`` of CPU time with its writer stopped (far more ticks than
    the writer's pipe holds) or waits for the writer (its queue full: no CPU for 0.5 s)."""
    start, deadline = _cpu_s(pid), time.monotonic() + timeout_s
    last, idle_since = start, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = _cpu_s(pid)
        if now - start >= cpu_s or time.monotonic() - idle_since > 0.5:
            return
        if now != last:
            last, idle_since = now, time.monotonic()


def _run_interrupted(tmp_path: Path, signals: list[signal.Signals], resume: bool = True,
                     queue: bool = True) -> tuple[subprocess.Popen, str, float, Path]:
    """Start a sim, stop its writer (so ticks queue up, unless not ``queue``: the signals come
    while its pipe still takes them), send ``signals`` 1 s apart, let the writer go on (unless
    not ``resume``: it stays wedged); returns the ended process, its stderr, seconds from the
    last signal to its exit, and the session folder."""
    out = tmp_path / "sessions"
    proc = _start_sim(out)
    writer = None
    try:
        writer = _writer_of(proc, out)
        os.kill(writer, signal.SIGSTOP)
        if queue:
            _let_ticks_queue_up(proc.pid)
        for sig in signals:
            proc.send_signal(sig)
            time.sleep(1.0)
        sent = time.monotonic() - 1.0
        if resume:
            os.kill(writer, signal.SIGCONT)
        _, err = proc.communicate(timeout=120)
        return proc, err, time.monotonic() - sent, next(out.iterdir())
    finally:
        if writer is not None:
            try:
                os.kill(writer, signal.SIGCONT)
            except ProcessLookupError:
                pass  # ended with the sim, as it should
        stop_processes([proc])


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_the_sim_and_keeps_every_simulated_tick(tmp_path, sig, code):
    proc, err, _, folder = _run_interrupted(tmp_path, [sig])
    assert proc.returncode == code, err
    meta = json.loads((folder / "session.json").read_text())
    simulated = json.loads((folder / "summary.json").read_text())["ticks"]
    assert 0 < simulated < 120_000
    assert meta["status"] == "interrupted" and meta["exit_code"] == code
    assert meta["reason"].startswith(f"{sig.name}: stopped after tick {simulated - 1} ")
    assert meta["ticks"] == simulated and meta["last_tick"] == simulated - 1 and "recorder.writer_drops" not in meta["faults"]
    session = read_session(folder)
    assert not session.truncated and session.tick_count == simulated and session.last_tick == simulated - 1
    assert f"the log keeps all {simulated}" in err and "Traceback" not in err


def test_a_second_signal_abandons_the_drain(tmp_path):
    proc, err, after, folder = _run_interrupted(tmp_path, [signal.SIGINT, signal.SIGINT])
    assert proc.returncode == 130, err
    assert after < LOSSLESS_STALL_S  # not the stall deadline: the second signal ended the wait
    meta = json.loads((folder / "session.json").read_text())
    simulated = json.loads((folder / "summary.json").read_text())["ticks"]
    assert meta["status"] == "interrupted" and meta["faults"]["recorder.writer_drops"] > 0
    session = read_session(folder)
    assert session.tick_count == meta["ticks"] < simulated
    assert f"the log keeps {meta['ticks']} " in err and "Traceback" not in err


@pytest.mark.parametrize("queue", [False, True], ids=["pipe-took-all", "backlog-given-up"])
def test_a_second_signal_ends_the_wait_for_a_wedged_writer_and_the_log_is_not_overclaimed(tmp_path, queue):
    proc, err, after, folder = _run_interrupted(tmp_path, [signal.SIGINT, signal.SIGINT], resume=False, queue=queue)
    assert proc.returncode == 130, err
    assert after < 5 * ABANDONED_WAIT_S < LOSSLESS_STALL_S  # the writer got ABANDONED_WAIT_S, not the 60 s default
    meta = json.loads((folder / "session.json").read_text())
    simulated = json.loads((folder / "summary.json").read_text())["ticks"]
    faults = meta["faults"]
    on_disk = log_extent(folder).ticks
    assert meta["status"] == "interrupted" and meta["recorder_error"] and faults["recorder.write_error"] == 1
    assert meta["ticks"] == on_disk < simulated  # what the file holds, not what was handed over
    assert on_disk + faults.get("recorder.writer_drops", 0) + faults["recorder.lost"] == simulated
    assert f"the log keeps {on_disk} " in err and "the recording failed" in err
    assert "the log keeps all" not in err and "Traceback" not in err
