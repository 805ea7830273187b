"""The fault-injecting TCP proxy (labctl.tools.faultproxy) on loopback, and the robot process's
stale-command and sender-order rules (StaleCommands, SenderOrder): the building blocks of the
namespace fault tests."""

from __future__ import annotations

import asyncio
import time

import pytest

from labctl.drivers.zenoh_bus.robot import FORM_S, UNCONFIRMED, StaleCommands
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
    verdicts = []
    for seq in range(1, 100):
        t += 0.005
        verdicts.append(stale.stale(t + 0.001, t - offset, seq))  # one-way delay 1 ms
    n_held = verdicts.index(None)  # held until the baseline has formed (FORM_S of commands), then applied
    assert set(verdicts[:n_held]) == {UNCONFIRMED} and set(verdicts[n_held:]) == {None} and n_held <= FORM_S / 0.005 + 1
    # a partition: commands built in the next 2 s arrive together when it heals
    arrival = t + 2.0
    held = [t + 0.005 * i for i in range(1, 400)]
    verdicts = [stale.stale(arrival, sent - offset, 100 + i) for i, sent in enumerate(held)]
    assert verdicts[0] and not verdicts[-1]  # the old ones are stale, the last few fresh
    assert sum(v is not None for v in verdicts) == sum(1 for sent in held if arrival - sent > 0.25 + 0.001)
    # a new sender (seq restarts, another clock) is not judged against the old one's clock: it forms its own baseline
    assert stale.stale(arrival + 0.01, arrival - 5000.0, 1) == UNCONFIRMED


def test_replayed_commands_and_a_replaced_sender_never_move_the_robot():
    """cmd.epoch (KEYS.md): a command not newer than its sender's last is a replay; once a new
    sender (a restarted agent) has taken over, the old one's commands are refused; stops always
    pass; senders without an epoch are left to the stale rule."""
    from labctl.drivers.zenoh_bus.robot import OLD_SENDER, REPLAYED, SenderOrder

    order = SenderOrder(remembered=3)
    first, second = 11, 22
    assert order.check(first, 1, False) == (None, True)
    assert order.check(first, 1, False) == (REPLAYED, False)  # a candidate's own replay
    order.take_over()  # its timing confirmed (StaleCommands)
    assert all(order.check(first, seq, False) == (None, False) for seq in range(2, 50))
    assert order.check(first, 30, False) == (REPLAYED, False)  # captured and sent again
    assert order.check(first, 49, False) == (REPLAYED, False)  # a duplicate
    assert order.check(first, 30, True) == (None, False)  # a stop is applied whatever its seq
    assert order.check(second, 1, False) == (None, True)  # restarted: a new sender, seq from 1
    assert order.check(first, 50, False) == (None, False) and order.epoch == first  # not replaced before it is confirmed
    order.take_over()
    assert order.check(first, 51, False) == (OLD_SENDER, False)  # the replaced one, even with a higher seq
    assert order.check(second, 2, False) == (None, False)
    assert order.check(99, 5, True) == (None, False) and order.epoch == second  # a stranger's stop takes nothing over
    for epoch in (31, 32, 33):  # the oldest senders are forgotten beyond `remembered`
        order.check(epoch, 1, False)
        order.take_over()
    assert first not in order._last and len(order._last) == 3
    assert order.check(0, 1, False) == (None, False)  # no epoch: judged by the stale rule only


def test_a_link_stamps_its_epoch_and_the_codec_round_trips_it():
    from labctl.drivers.zenoh_bus import codec

    cmd = codec.decode_command(codec.encode_command(7, 3, 1.5, 0.1, 0.2, 1.0, 2.0, False, epoch=2**62))
    assert (cmd.seq, cmd.epoch) == (7, 2**62)
    assert codec.decode_command(codec.encode_command(7, 3, 1.5, 0.1, 0.2, 1.0, 2.0, False)).epoch == 0
    with pytest.raises(codec.PayloadError, match="epoch"):
        codec.decode_command(b'{"seq":1,"tick":0,"t":0,"v":0,"omega":0,"wheel_right":0,"wheel_left":0,"stop":false,"epoch":"x"}')


class _Cmd:
    """A cmd sample as the robot's Zenoh callback receives it."""

    def __init__(self, payload: bytes) -> None:
        import zenoh

        self.kind = zenoh.SampleKind.PUT
        self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()


@pytest.mark.parametrize("intruder", ["the old sender's close stop", "a replayed stop of the sender"])
def test_a_stop_of_another_sender_or_a_replayed_stop_never_opens_the_stale_rule(monkeypatch, intruder):
    """Agent B took over from A; B's link is cut and its commands are held. Meanwhile a stop
    arrives that is not B's newest: A's close stop (A's clock 5 s behind B's) or one of B's old
    stops put again 3 s after it was sent. Neither starts the stale rule's baseline again, so B's
    held burst arriving 2 s late is refused (before, a seq that went back reset the baseline to
    that stop's clock and the whole burst was applied)."""
    from labctl.drivers.zenoh_bus import codec
    from labctl.drivers.zenoh_bus.robot import FORM_S, EmulatedRobot, parse_args

    clock = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    robot = EmulatedRobot("R1", parse_args(["--robot", "R1", "--connect", "tcp/127.0.0.1:1", "--pose", "0,0,0"]))
    a, b = 11, 22

    def put(epoch, seq, sent, stop=False, after=0.001):
        clock[0] = sent + after
        before = robot.rx
        robot._on_cmd(_Cmd(codec.encode_command(seq, seq, sent, 0.0 if stop else 0.2, 0.0, 0.0, 0.0, stop, epoch)))
        return robot.rx > before  # applied

    t = 100.0
    for seq in range(1, 50):  # A drives (once its baseline has formed: FORM_S)
        t += 0.005
        assert put(a, seq, t) or t < 100.0 + FORM_S + 0.01
    b_stop_sent = t + 0.005
    assert put(b, 1, b_stop_sent, stop=True)  # B takes over (a restarted agent on another host), a stop first
    for seq in range(2, 100):  # B's moving commands: held until its baseline has formed, then it takes over
        t += 0.005
        assert put(b, seq, t + 0.005) or t < b_stop_sent + FORM_S + 0.01
    assert robot.order.epoch == b
    cut_at = t + 0.005
    if intruder == "the old sender's close stop":
        assert put(a, 50, cut_at + 0.5 - 5.0, stop=True, after=5.0)  # applied: a stop
    else:
        put(b, 1, b_stop_sent, stop=True, after=3.0 + cut_at - b_stop_sent)  # 3 s after it was sent
    held = [(100 + i, cut_at + 0.005 * (i + 1)) for i in range(6)]  # B's commands through the cut
    applied = [put(b, seq, sent, after=2.0) for seq, sent in held]  # delivered 2 s late
    assert applied == [False] * 6 and robot.rejected.get("stale", 0) >= 6, robot.rejected
