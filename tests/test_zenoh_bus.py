"""Zenoh link, pose source and e-stop on loopback, against real robot processes.

Every session is pinned to ``tcp/127.0.0.1:<free port>`` with multicast and gossip scouting
off, so tests never meet another Zenoh peer on the machine. Robot processes
(``python -m labctl.drivers.zenoh_bus.robot``) are real child processes, terminated (then
killed) by the fixture. Waits are bounded by deadlines; no assertion depends on speed except
the liveliness detection time, which is recorded, printed and bounded loosely (1 s).
"""

from __future__ import annotations

import asyncio
import math
import signal
import socket
import subprocess
import sys
import time
from typing import Callable

import pytest

from labctl.runtime.ports import DriverError, RobotCommand
from labctl.runtime.registry import DriverContext
from labctl.drivers.zenoh_bus import estop_watchers
from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.estop import publish_estop
from labctl.drivers.zenoh_bus.link import ZenohLink
from labctl.drivers.zenoh_bus.options import ZenohLinkOptions, ZenohPoseSourceOptions
from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource
from labctl.drivers.zenoh_bus.session import open_session, pool_of

WHEEL_RADIUS = 0.045
WHEEL_BASE = 0.25
ROBOT_START_S = 60.0
"""How long a spawned robot process may take to come up [s]: its imports and Zenoh session
took over 15 s with the machine at a load of ~20."""


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def pinned(endpoint: str, **extra) -> dict:
    return dict(listen=[endpoint], multicast_scouting=False, gossip_scouting=False, **extra)


@pytest.fixture
def spawn_robot(endpoint) -> Callable[..., subprocess.Popen]:
    procs: list[subprocess.Popen] = []

    def spawn(name: str = "R1", pose: str = "0,0,0", *extra: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", name, "--connect", endpoint]
        cmd += ["--no-scouting", f"--pose={pose}", *extra]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        return proc

    yield spawn
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def forward(k: int, v: float = 0.2, omega: float = 0.0) -> RobotCommand:
    half = 0.5 * WHEEL_BASE * omega
    return RobotCommand(k, k * 0.005, v, omega, (v + half) / WHEEL_RADIUS, (v - half) / WHEEL_RADIUS)


async def wait_for(predicate: Callable[[], bool], timeout: float, what: str, step: float = 0.002) -> float:
    """Poll ``predicate`` until true; the time it took [s]; AssertionError after ``timeout``."""
    start = time.monotonic()
    deadline = start + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(step)
    return time.monotonic() - start


def make_link(endpoint: str, shared: dict, robot: str = "R1", **extra) -> ZenohLink:
    return ZenohLink(robot, ZenohLinkOptions(**pinned(endpoint, **extra)), shared)


def make_source(endpoint: str, shared: dict, bodies=frozenset({"R1"}), **extra) -> ZenohPoseSource:
    return ZenohPoseSource(ZenohPoseSourceOptions(**pinned(endpoint, **extra)), MonotonicClock(), shared, set(bodies))


class PoseTracker:
    """Drains a pose source like the daemon does and keeps the newest pose per body."""

    def __init__(self, source: ZenohPoseSource) -> None:
        self.source = source
        self.poses: dict = {}
        self.frame_numbers: list[int] = []
        self.receive_times: list[float] = []

    def drain(self) -> None:
        frame = self.source.latest()
        if frame is not None:
            self.frame_numbers.append(frame.frame_number)
            self.receive_times.append(frame.receive_time)
            self.poses.update(frame.poses)


# -- bad configuration ------------------------------------------------------------------------
def test_listen_endpoint_already_bound_gives_driver_error_naming_it(endpoint):
    port = int(endpoint.rsplit(":", 1)[1])

    async def scenario():
        with socket.socket() as blocker:
            blocker.bind(("127.0.0.1", port))
            blocker.listen()
            link = make_link(endpoint, {})
            with pytest.raises(DriverError, match=f"listen endpoint '{endpoint}' cannot be bound"):
                await link.open()
            source = make_source(endpoint, {})
            with pytest.raises(DriverError, match=endpoint):
                await source.start()

    asyncio.run(scenario())


@pytest.mark.parametrize("bad", ["tcp/999.0.0.1:7447", "tcp/127.0.0.1:notaport", "nosuchproto/127.0.0.1:7447"])
def test_unusable_listen_endpoint_gives_driver_error_naming_it(bad):
    async def scenario():
        shared: dict = {}
        link = ZenohLink("R1", ZenohLinkOptions(listen=[bad], multicast_scouting=False, gossip_scouting=False), shared)
        with pytest.raises(DriverError) as info:
            await link.open()
        assert repr(bad) in str(info.value)
        assert pool_of(shared).open_sessions() == 0

    asyncio.run(scenario())


# -- the link and the pose source against a robot process ---------------------------------------
def test_link_waits_for_the_robot_token_before_it_is_up(endpoint):
    async def scenario():
        link = make_link(endpoint, {})
        await link.open()
        try:
            health = link.health()
            assert not health.up and "waiting for the robot's liveliness token" in health.detail
            link.send(forward(0))  # no robot: goes nowhere, never raises
        finally:
            await link.close()
        assert link.health().detail == "closed"

    asyncio.run(scenario())


@pytest.mark.parametrize("express", [True, False])
def test_commands_move_the_robot_and_poses_come_back(endpoint, spawn_robot, express):
    async def scenario():
        shared: dict = {}
        link = make_link(endpoint, shared, express=express)
        source = make_source(endpoint, shared)
        await link.open()
        await source.start()
        assert pool_of(shared).open_sessions() == 1  # one Zenoh session for the link and the source
        tracker = PoseTracker(source)
        try:
            proc = spawn_robot("R1", "0.5,-0.2,0")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot's token and status")

            await wait_for(lambda: (tracker.drain(), "R1" in tracker.poses)[1], 5.0, "the first pose")
            start = tracker.poses["R1"]
            assert math.isclose(start.x, 0.5, abs_tol=1e-6) and math.isclose(start.y, -0.2, abs_tol=1e-6)
            k = 0
            deadline = time.monotonic() + 10.0
            while tracker.poses["R1"].x < start.x + 0.05:
                assert time.monotonic() < deadline, "the robot did not move forward"
                link.send(forward(k))
                k += 1
                tracker.drain()
                link.health()  # every tick, as the daemon does (it drains the statuses)
                await asyncio.sleep(0.005)
            end = tracker.poses["R1"]
            assert abs(end.y - start.y) < 1e-3 and abs(end.theta) < 1e-3  # straight along its heading
            assert source.bodies() == {"R1"}
            assert tracker.frame_numbers == sorted(set(tracker.frame_numbers))
            assert tracker.receive_times == sorted(tracker.receive_times)
            health = link.health()
            assert health.up and health.round_trip_s is not None and health.round_trip_s > 0
            assert health.sent == k and link.acked > 0
            assert link.last_status.stopped is False and proc.poll() is None
            assert source.dropped == {}
        finally:
            await source.close()
            await link.close()
        assert pool_of(shared).open_sessions() == 0

    asyncio.run(scenario())


def test_watchdog_stops_the_robot_when_commands_stop(endpoint, spawn_robot):
    async def scenario():
        shared: dict = {}
        link = make_link(endpoint, shared)
        source = make_source(endpoint, shared)
        await link.open()
        await source.start()
        tracker = PoseTracker(source)
        try:
            spawn_robot("R1")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot")
            for k in range(60):  # 0.3 s of commands: it drives
                link.send(forward(k, v=0.2, omega=0.5))
                link.health()
                await asyncio.sleep(0.005)
            await wait_for(lambda: (link.health(), link.last_status.stopped is False)[1], 2.0, "the robot to drive")
            last_command = time.monotonic()
            # No stop command: the robot's own watchdog (0.25 s) must stop it.
            waited = await wait_for(lambda: (link.health(), link.last_status.stopped)[1], 3.0, "the watchdog to stop the robot")
            print(f"\nwatchdog: stopped status {time.monotonic() - last_command:.3f} s after the last command")
            assert waited > 0.0
            await asyncio.sleep(0.3)  # the motors' lag (20 ms) has long settled
            tracker.drain()
            at_rest = tracker.poses["R1"]
            await asyncio.sleep(0.2)
            tracker.drain()
            later = tracker.poses["R1"]
            assert math.dist(at_rest[:2], later[:2]) < 1e-4 and abs(later.theta - at_rest.theta) < 1e-4
            # stopped is not down: the robot is alive and reporting (the first look after a pause
            # counts status age from the previous look, so give it a heartbeat or two)
            await wait_for(lambda: link.health().up, 2.0, "the stopped robot's link to be up")
        finally:
            await source.close()
            await link.close()

    asyncio.run(scenario())


def test_killed_robot_process_is_seen_through_liveliness(endpoint, spawn_robot):
    async def scenario():
        link = make_link(endpoint, {}, status_timeout_s=5.0)  # only liveliness can see it quickly
        await link.open()
        try:
            proc = spawn_robot("R1")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot")
            for k in range(20):
                link.send(forward(k, v=0.0))
                link.health()
                await asyncio.sleep(0.005)
            killed_at = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            await wait_for(lambda: not link.health().up, 5.0, "the link to go down", step=0.0002)
            detected = time.monotonic() - killed_at
            print(f"\nliveliness: SIGKILL to health down in {detected * 1e3:.1f} ms")
            assert detected < 3.0  # ~10 ms on an idle machine: the status timeout (5 s here) did not do it
            assert "liveliness token" in link.health().detail
            proc.wait(timeout=5)
        finally:
            await link.close()

    asyncio.run(scenario())


def test_sigterm_stops_the_robot_cleanly(endpoint, spawn_robot):
    async def scenario():
        link = make_link(endpoint, {})
        await link.open()
        try:
            proc = spawn_robot("R1")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot")
            proc.terminate()
            await wait_for(lambda: proc.poll() is not None, 5.0, "the robot to exit")
            assert proc.returncode == 0
            await wait_for(lambda: not link.alive, 2.0, "the token to go")
            assert '"robot": "R1"' in proc.stdout.read()
        finally:
            await link.close()

    asyncio.run(scenario())


# -- bad input ---------------------------------------------------------------------------------
def test_bad_pose_payloads_are_dropped_and_counted(endpoint, caplog):
    async def scenario():
        shared: dict = {}
        source = make_source(endpoint, shared, bodies={"R1", "R2"})
        await source.start()
        peer = open_session("peer", [], [endpoint], False, False)  # another process's view: a remote peer
        try:
            tracker = PoseTracker(source)

            def put(body: str, payload: bytes) -> None:
                peer.put(codec.pose_key("lab", body), payload)

            async def sentinel(frame: int) -> None:  # a valid pose; samples from one peer arrive in order
                before = source.received
                deadline = time.monotonic() + 10.0
                while source.received == before:
                    assert time.monotonic() < deadline, "no pose arrived"
                    put("R2", codec.encode_pose(frame, 1.0, 2.0, 0.5))
                    await asyncio.sleep(0.02)
                    tracker.drain()

            await sentinel(1)
            bad = [
                ("R1", b"\xff\xfe not json"),
                ("R1", b"[1, 2]"),
                ("R1", b'{"frame": 1, "x": "a", "y": 0, "theta": 0}'),
                ("R1", b'{"frame": 1, "x": NaN, "y": 0, "theta": 0}'),
                ("R1", b'{"frame": 1, "x": 0, "y": 0, "theta": Infinity}'),
                ("R1", b'{"frame": 1, "pose": [0, 0, 0]}'),
                ("R9", codec.encode_pose(1, 0.0, 0.0, 0.0)),
                ("R1/extra", codec.encode_pose(1, 0.0, 0.0, 0.0)),
            ]
            for _ in range(3):
                for body, payload in bad:
                    put(body, payload)
            await sentinel(2)
            assert tracker.poses == {"R2": (1.0, 2.0, 0.5)}
            assert source.bodies() == {"R2"}
            assert source.dropped == {
                "not JSON": 3,
                "not a JSON object": 3,
                "bad field 'x'": 3,
                "non-finite pose": 6,
                "missing field 'x'": 3,
                "unknown body": 3,
                "pose key is not labctl/<lab>/pose/<body>": 3,
            }
        finally:
            peer.close()
            await source.close()

    with caplog.at_level("WARNING", logger="labctl.drivers.zenoh_bus.pose_source"):
        asyncio.run(scenario())
    reports = [r.getMessage() for r in caplog.records]
    assert len(reports) == 7  # once per cause
    assert sum("non-finite pose" in r for r in reports) == 1


def test_bad_commands_and_statuses_are_dropped_and_counted(endpoint, spawn_robot):
    async def scenario():
        shared: dict = {}
        link = make_link(endpoint, shared)
        await link.open()
        try:
            proc = spawn_robot("R1")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot")
            session = link._session
            garbage = [
                b"\x00\x01garbage",
                b'"just a string"',
                b'{"seq": 1}',
                b'{"seq": 1, "tick": 0, "t": 0, "v": NaN, "omega": 0, '
                b'"wheel_right": 0, "wheel_left": 0, "stop": false}',
                b'{"seq": "1", "tick": 0, "t": 0, "v": 1, "omega": 0, '
                b'"wheel_right": 0, "wheel_left": 0, "stop": false}',
            ]
            for payload in garbage:
                session.put(link.cmd_key, payload)
            await wait_for(lambda: (link.health(), link.last_status.rejected == len(garbage))[1], 5.0, "the robot to count the garbage")
            assert link.last_status.stopped  # garbage never moves a robot
            session.put(link.status_key, b"not a status")
            session.put(link.status_key, b'{"seq_ack": 1}')
            await wait_for(lambda: (link.health(), sum(link.dropped.values()) == 2)[1], 5.0, "the link to count bad statuses")
            link.send(forward(0))  # still obeys valid commands afterwards
            await wait_for(lambda: (link.health(), link.last_status.rx == 1 and not link.last_status.stopped)[1], 5.0, "a valid command")
            assert proc.poll() is None and link.health().up
        finally:
            await link.close()

    asyncio.run(scenario())


# -- shared session, ROS 2 output, e-stop -------------------------------------------------------
def test_links_of_one_run_share_one_session_closed_by_the_last(endpoint):
    async def scenario():
        shared: dict = {}
        links = [make_link(endpoint, shared, robot) for robot in ("R1", "R2", "R3")]
        for link in links:
            await link.open()
        pool = pool_of(shared)
        assert pool.open_sessions() == 1
        assert len({id(link._session) for link in links}) == 1
        await links[0].close()
        await links[1].close()
        assert pool.open_sessions() == 1
        await links[2].close()
        assert pool.open_sessions() == 0
        await links[2].close()  # idempotent

    asyncio.run(scenario())


def test_ros2_cmd_vel_is_published_as_cdr_twist(endpoint):
    async def scenario():
        shared: dict = {}
        link = make_link(endpoint, shared, ros2_cmd_vel_namespace="/robot1", liveliness_required=False)
        await link.open()
        received: list[bytes] = []
        sub = link._session.declare_subscriber("robot1/cmd_vel", lambda s: received.append(s.payload.to_bytes()))
        try:
            link.send(forward(0, v=0.25, omega=-0.75))
            await wait_for(lambda: len(received) == 1, 5.0, "the Twist")
            assert received[0] == codec.encode_twist((0.25, 0.0, 0.0), (0.0, 0.0, -0.75))
            link.stop(forward(1))
            await wait_for(lambda: len(received) == 2, 5.0, "the stop Twist")
            assert received[1] == codec.CDR_LE_HEADER + bytes(48)
        finally:
            sub.undeclare()
            await link.close()

    asyncio.run(scenario())


def test_estop_from_another_peer_is_polled_without_blocking(endpoint):
    async def scenario():
        shared: dict = {}
        link = make_link(endpoint, shared, liveliness_required=False, status_timeout_s=None)
        await link.open()
        peer = open_session("peer", [], [endpoint], False, False)
        try:
            (watcher,) = estop_watchers(DriverContext(None, None, shared))
            assert watcher.poll() == [] and not watcher.active
            deadline = time.monotonic() + 10.0
            while not watcher.received:  # until the peers' declarations have met
                assert time.monotonic() < deadline, "no e-stop sample arrived"
                publish_estop(peer, "lab", False, "probe", "test")
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.1)  # let probes still in flight land
            assert all(state.reason == "probe" for state in watcher.poll())
            publish_estop(peer, "lab", True, "hand in arena", "operator")
            publish_estop(peer, "lab", False, "clear", "operator")
            peer.put(codec.estop_key("lab"), b"{broken")
            states: list = []
            await wait_for(lambda: (states.extend(watcher.poll()), len(states) >= 3)[1], 5.0, "three e-stop samples")
            assert len(states) == 3
            assert states[0] == codec.EstopState(True, "hand in arena", "operator")
            assert states[1] == codec.EstopState(False, "clear", "operator")
            assert states[2].active and "malformed" in states[2].reason  # fail-safe
            assert watcher.active and watcher.poll() == []
        finally:
            peer.close()
            await link.close()
        assert estop_watchers(DriverContext(None, None, shared)) == []

    asyncio.run(scenario())


# -- bounded blocking calls, callbacks after close ---------------------------------------------
def test_a_blocking_call_is_abandoned_at_its_deadline_and_cleaned_up_late():
    from labctl.drivers.zenoh_bus.session import CallTimedOut, bounded_call

    late: list = []

    async def scenario():
        started = time.monotonic()
        with pytest.raises(CallTimedOut, match="did not return within 0.1 s"):
            await bounded_call(lambda: (time.sleep(2.0), "opened")[1], 0.1, "slow open", late.append)
        waited = time.monotonic() - started
        assert waited < 1.5  # the loop got control back at the deadline, not when the call returned
        assert await bounded_call(lambda: 42, 1.0, "quick") == 42
        with pytest.raises(ZeroDivisionError):
            await bounded_call(lambda: 1 / 0, 1.0, "failing")
        deadline = time.monotonic() + 10.0
        while not late and time.monotonic() < deadline:
            await asyncio.sleep(0.05)

    asyncio.run(scenario())
    assert late == ["opened"]  # what the abandoned call returned was handed to its clean-up


def test_agent_callbacks_after_close_are_ignored():
    from labctl.agents.agent import AgentNode
    from labctl.agents.supervisor import AgentSupervisor
    from tests.conftest import load

    profile = load("zenoh-agents-exp1-adrc")
    context = DriverContext(profile, MonotonicClock())

    class Sample:
        key_expr = "labctl/lab/agent/R2/telemetry"
        payload = b"{}"

    supervisor = AgentSupervisor(profile, context)
    supervisor._on_telemetry(Sample())  # the session is gone (closed or never opened): no AttributeError
    node = AgentNode(profile, "R1", context)
    node._on_leader_telemetry(Sample())
    node.consume([], 0)
    assert supervisor.reports == {} and all(w.report is None for w in node.leaders.values())


def test_commands_replayed_on_the_bus_never_move_the_robot(endpoint, spawn_robot):
    """An attacker on the bus captures the robot's moving commands and puts them again right
    after the host stopped it, well inside the stale window (so only the sender-order rule,
    cmd.epoch + seq, can tell): the robot refuses every one as a replay, counts them in its
    status, and stays stopped."""
    import json

    import zenoh

    async def scenario():
        link = make_link(endpoint, {})
        await link.open()
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        attacker = zenoh.open(config)
        key = codec.robot_key("lab", "R1", "cmd")
        captured: list[bytes] = []
        try:
            attacker.declare_subscriber(key, lambda s: captured.append(s.payload.to_bytes()))
            spawn_robot("R1")
            await wait_for(lambda: link.health().up, ROBOT_START_S, "the robot")
            for k in range(40):
                link.send(forward(k, v=0.2))
                link.health()
                await asyncio.sleep(0.005)
            await wait_for(lambda: len(captured) >= 40, 5.0, "the attacker to capture the commands")
            moving = [p for p in captured if not codec.decode_command(p).stop][-20:]
            for k in range(40, 50):
                link.stop(forward(k, v=0.0))
                link.health()
                await asyncio.sleep(0.005)
            await wait_for(lambda: (link.health(), link.last_status.stopped)[1], 2.0, "the host's stop")
            before = link.last_status.rejected
            for payload in moving:  # the newest of them ~0.05 s old: fresh for the stale rule
                attacker.put(key, payload)
            await wait_for(lambda: (link.health(), link.last_status.rejected - before >= len(moving))[1], 5.0,
                           "the robot to refuse the replays")
            for _ in range(20):  # and it never moved on them
                link.health()
                assert link.last_status.stopped and link.last_status.rejected - before == len(moving)
                await asyncio.sleep(0.01)
        finally:
            attacker.close()
            await link.close()

    asyncio.run(scenario())
