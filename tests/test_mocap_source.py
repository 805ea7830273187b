"""The mocap pose source against motioncapture's real ``mock`` backend in a real child process.

Every wait is bounded by a deadline; no assertion is about speed; every process is cleaned up
(the ``sources`` fixture closes whatever a test opened, and SIGKILLs a leftover child).
"""

from __future__ import annotations

import asyncio
import math
import os
import select
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from labctl.errors import ProfileError
from labctl.drivers.mocap import MocapPoseSource, MocapSourceOptions
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.ports import DriverError, PoseSource
from labctl.runtime.registry import POSE_SOURCES, validate_options

pytest.importorskip("motioncapture")

Q90Z = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
BODIES = {
    "robot1": (1.0, 2.0, 0.05, *Q90Z),
    "robot2": (-0.5, 0.25, 0.05, 1.0, 0.0, 0.0, 0.0),
    "hidden": (math.nan, math.nan, math.nan, 1.0, 0.0, 0.0, 0.0),
}


def options(**kw) -> MocapSourceOptions:
    # connect_timeout_s: the first frame of a child starting Python on a busy machine (CI with two busy
    # loops beside it took over 10 s once); no test here is about that timeout
    base = dict(system="mock", mock_bodies=BODIES, mock_frequency_hz=200, restart_backoff_initial_s=0.2,
                restart_backoff_max_s=0.8, connect_timeout_s=60.0)
    base.update(kw)
    return MocapSourceOptions(**base)


def gone(pid: int) -> bool:
    """True when ``pid`` no longer runs (absent, or a zombie nobody has reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


async def until(predicate, timeout: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)


async def collect(source: MocapPoseSource, n: int, timeout: float = 10.0):
    frames = []
    deadline = time.monotonic() + timeout
    while len(frames) < n:
        assert time.monotonic() < deadline, f"only {len(frames)} of {n} frames in {timeout} s ({source.status})"
        frame = source.latest()
        if frame is not None:
            frames.append(frame)
        await asyncio.sleep(0.002)
    return frames


@pytest.fixture
def sources():
    made: list[MocapPoseSource] = []
    yield made
    for s in made:
        pid = s.child_pid
        asyncio.run(s.close())
        if pid is not None and not gone(pid):
            os.kill(pid, signal.SIGKILL)


def make(sources, **kw) -> MocapPoseSource:
    s = MocapPoseSource(options(**kw), RealTimeClock())
    sources.append(s)
    return s


def test_satisfies_the_pose_source_port(sources):
    assert isinstance(make(sources), PoseSource)


def test_frames_arrive_with_increasing_counters_bodies_and_converted_poses(sources):
    source = make(sources)
    clock = source.clock

    async def run():
        await source.start()
        t0 = clock.now()
        frames = await collect(source, 30)
        return t0, frames, clock.now()

    t0, frames, t1 = asyncio.run(run())
    numbers = [f.frame_number for f in frames]
    assert all(b > a for a, b in zip(numbers, numbers[1:]))
    times = [f.receive_time for f in frames]
    assert all(b > a for a, b in zip(times, times[1:])) and t0 <= times[0] and times[-1] <= t1
    for f in frames:
        assert set(f.poses) == {"robot1", "robot2"}  # the NaN body is absent, not NaN
        assert f.capture_time is None
        r1 = f.poses["robot1"]
        assert (r1.x, r1.y, r1.theta) == pytest.approx((1.0, 2.0, math.pi / 2), abs=1e-6)
        assert f.poses["robot2"].theta == pytest.approx(0.0, abs=1e-9)
    assert source.bodies() == {"robot1", "robot2"}
    assert source.occluded["hidden"] >= 30
    assert source.state == "streaming" and source.restarts == 0 and source.health().up
    assert len(source.latencies) >= 30 and all(x >= 0.0 for x in source.latencies)


def test_y_up_and_yaw_offset_and_scale_reach_the_frames(sources):
    s = math.sqrt(0.5)
    source = make(sources, mock_bodies={"b": (1.0, 7.0, -3.0, s, 0.0, s, 0.0)}, up_axis="y",
                  yaw_offset_rad=math.pi, position_scale=0.5)

    async def run():
        await source.start()
        return (await collect(source, 3))[-1]

    pose = asyncio.run(run()).poses["b"]
    assert (pose.x, pose.y, pose.theta) == pytest.approx((0.5, 1.5, -math.pi / 2), abs=1e-6)


def test_sigkill_of_the_child_restarts_it_with_backoff_and_frames_resume(sources):
    source = make(sources)

    async def run():
        await source.start()
        before = await collect(source, 5)
        first = source.child_pid
        os.kill(first, signal.SIGKILL)
        await until(lambda: source.restarts >= 1, what="restart reported")
        assert "killed by signal 9" in source.last_error
        assert "restart #1" in source.status and source.state in ("restarting", "starting", "connecting",
                                                                   "connected", "streaming")
        await until(lambda: source.state == "streaming" and source.child_pid not in (None, first),
                    what="frames from a new child")
        source.latest()
        after = await collect(source, 5)
        return first, before, after

    first, before, after = asyncio.run(run())
    assert gone(first)
    assert after[0].frame_number > before[-1].frame_number  # numbering continues across children
    assert source.restart_delays[0] == pytest.approx(0.2)
    assert source.health().extra["restarts"] >= 1


def test_repeated_failures_back_off_exponentially_to_the_maximum(sources):
    # a child that stops producing frames (SIGSTOP) is lost after frame_timeout_s; a stopped
    # process ignores SIGTERM, so this also exercises the SIGKILL escalation
    source = make(sources, frame_timeout_s=0.3, terminate_timeout_s=0.2)

    async def run():
        await source.start()
        stopped = []
        for _ in range(4):
            await until(lambda: source.state == "streaming" and source.child_pid not in stopped, what="streaming")
            pid = source.child_pid
            stopped.append(pid)
            os.kill(pid, signal.SIGSTOP)
            n = len(source.restart_delays)
            await until(lambda: len(source.restart_delays) > n, what="restart after SIGSTOP")
        return stopped

    stopped = asyncio.run(run())
    assert "no frame for frame_timeout_s" in source.last_error
    assert source.restart_delays[:4] == pytest.approx([0.2, 0.4, 0.8, 0.8])
    assert all(gone(pid) for pid in stopped)


def test_close_leaves_no_child_process(sources):
    source = make(sources)

    async def run():
        await source.start()
        await collect(source, 2)
        pid = source.child_pid
        thread = source._thread
        await source.close()
        await source.close()  # idempotent
        return pid, thread

    pid, thread = asyncio.run(run())
    assert gone(pid)
    with pytest.raises(ChildProcessError):  # already reaped by us, not left as a zombie
        os.waitpid(pid, os.WNOHANG)
    assert not thread.is_alive()
    assert source.state == "closed" and source.child_pid is None


def test_child_dies_with_its_parent_process(tmp_path):
    """PR_SET_PDEATHSIG: a daemon killed with SIGKILL leaves no mocap child behind."""
    script = textwrap.dedent(
        """
        import asyncio, sys
        from labctl.drivers.mocap import MocapPoseSource, MocapSourceOptions
        from labctl.runtime.clock import RealTimeClock
        async def main():
            s = MocapPoseSource(MocapSourceOptions(system="mock", mock_bodies={"a": (0, 0, 0, 1, 0, 0, 0)}),
                                RealTimeClock())
            await s.start()
            while s.child_pid is None or s.state != "streaming":
                await asyncio.sleep(0.01)
            print(s.child_pid, flush=True)
            await asyncio.sleep(60)
        asyncio.run(main())
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([parent.stdout], [], [], 20.0)
        assert ready, "the parent process did not report its mocap child"
        child = int(parent.stdout.readline())
        assert not gone(child)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10.0
    while not gone(child):
        assert time.monotonic() < deadline, "mocap child outlived its parent"
        time.sleep(0.01)


def test_unreachable_vicon_does_not_block_the_parent(sources):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    source = MocapPoseSource(
        MocapSourceOptions(system="vicon", hostname=f"127.0.0.1:{port}", connect_timeout_s=30.0), RealTimeClock()
    )
    sources.append(source)

    async def run():
        await source.start()
        pid = source.child_pid
        loops = 0
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            assert source.latest() is None
            loops += 1
            await asyncio.sleep(0.005)
        health = source.health()
        await source.close()  # SIGTERM ends the child even inside connect's GIL-holding loop
        return pid, loops, health

    pid, loops, health = asyncio.run(run())
    assert loops >= 10  # the event loop kept running while the child is stuck in connect
    assert source.state == "closed" and gone(pid)
    assert not health.up and health.detail.startswith("connecting to vicon at 127.0.0.1")
    assert source.bodies() == set()


# -- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"system": "phasespace"}, "system = 'phasespace'"),
        ({"system": "vicon", "config": {"frequency": 5}}, "not read by the vicon backend"),
        ({"system": "mock", "config": {"frequency": "fast"}}, "expected an integer"),
        ({"system": "mock", "config": {"frequency": 0}}, "positive integer"),
        ({"system": "qualisys", "config": {"port": "22x"}}, "expected an integer"),
        ({"system": "vicon", "hostname": " "}, "hostname must name"),
        ({"system": "vicon", "config": {"hostname": "x"}}, "use the hostname option"),
        ({"system": "vicon", "mock_bodies": {"a": [0, 0, 0, 1, 0, 0, 0]}}, "only for system 'mock'"),
        ({"system": "mock", "mock_bodies": {"a(b": [0, 0, 0, 1, 0, 0, 0]}}, "no '('"),
        ({"system": "mock", "mock_bodies": {"a": [0, 0, 0]}}, "mock_bodies.a"),
        ({"system": "mock", "up_axis": "x"}, "up_axis = 'x'"),
        ({"system": "mock", "restart_backoff_initial_s": 5, "restart_backoff_max_s": 1}, "restart_backoff_max_s"),
        ({"system": "mock", "frame_timeout_s": 0}, "frame_timeout_s = 0"),
        ({"system": "mock", "hostnme": "x"}, "hostnme"),
    ],
)
def test_bad_options_are_profile_errors_naming_the_field(raw, message):
    with pytest.raises(ProfileError, match="drivers.pose_source") as info:
        validate_options(POSE_SOURCES, "drivers.pose_source", {"driver": "mocap", **raw})
    assert message in str(info.value)


def test_entry_point_builds_the_source():
    plugin, opts = validate_options(POSE_SOURCES, "drivers.pose_source", {"driver": "mocap", "system": "mock"})
    assert isinstance(opts, MocapSourceOptions)
    assert opts.backend_config() == {"frequency": "100"}
    vicon = MocapSourceOptions(system="vicon", hostname="10.0.0.5", config={"enable_objects": True})
    assert vicon.backend_config() == {"hostname": "10.0.0.5", "enable_objects": "1",
                                      "enable_pointclout": "0", "enable_pointcloud": "0"}


def test_a_child_that_cannot_start_is_a_driver_error_at_start(sources):
    source = MocapPoseSource(options(), RealTimeClock(), python="/bin/false")
    sources.append(source)
    with pytest.raises(DriverError, match="mocap mock: child exited"):
        asyncio.run(source.start())
    assert source.state == "closed" and source.restarts == 0


def test_a_missing_interpreter_is_a_driver_error_at_start(sources):
    source = MocapPoseSource(options(), RealTimeClock(), python="/nonexistent/python")
    sources.append(source)
    with pytest.raises(DriverError, match="cannot start /nonexistent/python"):
        asyncio.run(source.start())


def test_package_import_does_not_import_motioncapture_or_pydantic():
    code = "import sys, labctl.drivers.mocap; print('motioncapture' in sys.modules, 'pydantic' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_fault_counts_name_every_cause_and_count_occlusions(sources):
    source = make(sources)

    async def run():
        await source.start()
        await collect(source, 5)

    asyncio.run(run())
    counts = source.fault_counts()
    assert set(counts) == {"decode_errors", "oversized", "counter_out_of_range", "child_deaths", "child_silent", "child_errors",
                           "child_warnings", "dropped_in_child", "restarts", "occluded"}
    assert counts["occluded"] >= 5  # the NaN body of every published frame
    assert all(isinstance(v, int) and v >= 0 for v in counts.values())
    assert counts["decode_errors"] == counts["child_deaths"] == counts["restarts"] == 0
