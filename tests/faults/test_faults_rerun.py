"""The Rerun writer process under faults, in real-time daemon runs: a writer that stops reading
(SIGSTOP), dies (SIGKILL), writes garbage, and a viewer peer that accepts and never reads.
The run keeps its beat (loop probe), its exit code and its ticks; samples are dropped and
counted (``fault_counts``); close and wait_closed are bounded. Fakes only at the robot
boundary (scripted poses, recording links): the writer is the real child process."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from labctl.drivers.mock import RecordingLink, ScriptedPoseSource
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.telemetry.rerun import RerunTarget, RerunTelemetry
from tests.conftest import PROFILES, REPO, load, stop_processes
from tests.faults.probe_mocap_rerun import LoopProbe, busy_margin, runqueue_wait_s, stall_bound_s



@pytest.fixture(autouse=True)
def _no_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.setenv("CI", "1")


@pytest.fixture
def sinks():
    made: list[RerunTelemetry] = []
    yield made
    for sink in made:
        proc = sink._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait(10)


def _sink(sinks, path, **kw) -> RerunTelemetry:
    kw.setdefault("max_pending_bytes", 64 * 1024)
    kw.setdefault("socket_buffer_bytes", 4096)  # the kernel's minimum: a stopped writer backs up at once
    kw.setdefault("stall_s", 0.3)
    target = kw.pop("target", None) or RerunTarget(mode="save", path=path)
    sink = RerunTelemetry(load("paper-exp1-adrc", duration_s=2.0), target, **kw)
    sinks.append(sink)
    return sink


class _Timed:
    """Wraps the sink's close to measure it (the daemon calls it on its loop): wall time less
    the time the thread waited for a CPU, as the loop probe does."""

    def __init__(self, sink: RerunTelemetry) -> None:
        self.close_s = None
        inner = sink.close

        def close():
            t0, rq0 = time.monotonic(), runqueue_wait_s()
            try:
                inner()
            finally:
                self.close_s = time.monotonic() - t0 - (runqueue_wait_s() - rq0)

        sink.close = close


def _run(sink: RerunTelemetry, duration_s: float, at: dict[float, callable]):
    """A real-time run of paper-exp1 with the Rerun sink; ``at[t]()`` runs t s into the run.
    The loop probe watches from 0.3 s (after the daemon's open) to the end of the duration."""
    profile = load("paper-exp1-adrc", duration_s=duration_s)
    poses = profile.initial_poses()
    timed = _Timed(sink)
    with RealTimeClock() as clock:
        source = ScriptedPoseSource(lambda k: poses, clock)
        links = {name: RecordingLink(name) for name in profile.graph().order}
        daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[sink])

        async def main():
            probe = LoopProbe(window=(0.3, duration_s)).start()
            loop = asyncio.get_running_loop()
            for t, fn in at.items():
                loop.call_later(t, fn)
            try:
                return await daemon.run()
            finally:
                await probe.stop()
                main.probe = probe

        outcome = asyncio.run(main())
    return outcome, main.probe, timed.close_s


def _gone_within(proc, timeout_s: float) -> bool:
    try:
        proc.wait(timeout_s)
    except Exception:  # noqa: BLE001 - TimeoutExpired; the caller asserts
        return False
    return True


def test_a_stopped_writer_costs_counted_drops_never_the_beat(sinks, tmp_path):
    sink = _sink(sinks, tmp_path / "stopped.rrd")
    sink.start()
    pid = sink._proc.pid
    outcome, probe, close_s = _run(sink, 3.0, {0.5: lambda: os.kill(pid, signal.SIGSTOP)})
    assert outcome.exit_code == EXIT_OK, outcome.reason  # Rerun trouble never changes the run's outcome
    assert outcome.stats.ticks + outcome.stats.missed == 600  # missed: the busy machine
    assert probe.max_stall_s < stall_bound_s(), probe
    counts = sink.fault_counts()
    assert counts["dropped_send"] > 0 and counts["writer_stalls"] >= 1, counts  # >1: a slow start on a busy machine
    assert sink.samples_sent + sink.send_drops + sink.hub_drops == outcome.stats.ticks
    assert len(sink._out) <= sink.max_pending_bytes  # bounded, whatever the writer does
    assert "took nothing" in sink.status and "writer_stalls" in sink.trouble()
    assert close_s < 10 * sink.close_wait_s, close_s
    t0 = time.monotonic()
    assert not sink.wait_closed(0.5)  # a stopped writer never finishes by itself: killed, counted
    assert time.monotonic() - t0 < 0.5 + 1.0
    assert sink.fault_counts()["writer_killed_stopped"] == 1
    assert _gone_within(sink._proc, 5.0)


def test_a_writer_stopped_for_a_while_is_told_reading_again_and_finishes_the_file(sinks, tmp_path):
    sink = _sink(sinks, tmp_path / "paused.rrd", stall_s=0.5)
    sink.start()
    pid = sink._proc.pid
    outcome, probe, _ = _run(sink, 3.0, {0.5: lambda: os.kill(pid, signal.SIGSTOP),
                                         2.0: lambda: os.kill(pid, signal.SIGCONT)})
    assert outcome.exit_code == EXIT_OK
    assert probe.max_stall_s < stall_bound_s(), probe
    assert sink.fault_counts()["writer_stalls"] >= 1  # a niced writer on a busy machine may lag again
    assert sink.wait_closed(30) and sink.writer_exit_code == 0
    assert (tmp_path / "paused.rrd").stat().st_size > 0


def test_a_killed_writer_is_counted_and_its_samples_dropped(sinks, tmp_path):
    sink = _sink(sinks, tmp_path / "killed.rrd")
    sink.start()
    pid = sink._proc.pid
    outcome, probe, close_s = _run(sink, 2.0, {0.5: lambda: os.kill(pid, signal.SIGKILL)})
    assert outcome.exit_code == EXIT_OK, outcome.reason
    assert outcome.stats.ticks + outcome.stats.missed == 400  # missed: the busy machine
    assert probe.max_stall_s < stall_bound_s(), probe
    assert sink.writer_dead and sink.fault_counts()["writer_deaths"] == 1
    assert sink.send_drops > 0 and sink.samples_sent + sink.send_drops + sink.hub_drops == outcome.stats.ticks
    assert close_s < 10 * sink.close_wait_s, close_s
    assert sink.wait_closed(1.0) and sink.writer_exit_code == -signal.SIGKILL


def test_a_writer_that_sends_garbage_is_given_up_and_counted(sinks, tmp_path):
    # a real process in the writer's place that answers the config with bytes that are no message
    fake = tmp_path / "fake-python"
    fake.write_text(
        f"#!{sys.executable}\n"
        "import os, sys, time\n"
        "fd = int(sys.argv[-1])\n"
        "time.sleep(0.3)\n"
        "os.write(fd, (20).to_bytes(4, 'big') + b'not a status message')\n"
        "time.sleep(60)\n"
    )
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    sink = _sink(sinks, tmp_path / "garbage.rrd", python=str(fake))
    sink.start()
    outcome, probe, close_s = _run(sink, 1.5, {})
    assert outcome.exit_code == EXIT_OK, outcome.reason
    assert probe.max_stall_s < stall_bound_s(), probe
    assert sink.fault_counts()["writer_garbage"] == 1 and sink.writer_dead
    assert "not JSON" in sink.status
    assert _gone_within(sink._proc, 5.0)  # given up means killed, not left running
    assert close_s < 10 * sink.close_wait_s


def test_a_viewer_that_accepts_and_never_reads_does_not_reach_the_daemon(sinks, tmp_path):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    port = server.getsockname()[1]
    held: list[socket.socket] = []
    done = threading.Event()

    def accept_and_hold():  # a peer that takes the connection and never reads or answers
        server.settimeout(0.1)
        while not done.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            held.append(conn)

    thread = threading.Thread(target=accept_and_hold, daemon=True)
    thread.start()
    try:
        target = RerunTarget(mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy", path=tmp_path / "v.rrd")
        sink = _sink(sinks, None, target=target, flush_timeout_s=0.5, disconnect_timeout_s=1.0,
                     max_pending_bytes=8 << 20, socket_buffer_bytes=4 << 20)
        sink.start()
        outcome, probe, close_s = _run(sink, 2.0, {})
        assert outcome.exit_code == EXIT_OK, outcome.reason
        assert probe.max_stall_s < stall_bound_s(), probe
        assert sink.send_drops == 0  # the writer kept reading; the stuck peer is its problem alone
        assert close_s < 10 * sink.close_wait_s
        t0 = time.monotonic()
        assert sink.wait_closed(30), "the writer must give the peer up by itself"
        assert time.monotonic() - t0 < 10.0  # flush + disconnect timeouts, with margin
        assert held, "the viewer peer was never connected to"
    finally:
        done.set()
        thread.join(5)
        for conn in held:
            conn.close()
        server.close()


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def test_labctl_run_with_a_stopped_writer_exits_143_on_sigterm_within_two_seconds(tmp_path):
    """The real CLI: its Rerun writer SIGSTOPped mid-run; SIGTERM still ends the run at once with
    143, the session is finalised, the writer is killed and the trouble told."""
    env = {**os.environ, "RERUN_ANALYTICS": "0", "CI": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "labctl", "run", str(PROFILES / "paper-exp1-adrc.yaml"), "--duration", "30",
           "--out", str(tmp_path), "--rerun", f"save:{tmp_path / 'run.rrd'}"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    writer = None
    try:
        deadline = time.monotonic() + 30.0
        while writer is None:
            assert time.monotonic() < deadline and proc.poll() is None, "labctl run never started its writer"
            writer = next((c for c in _children(proc.pid) if b"writer_process_main" in _cmdline(c)), None)
            time.sleep(0.05)
        time.sleep(1.5)  # ticking by now, frames backing up
        os.kill(writer, signal.SIGSTOP)
        time.sleep(1.0)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if writer is not None and not _gone_pid(writer):
            os.kill(writer, signal.SIGKILL)
        stop_processes([proc])
    assert proc.returncode == 143, err[-2000:]
    assert took < 2.0 * busy_margin(), took
    assert "writer_killed_stopped 1" in err, err[-2000:]
    assert _gone_pid(writer)
    sessions = [p for p in tmp_path.iterdir() if (p / "session.json").exists()]
    assert len(sessions) == 1


def _gone_pid(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True
