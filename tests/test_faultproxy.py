"""The fault-injecting TCP proxy (labctl.tools.faultproxy) on loopback, and the robot process's
stale-command rule (StaleCommands): the building blocks of the namespace fault tests."""

from __future__ import annotations

import asyncio
import time

from labctl.drivers.zenoh_bus.robot import StaleCommands

from labctl.tools.faultproxy import CHUNK_BYTES, FaultProxy, Faults, apply_command


async def _echo_server():
    async def echo(reader, writer):
        while data := await reader.read(4096):
            writer.write(data)
            await writer.drain()
        writer.close()

    return await asyncio.start_server(echo, "127.0.0.1", 0)


async def _round_trip(reader, writer, payload: bytes, timeout_s: float = 5.0) -> float:
    t0 = time.monotonic()
    writer.write(payload)
    await writer.drain()
    got = await asyncio.wait_for(reader.readexactly(len(payload)), timeout_s)
    assert got == payload
    return time.monotonic() - t0


def test_the_proxy_forwards_delays_stalls_cuts_heals_and_resets():
    async def scenario():
        server = await _echo_server()
        proxy = FaultProxy(("127.0.0.1", 0), server.sockets[0].getsockname()[:2], Faults(), buffer_bytes=64 * 1024)
        await proxy.start()
        try:
            reader, writer = await asyncio.open_connection(*proxy.listen)
            assert await _round_trip(reader, writer, b"x" * 100) < 1.0
            apply_command(proxy, "delay 0.05")  # both directions: a round trip takes two delays
            assert await _round_trip(reader, writer, b"y") >= 0.1
            apply_command(proxy, "delay 0")
            apply_command(proxy, "loss 1.0 0.1")  # every chunk stalls 0.1 s: a lost TCP segment
            assert await _round_trip(reader, writer, b"z") >= 0.2
            assert proxy.counters.stalls >= 2
            apply_command(proxy, "loss 0")
            stats = apply_command(proxy, "cut")
            assert stats["cut"] is True
            writer.write(b"held")
            await writer.drain()
            await asyncio.sleep(0.2)
            assert proxy.counters.held_bytes == 4  # nothing forwarded while cut, the socket stays open
            apply_command(proxy, "heal")
            assert await asyncio.wait_for(reader.readexactly(4), 5.0) == b"held"
            # a cut bounded in memory: the proxy stops reading once its buffer is full
            apply_command(proxy, "cut")
            writer.write(b"b" * (1024 * 1024))
            await asyncio.sleep(0.3)
            assert proxy.counters.held_bytes <= 64 * 1024 + 2 * CHUNK_BYTES  # the queue, one being queued, one being sent
            apply_command(proxy, "heal")
            await asyncio.wait_for(writer.drain(), 10.0)
            await asyncio.wait_for(reader.readexactly(1024 * 1024), 10.0)
            apply_command(proxy, "reset")
            assert await asyncio.wait_for(reader.read(1), 5.0) == b""  # the peer sees the connection end
            assert apply_command(proxy, "bogus")["error"]
            writer.close()
        finally:
            await proxy.close()
            server.close()
            await server.wait_closed()

    asyncio.run(scenario())


def test_a_command_that_arrives_later_than_the_watchdog_beyond_the_quickest_is_stale():
    stale = StaleCommands(max_age_s=0.25)
    offset = 1000.0  # the sender's clock is 1000 s behind: only differences count
    t = 0.0
    for seq in range(1, 100):
        t += 0.005
        assert not stale.stale(t + 0.001, t - offset, seq)  # one-way delay 1 ms
    # a partition: commands built in the next 2 s arrive together when it heals
    arrival = t + 2.0
    held = [t + 0.005 * i for i in range(1, 400)]
    verdicts = [stale.stale(arrival, sent - offset, 100 + i) for i, sent in enumerate(held)]
    assert verdicts[0] and not verdicts[-1]  # the old ones are stale, the last few fresh
    assert sum(verdicts) == sum(1 for sent in held if arrival - sent > 0.25 + 0.001)
    # a new sender (seq restarts, another clock) is not judged against the old one's clock
    assert not stale.stale(arrival + 0.01, arrival - 5000.0, 1)
