"""Faults on the ROS 2 (rmw_zenoh) path: a ROS 2 robot process killed (SIGKILL) and restarted
while labctl commands it, and a flood of garbage on a robot's odometry key.

Real Zenoh sessions on 127.0.0.1 with scouting off; the robot is a real child process that
does what an rmw_zenoh node with a ``cmd_vel`` subscription does on the wire (a subscriber on
the data key, an ``MS`` liveliness token). Asserted: the link goes down when the process dies
and up when a new one subscribes, sending never blocks meanwhile (puts counted, the slowest
printed and bounded loosely), commands reach the new process with a fresh attachment; a flood
costs bounded work per drain, is counted, and the valid pose still gets through.
"""

from __future__ import annotations

import asyncio
import itertools
import signal
import subprocess
import sys
import time

from labctl.drivers.zenoh_bus import ros2
from labctl.drivers.zenoh_bus.link import ZenohLink
from labctl.drivers.zenoh_bus.options import ZenohLinkOptions, ZenohPoseSourceOptions
from labctl.drivers.zenoh_bus.pose_source import DECODE_MAX, RING_CAPACITY, ZenohPoseSource
from labctl.drivers.zenoh_bus.session import open_session

from labctl.runtime.ports import RobotCommand
from tests.conftest import free_port, stop_processes

KEY = ros2.topic_key(0, "/R1/cmd_vel", ros2.TWIST_STAMPED, "jazzy")
TOKEN = (
    "@ros2_lv/0/{zid}/0/10/MS/%/%R1/diff_drive/%R1%cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
    + ros2.type_hash(ros2.TWIST_STAMPED)
    + "/::,10:,:,:,,"
)
ROBOT = """
import sys, time, zenoh
from labctl.drivers.zenoh_bus import ros2
c = zenoh.Config()
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", '["{endpoint}"]')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
s = zenoh.open(c)
def got(sample):
    a = ros2.decode_attachment(sample.attachment.to_bytes()) if sample.attachment is not None else None
    print("cmd", a.sequence_number if a else -1, flush=True)
sub = s.declare_subscriber("{key}", got)
tok = s.liveliness().declare_token("{token}".replace("{{zid}}", str(s.info.zid())))
print("ready", flush=True)
deadline = time.monotonic() + 60
while time.monotonic() < deadline:
    time.sleep(0.05)
"""


def spawn_robot(endpoint: str) -> subprocess.Popen:
    code = ROBOT.format(endpoint=endpoint, key=KEY, token=TOKEN)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.strip() == "ready", proc.stderr.read() if proc.poll() is not None else line
    return proc


async def run_until(link: ZenohLink, condition, timeout: float, what: str, puts: list[float], tick: list[int]) -> float:
    """Send a command every 5 ms until ``condition(health)``; returns the time it took [s]."""
    started = time.monotonic()
    while True:
        t = time.monotonic()
        link.send(RobotCommand(tick[0], tick[0] * 0.005, 0.2, 0.1, 0.0, 0.0))
        puts.append(time.monotonic() - t)
        tick[0] += 1
        if condition(link.health()):
            return time.monotonic() - started
        if time.monotonic() - started > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


def test_killed_ros2_robot_takes_the_link_down_and_a_new_one_brings_it_up():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohLinkOptions(
        listen=[endpoint], multicast_scouting=False, gossip_scouting=False, ros2={"namespace": "/R1"}
    )
    procs: list[subprocess.Popen] = []

    async def scenario():
        link = ZenohLink("R1", options, {})
        await link.open()
        puts: list[float] = []
        tick = [0]
        try:
            procs.append(spawn_robot(endpoint))
            await run_until(link, lambda h: h.up, 10.0, "the link up", puts, tick)
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(timeout=10)
            down_s = await run_until(link, lambda h: not h.up, 10.0, "the link down", puts, tick)
            assert link.fault_counts().get("down_liveliness_lost") == 1
            for _ in range(100):  # 0.5 s of ticks with nobody subscribed: puts go nowhere, never wait
                await run_until(link, lambda h: not h.up, 1.0, "the link still down", puts, tick)
                await asyncio.sleep(0.005)
            procs.append(spawn_robot(endpoint))
            await run_until(link, lambda h: h.up, 10.0, "the link up again", puts, tick)
            await asyncio.sleep(0.3)  # the new subscriber's declaration reaches the link
            await run_until(link, lambda h: True, 1.0, "", puts, tick)
            await link.close()
            stop_processes(procs[1:])
            lines = procs[1].stdout.read().split()
            seqs = [int(x) for x in lines[1::2]]
            assert seqs and all(b > a for a, b in itertools.pairwise(seqs))  # the attachment's sequence number grows
            assert min(seqs) > 1  # the new robot joined mid-stream: no restart of the publisher's count
            print(f"down after SIGKILL in {down_s * 1000:.0f} ms; {len(puts)} puts, slowest {max(puts) * 1000:.2f} ms")
            assert down_s < 5.0
            assert max(puts) < 0.5  # a put never waits on the dead peer (typically well under 1 ms)
        finally:
            await link.close()
            stop_processes(procs)
            for proc in procs:
                for stream in (proc.stdout, proc.stderr):
                    stream.close()

    asyncio.run(scenario())


class _Clock:
    def now(self) -> float:
        return time.monotonic()


def test_garbage_flood_on_an_odometry_key_is_counted_and_the_valid_pose_gets_through():
    from rosbags.typesys import Stores, get_typestore

    from tests.test_ros2 import odometry

    store = get_typestore(Stores.ROS2_JAZZY)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohPoseSourceOptions(
        listen=[endpoint], multicast_scouting=False, gossip_scouting=False, ros2={"topics": {"R1": "/R1/odom"}}
    )
    key = ros2.topic_key(0, "/R1/odom", ros2.ODOMETRY, "jazzy")
    valid = bytes(store.serialize_cdr(odometry(0.5, -0.5, 1.0), ros2.ODOMETRY))

    async def scenario():
        source = ZenohPoseSource(options, _Clock(), {}, {"R1"})
        await source.start()
        peer = open_session("peer", [], [endpoint], False, False)
        try:
            await asyncio.sleep(0.3)
            peer.put(key, valid)
            for i in range(5 * RING_CAPACITY):
                peer.put(key, b"\x00\x01\x00\x00" + bytes([i % 256]) * (i % 50))
            peer.put(key, valid)
            for i in range(DECODE_MAX // 2):  # fewer than a drain decodes: the valid one is reached
                peer.put(key, b"\x00\x01\x00\x00" + bytes(i))
            deadline = time.monotonic() + 10
            frames, slowest = [], 0.0
            while time.monotonic() < deadline:  # until the last valid pose is in and the flood counted
                t = time.monotonic()
                frame = source.latest()
                slowest = max(slowest, time.monotonic() - t)
                if frame is not None:
                    frames.append(frame)
                if frames and sum(source.fault_counts().values()) >= DECODE_MAX // 2:
                    break
                await asyncio.sleep(0.01)
            assert frames and all(f.poses["R1"].x == 0.5 for f in frames)
            faults = source.fault_counts()
            assert sum(faults.values()) >= DECODE_MAX // 2, faults
            assert set(faults) <= {"truncated_odometry", "bad_string_in_odometry", "bad_stamp_in_odometry", "backlog"}
            print(f"flood: slowest drain {slowest * 1000:.2f} ms, faults {faults}")
            assert slowest < 0.5  # bounded work per drain (a ring of 256, 64 decodes)
        finally:
            peer.close()
            await source.close()

    asyncio.run(scenario())
