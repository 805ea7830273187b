"""The robot emulator's lighter bus traffic for many robots on one host: one pose batch per step
for all its robots, and acknowledgements of every Nth command (``--ack-every``), against a real
emulator process on loopback."""

from __future__ import annotations

import asyncio

from labctl.drivers.zenoh_bus.session import pool_of

from tests.test_zenoh_bus import (  # noqa: F401 - fixtures
    ROBOT_START_S,
    PoseTracker,
    endpoint,
    forward,
    make_link,
    make_source,
    spawn_robot,
    wait_for,
)

COMMANDS = 200
LOST_MAX = COMMANDS // 20
"""Commands a loaded machine may drop (DROP congestion control; 1 of 200 seen with every command acked)."""


def test_one_emulator_of_three_robots_batches_its_poses_and_acks_every_fourth_command(endpoint, spawn_robot):  # noqa: F811
    async def scenario():
        shared: dict = {}
        links = [make_link(endpoint, shared, robot) for robot in ("R1", "R2", "R3")]
        source = make_source(endpoint, shared, bodies={"R1", "R2", "R3"})
        for link in links:
            await link.open()
        await source.start()
        tracker = PoseTracker(source)
        decoded = {"single": 0, "batch": 0}

        def counting(kind, decode):
            def wrapped(*args):
                decoded[kind] += 1
                return decode(*args)
            return wrapped

        source._accept = counting("single", source._accept)
        source._accept_batch = counting("batch", source._accept_batch)
        try:
            proc = spawn_robot("R1", "0,0,0", "--robot", "R2", "--pose", "1,0,0", "--robot", "R3", "--pose", "2,0,0",
                               "--ack-every", "4")
            await wait_for(lambda: all(link.health().up for link in links), ROBOT_START_S, "the robots' tokens and statuses")
            await wait_for(lambda: (tracker.drain(), len(tracker.poses) == 3)[1], 5.0, "a pose of every robot")
            frames_before = source.frames
            for k in range(COMMANDS):
                for link in links:
                    link.send(forward(k))
                    assert link.health().up, link.health()
                tracker.drain()
                await asyncio.sleep(0.005)
            await asyncio.sleep(0.2)  # the last statuses, the heartbeat among them
            for link in links:
                health = link.health()
                assert health.up and health.sent == COMMANDS and link.lost <= LOST_MAX, (health, link.lost)
                assert COMMANDS // 4 <= link.acked <= COMMANDS // 2, link.acked  # every 4th at once, heartbeats between
            assert source.frames > frames_before and source.dropped == {}
            assert all(tracker.poses[r].x > x0 for r, x0 in (("R1", 0.0), ("R2", 1.0), ("R3", 2.0)))
            assert proc.poll() is None
            assert decoded["single"] == 0 and decoded["batch"] > 0, decoded
        finally:
            await source.close()
            for link in links:
                await link.close()
        assert pool_of(shared).open_sessions() == 0

    asyncio.run(scenario())
