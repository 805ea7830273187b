"""Pose batches (``labctl/<lab>/poses/<sender>``): the codec's limits, the pose source's per-body
checks, and that a forged, oversized or replayed batch moves nothing (loopback, scouting off)."""

from __future__ import annotations

import asyncio
import time

import orjson
import pytest
from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.pose_source import POSE_BATCHES_OFF
from labctl.drivers.zenoh_bus.session import open_session

from labctl.runtime.pose_checks import PoseGate
from tests.test_zenoh_bus import endpoint, make_source  # noqa: F401 - fixture

FAR_S = 10.0
"""Bound on waits for samples on loopback [s] (a loaded machine)."""


def entry(frame: int, x: float = 0.0, capture: float | None = 1.0) -> list:
    return [frame, capture, x, 0.0, 0.0]


def batch(**bodies) -> bytes:
    return orjson.dumps({"bodies": bodies})


def test_codec_round_trip_and_per_entry_checks():
    payload = codec.encode_pose_batch({"R1": (3, 1.5, 0.1, 0.2, 0.3), "R2": (4, None, 1.0, 2.0, 3.0)})
    samples, bad = codec.decode_pose_batch(payload)
    assert bad == []
    assert [(b, s.frame, s.capture_time, tuple(s.pose)) for b, s in samples] == [
        ("R1", 3, 1.5, (0.1, 0.2, 0.3)), ("R2", 4, None, (1.0, 2.0, 3.0))]
    samples, bad = codec.decode_pose_batch(batch(
        R1=entry(1), R2=[1, None, None, 0, 0], R3=[True, None, 0, 0, 0], R4=[2**63, None, 0, 0, 0],
        R5=[1, 2], R6=[1, "now", 0, 0, 0], R8=[1.5, None, 0, 0, 0], **{"R7/x": entry(1), "": entry(1)}))
    assert [b for b, _ in samples] == ["R1"]
    assert bad == ["missing field 'x'", "bad field 'frame'", "field 'frame' out of range", "pose batch entry of the wrong shape",
                   "bad field 'capture_time'", "bad field 'frame'", "pose key is not labctl/<lab>/pose/<body>",
                   "pose key is not labctl/<lab>/pose/<body>"]
    with pytest.raises(codec.PayloadError, match="not JSON"):  # JSON has no NaN or infinity
        codec.decode_pose_batch(b'{"bodies": {"R1": [1, null, 1e400, 0, 0]}}')


@pytest.mark.parametrize("payload, cause", [
    (b"x" * (codec.MAX_BATCH_BYTES + 1), "oversized"),
    (b"[" * (codec.MAX_BATCH_BODIES + 3), "nested too deeply"),
    (b"{not json", "not JSON"),
    (b'{"frame": 1, "x": 0}', "not a pose batch"),
    (b"[1]", "not a pose batch"),
    (orjson.dumps({"bodies": {f"B{i}": 0 for i in range(codec.MAX_BATCH_BODIES + 1)}}), "pose batch has too many bodies"),
])
def test_codec_refuses_unusable_batches(payload, cause):
    with pytest.raises(codec.PayloadError) as info:
        codec.decode_pose_batch(payload)
    assert info.value.cause == cause


async def _frames_until(source, predicate, what: str) -> list:
    """Drain ``source`` every 10 ms until ``predicate(frames)``; the frames seen."""
    frames = []
    deadline = time.monotonic() + FAR_S
    while not predicate(frames):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.01)
        frame = source.latest()
        if frame is not None:
            frames.append(frame)
    return frames


def test_batched_bodies_are_checked_as_single_samples_and_bad_batches_move_nothing(endpoint):  # noqa: F811
    """Every entry gets the single samples' checks and counters; an oversized, malformed or
    forged batch gives no pose; a replayed batch gives poses the safety gate rejects (counters do
    not advance), so no robot gets a fresh pose from it."""
    async def scenario():
        source = make_source(endpoint, {}, bodies={"R1", "R2"})
        await source.start()
        peer = open_session("peer", [], [endpoint], False, False)
        gate = PoseGate({"R1", "R2"}, 0.005, 0.5, 5.0, 50.0)
        key = codec.pose_batch_key("lab", "emu")
        try:
            good = batch(R1=entry(1, 0.1, time.monotonic()), R2=entry(1, 0.2, time.monotonic()), R9=entry(1))
            frames = []
            deadline = time.monotonic() + FAR_S
            while not frames:  # declarations take a moment to reach a new peer
                assert time.monotonic() < deadline, "no batch arrived"
                peer.put(key, good)
                await asyncio.sleep(0.05)
                frame = source.latest()
                if frame is not None:
                    frames.append(frame)
            first = frames[0]
            assert set(first.poses) == {"R1", "R2"} and first.stamps["R1"].counter == 1
            assert set(gate.ingest(first, time.monotonic())) == {"R1", "R2"}
            assert source.dropped["unknown body"] >= 1
            source.latest()  # the batches put while waiting
            bad = [(key, b"x" * (codec.MAX_BATCH_BYTES + 1)), (key, b"{"), (key, batch(R1=[1, None, "a", 0, 0])),
                   (key, batch(R1=entry(2, float("nan")))), (codec.pose_batch_key("lab", "a/b"), good)]
            for n, (where, payload) in enumerate(bad):  # one per drain: a drain decodes each sender's newest
                peer.put(where, payload)
                canary = codec.encode_pose(5 + n, 0.2, 0.0, 0.0, time.monotonic())
                peer.put(codec.pose_key("lab", "R2"), canary)  # samples of one peer arrive in order
                seen = await _frames_until(source, lambda f: any("R2" in x.poses for x in f), "the canary")
                assert all(set(f.poses) == {"R2"} for f in seen), [f.poses for f in seen]
            assert source.dropped["oversized"] == 1 and source.dropped["not JSON"] == 1
            assert source.dropped["bad field 'x'"] == 1 and source.dropped["missing field 'x'"] == 1
            replayed = 0
            for _ in range(3):
                peer.put(key, good)  # the first batch again: its counters do not advance
            seen = await _frames_until(source, lambda f: sum("R1" in x.poses for x in f) >= 1, "the replayed batch")
            for frame in seen:
                gate.ingest(frame, time.monotonic())
                replayed += "R1" in frame.poses
            assert replayed >= 1
            assert gate.counts.get("R1.counter_not_advancing", 0) == replayed  # every replayed R1 refused
            assert not any(k.startswith("R1.") and k != "R1.counter_not_advancing" for k in gate.counts), gate.counts
        finally:
            peer.close()
            await source.close()

    asyncio.run(scenario())


def test_a_run_with_access_control_takes_no_batches(endpoint):  # noqa: F811
    async def scenario():
        source = make_source(endpoint, {POSE_BATCHES_OFF: True}, bodies={"R1", "R2"})
        await source.start()
        peer = open_session("peer", [], [endpoint], False, False)
        try:
            peer.put(codec.pose_batch_key("lab", "emu"), batch(R1=entry(1)))
            deadline = time.monotonic() + FAR_S
            while True:  # a single pose after the batch: the batch, had it been taken, came first
                peer.put(codec.pose_key("lab", "R2"), codec.encode_pose(1, 0.0, 0.0, 0.0))
                peer.put(codec.pose_batch_key("lab", "emu"), batch(R1=entry(1)))
                await asyncio.sleep(0.05)
                frame = source.latest()
                if frame is not None:
                    break
                assert time.monotonic() < deadline, "no pose arrived"
            assert set(frame.poses) == {"R2"}
            assert source.bodies() == {"R2"}
        finally:
            peer.close()
            await source.close()

    asyncio.run(scenario())
