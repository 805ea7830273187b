"""The motion-capture child process under faults, with the real child (motioncapture's mock
backend): stopped (SIGSTOP), killed (SIGKILL), garbage and oversized records written into its
real pipe (through ``/proc/PID/fd``), a flood, a child that never starts. The event loop keeps
its beat (loop probe), the bodies go stale (no frame is published) and the daemon stops the
robots, every fault is counted by cause (``fault_counts``), close ends within 2 s."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import stat
import struct
import sys
import time

import pytest

from labctl.drivers.mocap import MocapPoseSource, MocapSourceOptions
from labctl.drivers.mock import RecordingLink
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.runtime.ports import DriverError
from tests.conftest import load
from tests.faults.probe_mocap_rerun import LoopProbe, stall_bound_s

pytest.importorskip("motioncapture")

CLOSE_S = 2.0  # the bound on shutdown
BODIES = {"a": (1.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0), "b": (-1.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0)}


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.fixture
def sources():
    made: list[MocapPoseSource] = []
    yield made
    for s in made:
        pid = s.child_pid
        asyncio.run(s.close())
        if pid is not None and not _gone(pid):
            os.kill(pid, signal.SIGKILL)


def _source(sources, **kw) -> MocapPoseSource:
    opts = dict(system="mock", mock_bodies=BODIES, mock_frequency_hz=200, frame_timeout_s=0.3,
                restart_backoff_initial_s=0.2, restart_backoff_max_s=0.4, terminate_timeout_s=0.5)
    python = kw.pop("python", None)
    opts.update(kw)
    s = MocapPoseSource(MocapSourceOptions(**opts), RealTimeClock(), python=python)
    sources.append(s)
    return s


async def _until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        await asyncio.sleep(0.005)


async def _streaming(source: MocapPoseSource, other_than=()) -> int:
    await _until(lambda: source.state == "streaming" and source.child_pid not in (None, *other_than), 15.0,
                 "frames from a child")
    return source.child_pid


def _pipe_of(pid: int) -> int:
    """A descriptor onto the child's own frame pipe (the write end it inherited)."""
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        spec = json.loads(f.read().split(b"\0")[-2])
    return os.open(f"/proc/{pid}/fd/{spec['fd']}", os.O_WRONLY)


async def _closed_within(source: MocapPoseSource) -> float:
    t0 = time.monotonic()
    await source.close()
    return time.monotonic() - t0


def test_a_stopped_child_makes_the_bodies_stale_and_is_replaced(sources):
    source = _source(sources)

    async def run():
        await source.start()
        first = await _streaming(source)
        probe = LoopProbe().start()
        source.latest()
        os.kill(first, signal.SIGSTOP)
        stopped_at = time.monotonic()
        await asyncio.sleep(0.02)  # a frame already in the pipe may still come
        source.latest()
        fresh_during_stop = 0
        while source.restarts == 0:
            assert time.monotonic() - stopped_at < 10.0, source.status
            fresh_during_stop += source.latest() is not None
            await asyncio.sleep(0.005)
        status_after_loss = source.status
        second = await _streaming(source, other_than=(first,))
        await _until(lambda: source.latest() is not None, 5.0, "frames after the restart")
        await probe.stop()
        return first, second, fresh_during_stop, status_after_loss, probe

    first, second, fresh, status, probe = asyncio.run(run())
    assert fresh == 0  # nothing fresh while the child was stopped: the bodies went stale
    assert "stopped (SIGSTOP?)" in status and "restart #1" in status, status
    assert probe.max_stall_s < stall_bound_s(), probe
    counts = source.fault_counts()
    assert counts["child_silent"] == 1 and counts["restarts"] == 1 and counts["child_deaths"] == 0, counts
    assert _gone(first) and second != first


def test_close_with_a_stopped_child_ends_within_two_seconds(sources):
    source = _source(sources, frame_timeout_s=5.0, terminate_timeout_s=1.5)

    async def run():
        await source.start()
        pid = await _streaming(source)
        os.kill(pid, signal.SIGSTOP)  # SIGTERM stays pending: only SIGKILL ends it
        await asyncio.sleep(0.1)
        probe = LoopProbe().start()
        took = await _closed_within(source)
        await probe.stop()
        return pid, took, probe

    pid, took, probe = asyncio.run(run())
    assert took < CLOSE_S, took
    assert probe.max_stall_s < stall_bound_s(), probe  # close runs off the loop
    deadline = time.monotonic() + 5.0
    while not _gone(pid):
        assert time.monotonic() < deadline, "the stopped child outlived close()"
        time.sleep(0.01)
    assert source.state == "closed"


def test_a_killed_child_is_counted_and_restarted(sources):
    source = _source(sources)

    async def run():
        await source.start()
        first = await _streaming(source)
        probe = LoopProbe().start()
        os.kill(first, signal.SIGKILL)
        await _streaming(source, other_than=(first,))
        await probe.stop()
        return probe, await _closed_within(source)

    probe, took = asyncio.run(run())
    assert probe.max_stall_s < stall_bound_s(), probe
    counts = source.fault_counts()
    assert counts["child_deaths"] == 1 and counts["restarts"] == 1, counts
    assert "killed by signal 9" in source.last_error
    assert took < CLOSE_S


@pytest.mark.parametrize(
    ("garbage", "cause"),
    [
        (struct.pack("<I", 5) + b"Xjunk", "decode_errors"),  # a record of an unknown type
        (struct.pack("<I", 1 << 21) + b"F" * 64, "oversized"),  # a 2 MiB length prefix
        (struct.pack("<I", 0), "oversized"),  # an empty record
    ],
)
def test_garbage_in_the_childs_pipe_is_counted_and_the_child_replaced(sources, garbage, cause):
    source = _source(sources)

    async def run():
        await source.start()
        first = await _streaming(source)
        probe = LoopProbe().start()
        fd = _pipe_of(first)
        try:
            os.write(fd, garbage)
        finally:
            os.close(fd)
        await _streaming(source, other_than=(first,))
        await probe.stop()
        return first, probe

    first, probe = asyncio.run(run())
    assert probe.max_stall_s < stall_bound_s(), probe
    counts = source.fault_counts()
    assert counts[cause] == 1 and counts["restarts"] == 1, counts
    assert "undecodable record" in source.last_error
    assert _gone(first)


def test_a_flood_of_frames_keeps_the_beat(sources):
    source = _source(sources, mock_frequency_hz=10_000)

    async def run():
        await source.start()
        await _streaming(source)
        probe = LoopProbe().start()
        got = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            got += source.latest() is not None
            await asyncio.sleep(0.005)
        await probe.stop()
        return got, probe, await _closed_within(source)

    got, probe, took = asyncio.run(run())
    assert probe.max_stall_s < stall_bound_s(), probe
    assert got > 100  # the newest frame keeps arriving
    assert source.frames_received > 1000
    assert source.restarts == 0 and source.fault_counts()["decode_errors"] == 0
    assert took < CLOSE_S


def test_a_child_that_never_starts_is_a_driver_error_without_a_stall(sources, tmp_path):
    # a real process in the child's place that never says anything
    fake = tmp_path / "silent-python"
    fake.write_text(f"#!{sys.executable}\nimport time\ntime.sleep(60)\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    source = _source(sources, python=str(fake), connect_timeout_s=1.0)

    async def run():
        probe = LoopProbe().start()
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="gave no sign of life|no frame within connect_timeout_s"):
            await source.start()
        took = time.monotonic() - t0
        await probe.stop()
        return took, probe

    took, probe = asyncio.run(run())
    assert probe.max_stall_s < stall_bound_s(), probe
    assert took < 5.0 + CLOSE_S + 2.0  # start's own deadline, then a bounded close
    assert source.state == "closed" and source.child_pid is None


def test_the_daemon_stops_the_robots_while_the_child_is_stopped(sources):
    """End to end: mocap child → daemon → links. A SIGSTOPped child's bodies go stale, the
    supervisor stops every robot, the restarted child's frames resume them."""
    profile = load("paper-exp1-adrc", duration_s=5.0)  # room for the restart on a busy machine
    bodies = {name: (p.x, p.y, 0.0, math.cos(p.theta / 2), 0.0, 0.0, math.sin(p.theta / 2))
              for name, p in profile.initial_poses().items()}
    source = _source(sources, mock_bodies=bodies)
    links = {name: RecordingLink(name) for name in profile.graph().order}
    with RealTimeClock() as clock:
        source.clock = clock
        daemon = Daemon(profile, clock, source, links, install_signal_handlers=False)

        probe = LoopProbe(window=(0.0, 3.9))  # from just before the fault to the end of the run

        def at_tick(k: int) -> None:
            if k == 190:
                probe.start()
            elif k == 200:  # 1 s into the run: pre-flight and open are not under test
                os.kill(source.child_pid, signal.SIGSTOP)

        daemon._hooks.append(at_tick)

        async def main():
            try:
                return await daemon.run(), probe
            finally:
                await probe.stop()

        t0 = time.monotonic()
        outcome, probe = asyncio.run(main())
        took = time.monotonic() - t0
    assert outcome.exit_code == EXIT_OK, outcome.reason
    assert probe.max_stall_s < stall_bound_s(), probe
    stops = [e for e in outcome.events if e.kind == "stop" and e.time_s >= 0.9]
    assert {e.robot for e in stops} == set(profile.graph().order), outcome.events
    assert any("stale" in e.reason for e in stops)
    resumed = [e for e in outcome.events if e.kind == "resume" and e.time_s > stops[0].time_s]
    assert resumed, "the restarted child's fresh frames should resume the robots"
    assert outcome.faults.get("pose_source.child_silent") == 1, outcome.faults
    assert outcome.faults.get("pose_source.restarts") == 1, outcome.faults
    assert took < 5.0 + 1.0 + CLOSE_S + 2.0
