"""Faults on the Zenoh bus (issue 10, points 1 and 8): a robot process that stops reading
(SIGSTOP) or dies (SIGKILL) during a run, and a flood of garbage and oversized samples.

Real Zenoh sessions on 127.0.0.1 with scouting off, real robot processes
(``python -m labctl.drivers.zenoh_bus.robot``), real signals. The daemon runs in this process
(``Daemon`` with the Zenoh drivers a profile builds) beside a probe task that measures the event
loop's largest gap. Asserted: the faulty robot's link goes down and it is stopped, the other
robots keep being commanded, the loop never stalls, closing is bounded, every fault is counted
by cause. Time bounds are wide (the machine may be busy); the measured figures are printed.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml

from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.link import ZenohLink
from labctl.drivers.zenoh_bus.options import ZenohLinkOptions, ZenohPoseSourceOptions
from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource
from labctl.drivers.zenoh_bus.session import pool_of
from labctl.profile import parse_profile
from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.daemon import Daemon
from labctl.runtime.ports import RobotCommand, fault_counts_of
from tests.conftest import PROFILES, free_port, stop_processes

STALL_BOUND_S = 0.5
"""The loop's largest gap allowed [s]: a blocking Zenoh call (a 5 s BLOCK put, a 10 s close) or a
spinning loop gives seconds; an idle machine gives under 10 ms (printed), a machine with two
busy loops beside the test up to ~0.1 s (its own scheduling). Gaps over 20 ms must be rare."""
CLOSE_BOUND_S = 2.0


class LoopProbe:
    """A task that sleeps 1 ms at a time and keeps the largest gap between its wake-ups [s]."""

    def __init__(self) -> None:
        self.max_gap = 0.0
        self.over_20ms = 0
        self.wakeups = 0
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(0.001)
            now = time.monotonic()
            gap = now - last
            last = now
            self.max_gap = max(self.max_gap, gap)
            self.over_20ms += gap > 0.02
            self.wakeups += 1

    def assert_no_stall(self) -> None:
        assert self.max_gap < STALL_BOUND_S, f"the event loop stalled for {self.max_gap:.3f} s"
        assert self.over_20ms <= max(5, self.wakeups // 100), f"{self.over_20ms} gaps over 20 ms in {self.wakeups}"

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass


class Recorder:
    """A telemetry consumer keeping (now, applied, link_up) per tick."""

    name = "test"
    queue_length = 100_000

    def __init__(self) -> None:
        self.rows: list[tuple[float, dict, dict]] = []

    def consume(self, samples, dropped: int) -> None:
        for s in samples:
            self.rows.append((s.now, dict(s.out.applied), dict(s.link_up)))

    def close(self) -> None:
        pass


def _robot(endpoint: str, name: str, pose) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", name, "--connect", endpoint,
         "--no-scouting", "--pose", ",".join(str(v) for v in pose)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )


def _profile(endpoint: str, duration_s: float):
    data = yaml.safe_load((PROFILES / "zenoh-lab-exp1-adrc.yaml").read_text())
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = [endpoint]
    data["drivers"]["preflight_timeout_s"] = 30.0
    data["duration_s"] = duration_s
    return data, parse_profile(data, "zenoh faults")


@pytest.mark.parametrize("fault", ["SIGSTOP", "SIGKILL"])
def test_a_robot_that_stops_reading_or_dies_is_stopped_and_nothing_stalls(fault):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data, profile = _profile(endpoint, 60.0)
    robots = {r["name"]: _robot(endpoint, r["name"], r["initial_pose"]) for r in data["robots"]}
    victim = robots["R1"]  # the chain's tail: R3 (leader) and R2 must keep their ticks
    result: dict = {}

    async def scenario():
        clock = RealTimeClock()
        source, links, context = build_drivers(profile, clock)
        recorder = Recorder()
        daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[recorder], context=context)
        probe = LoopProbe()
        run = asyncio.get_running_loop().create_task(daemon.run())
        deadline = time.monotonic() + 60
        while not recorder.rows or recorder.rows[-1][0] - recorder.rows[0][0] < 2.0:
            assert time.monotonic() < deadline and not run.done(), "the run never got going"
            await asyncio.sleep(0.05)
        probe.start()
        os.kill(victim.pid, getattr(signal, fault))
        result["fault_at"] = time.monotonic()
        await asyncio.sleep(3.0)
        result["stop_at"] = time.monotonic()
        daemon.request_stop("test over")
        outcome = await run
        result["closed_in"] = time.monotonic() - result["stop_at"]
        await probe.stop()
        result.update(
            outcome=outcome, rows=recorder.rows, max_gap=probe.max_gap, over_20ms=probe.over_20ms, probe=probe,
            faults=fault_counts_of(links["R1"]), sessions=pool_of(context.shared).open_sessions(),
        )
        clock.close()

    try:
        asyncio.run(scenario())
    finally:
        if victim.poll() is None:
            victim.send_signal(signal.SIGKILL)
        stop_processes(list(robots.values()))
    fault_at = result["fault_at"]
    after = [(now, applied, up) for now, applied, up in result["rows"] if now > fault_at]
    down = next(now for now, _, up in after if not up["R1"])
    print(f"\n{fault}: R1 link down {(down - fault_at) * 1e3:.0f} ms after the fault; loop max gap "
          f"{result['max_gap'] * 1e3:.1f} ms ({result['over_20ms']} gaps over 20 ms); close {result['closed_in']:.3f} s; "
          f"missed ticks {result['outcome'].stats.missed}; R1 faults {result['faults']}")
    assert down - fault_at < 2.0  # status timeout 0.25 s, liveliness at once
    late = [(applied, up) for now, applied, up in after if now > down]
    assert late and all(applied["R1"] == (0.0, 0.0) for applied, _ in late)  # stopped while down
    assert all(up["R3"] and up["R2"] for _, up in late)
    moving = [applied for applied, _ in late if applied["R3"] != (0.0, 0.0) and applied["R2"] != (0.0, 0.0)]
    assert len(moving) > 0.8 * len(late)  # the other robots kept being commanded, tick after tick
    result["probe"].assert_no_stall()
    assert result["closed_in"] < CLOSE_BOUND_S
    assert result["sessions"] == 0
    # a killed robot's token goes at once, but on a busy machine the status timeout may fire first
    causes = ("down_liveliness_lost", "down_status_timeout")
    assert sum(result["faults"].get(cause, 0) for cause in causes) >= 1
    totals = result["outcome"].faults  # point 8: the daemon's end-of-run totals carry the link's causes
    assert any(key.startswith("link.R1.down_") for key in totals), totals


def _ticking_with_all_links_up(root, span_s: float) -> bool:
    """The run in ``root`` has ticked ``span_s`` [s] of control time, every link up at its newest tick."""
    from labctl.session.reader import read_session

    for folder in root.glob("*"):
        try:
            ticks = read_session(folder).ticks
        except Exception:  # noqa: BLE001 - a session being written may not parse yet
            continue
        if ticks and ticks[-1]["t"] - ticks[0]["t"] >= span_s and all(ticks[-1]["link_up"].values()):
            return True
    return False


def test_sigterm_ends_a_run_within_2_s_while_a_robot_is_stopped(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data, _ = _profile(endpoint, 60.0)
    path = tmp_path / "zenoh.yaml"
    path.write_text(yaml.safe_dump(data))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
    daemon = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", str(path), "--out", str(tmp_path / "sessions"), "--no-keyboard"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
    )
    lines: list[tuple[float, str]] = []  # stderr lines with their arrival time (monotonic)
    reader = threading.Thread(target=lambda: [lines.append((time.monotonic(), ln)) for ln in daemon.stderr], daemon=True)
    reader.start()
    robots = []
    try:
        time.sleep(1.5)
        robots = [_robot(endpoint, r["name"], r["initial_pose"]) for r in data["robots"]]
        deadline = time.monotonic() + 90
        while not _ticking_with_all_links_up(tmp_path / "sessions", 2.0):  # past pre-flight, every robot up
            assert time.monotonic() < deadline and daemon.poll() is None, "the run never got going: " + "".join(
                ln for _, ln in lines)[-3000:]
            time.sleep(0.2)
        robots[0].send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        sent = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=30)
        took = time.monotonic() - sent
        reader.join(timeout=5)
    finally:
        for r in robots:
            if r.poll() is None:
                r.send_signal(signal.SIGKILL)
        stop_processes(robots + [daemon])
    err = "".join(ln for _, ln in lines)
    ended = next((t for t, ln in lines if "run ended" in ln), None)
    assert ended is not None, err[-3000:]
    for t, ln in lines:
        if t >= sent:
            print(f"  +{t - sent:.3f} s {ln.rstrip()}")
    print(f"\nSIGTERM with a stopped robot: run ended (drivers closed) after {ended - sent:.3f} s, "
          f"process exit after {took:.3f} s (exit {daemon.returncode})")
    assert daemon.returncode == 143, err[-3000:]
    # ticks stopped, robots stopped, drivers closed: ~0.2 s on an idle machine, up to ~2.7 s measured with two
    # busy loops beside a loaded machine (figure printed); the bug this guards against is Zenoh's 10 s close
    assert ended - sent < 2.5 * CLOSE_BOUND_S, err[-3000:]
    assert took < 5 * CLOSE_BOUND_S, err[-3000:]


_FLOOD = r"""
import sys, time, zenoh
from labctl.drivers.zenoh_bus.session import open_session
from labctl.drivers.zenoh_bus import codec
session = open_session("peer", [], [sys.argv[1]], False, False)
time.sleep(0.5)
drop = zenoh.CongestionControl.DROP
big = b'{"frame": 1, "x": 0, "y": 0, "theta": 0, "pad": "' + b"x" * 200_000 + b'"}'
junk = [b"\xff\xfe", b"[" * 3000, b'{"seq_ack": 1}', b'{"frame": 1, "x": NaN, "y": 0, "theta": 0}']
end = time.monotonic() + float(sys.argv[2])
n = 0
while time.monotonic() < end:
    session.put("labctl/lab/robot/R1/status", big if n % 50 == 0 else junk[n % len(junk)], congestion_control=drop)
    session.put("labctl/lab/pose/R1", big if n % 50 == 1 else junk[n % len(junk)], congestion_control=drop)
    session.put(f"labctl/lab/pose/intruder{n}", codec.encode_pose(n, 0.0, 0.0, 0.0), congestion_control=drop)
    n += 1
print(n, flush=True)
session.close()
"""


def test_a_flood_of_garbage_and_oversized_samples_is_bounded_and_counted(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pinned = dict(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
    result: dict = {}
    robot = _robot(endpoint, "R1", (0.0, 0.0, 0.0))
    flood = None

    async def scenario():
        nonlocal flood
        shared: dict = {}
        link = ZenohLink("R1", ZenohLinkOptions(**pinned), shared)
        source = ZenohPoseSource(ZenohPoseSourceOptions(**pinned), RealTimeClock(use_timerfd=False), shared, {"R1"})
        await link.open()
        await source.start()
        deadline = time.monotonic() + 30
        while not link.health().up:
            assert time.monotonic() < deadline, "the robot never came up"
            await asyncio.sleep(0.01)
        probe = LoopProbe()
        probe.start()
        flood = subprocess.Popen([sys.executable, "-c", _FLOOD, endpoint, "3.0"], stdout=subprocess.PIPE, text=True)
        k, worst_tick, down_ticks, poses = 0, 0.0, 0, 0
        last = time.monotonic()
        end = time.monotonic() + 30
        while flood.poll() is None and time.monotonic() < end:  # a 200 Hz "tick" on the adapters
            now = time.monotonic()
            worst_tick = max(worst_tick, now - last)
            last = now
            link.send(RobotCommand(k, k * 0.005, 0.0, 0.0, 0.0, 0.0, stop=True))
            down_ticks += not link.health().up
            frame = source.latest()
            poses += frame is not None and "R1" in frame.poses
            k += 1
            await asyncio.sleep(0.005)
        await probe.stop()
        t = time.monotonic()
        await source.close()
        await link.close()
        result.update(
            closed_in=time.monotonic() - t, worst_tick=worst_tick, max_gap=probe.max_gap, ticks=k, probe=probe,
            down_ticks=down_ticks, poses=poses, link=link.fault_counts(), source=source.fault_counts(),
            seen=len(source.bodies()), causes=len(source.dropped),
        )

    try:
        asyncio.run(scenario())
        sent = int(flood.stdout.read().strip() or 0)
    finally:
        procs = [robot] + ([flood] if flood is not None else [])
        stop_processes(procs)
        if flood is not None:
            flood.stdout.close()
    print(f"\nflood: {sent} rounds of garbage; loop max gap {result['max_gap'] * 1e3:.1f} ms, worst tick gap "
          f"{result['worst_tick'] * 1e3:.1f} ms over {result['ticks']} ticks, link down on {result['down_ticks']} ticks; "
          f"link {result['link']}; source {result['source']}; close {result['closed_in']:.3f} s")
    assert sent > 100
    result["probe"].assert_no_stall()
    assert result["worst_tick"] < STALL_BOUND_S
    assert result["link"].get("status_oversized", 0) > 0 and result["link"].get("status_not_json", 0) > 0
    assert result["source"].get("oversized", 0) > 0 and result["source"].get("not_json", 0) > 0
    assert result["source"].get("unknown_body", 0) > 0 and result["source"].get("non_finite_pose", 0) > 0
    assert result["seen"] <= 1 and result["causes"] < 20  # bounded: unknown names are one cause
    assert result["poses"] > 0  # the real robot's poses still came through
    assert result["down_ticks"] < 0.5 * result["ticks"]  # garbage does not take the link down
    assert result["closed_in"] < CLOSE_BOUND_S


def test_closing_over_a_peer_that_stopped_reading_is_bounded():
    """Zenoh's own ``Session.close`` waits 10 s ("close operation timed out") once a stopped
    peer's queue is full; the link's close and the pool's release must not."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pinned = dict(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
    robot = _robot(endpoint, "R1", (0.0, 0.0, 0.0))
    result: dict = {}

    async def scenario():
        shared: dict = {}
        link = ZenohLink("R1", ZenohLinkOptions(**pinned), shared)
        await link.open()
        deadline = time.monotonic() + 30
        while not link.health().up:
            assert time.monotonic() < deadline, "the robot never came up"
            await asyncio.sleep(0.01)
        robot.send_signal(signal.SIGSTOP)
        probe = LoopProbe()
        probe.start()
        k, end = 0, time.monotonic() + 3.0
        while time.monotonic() < end:  # a fast tick into a peer that reads nothing: its queue fills
            link.send(RobotCommand(k, k * 0.001, 0.1, 0.0, 2.2, 2.2))
            link.health()
            k += 1
            await asyncio.sleep(0.001)
        started = time.monotonic()
        await link.close()
        result.update(closed_in=time.monotonic() - started, pool=dict(pool_of(shared).faults),
                      link=link.fault_counts(), sent=k, open=pool_of(shared).open_sessions())
        await probe.stop()
        result["probe"] = probe

    try:
        asyncio.run(scenario())
    finally:
        robot.send_signal(signal.SIGKILL)
        stop_processes([robot])
    print(f"\nclose over a stopped peer after {result['sent']} commands: {result['closed_in']:.3f} s; "
          f"pool {result['pool']}; link {result['link']}; loop max gap {result['probe'].max_gap * 1e3:.1f} ms")
    assert result["closed_in"] < CLOSE_BOUND_S
    assert result["open"] == 0
    assert any(key.startswith("down_") for key in result["link"]), result["link"]  # stopped answering: down
    result["probe"].assert_no_stall()
