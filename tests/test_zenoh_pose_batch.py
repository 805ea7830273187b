"""Pose batches (``labctl/<lab>/poses/<sender>``): the codec's limits, the pose source's per-body
checks, and that a forged, oversized or replayed batch moves nothing (loopback, scouting off)."""

from __future__ import annotations

import asyncio
import time

import orjson
import pytest
import zenoh
from labctl.drivers.zenoh_bus import codec, pose_source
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


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def __len__(self) -> int:
        return len(self._data)

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    """What the drain reads of a Zenoh sample (no timestamp: arrival = the last emptying drain)."""

    kind = zenoh.SampleKind.PUT
    timestamp = None
    attachment = None

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(payload)


class _Ring:
    """A subscriber's ring holding ``samples`` (oldest first)."""

    def __init__(self, samples: list) -> None:
        self._samples = list(samples)

    def try_recv(self):
        return self._samples.pop(0) if self._samples else None


class _Spy:
    """Counts the drain's batch work: bytes parsed, entries looked at, entries fully checked."""

    def __init__(self, monkeypatch, source) -> None:
        self.parsed = self.looked_at = self.checked = 0
        parse, entry, allowed = codec.parse_pose_batch, codec._batch_entry, source._body_allowed

        def spy_parse(payload):
            self.parsed += len(payload)
            return parse(payload)

        def spy_entry(body, value):
            self.checked += 1
            return entry(body, value)

        def spy_allowed(body, key):
            self.looked_at += key.startswith(source._batch_prefix)
            return allowed(body, key)

        monkeypatch.setattr(codec, "parse_pose_batch", spy_parse)
        monkeypatch.setattr(codec, "_batch_entry", spy_entry)
        monkeypatch.setattr(source, "_body_allowed", spy_allowed)


def _flooded(source, batches: list[tuple[str, bytes]], singles: list[tuple[str, bytes]] = ()) -> None:
    """Make ``source`` drain these samples as if Zenoh had them waiting (no session)."""
    lab = source.options.lab
    source._subscribers = [_Ring([_Sample(codec.pose_key(lab, b), p) for b, p in singles])]
    source._batches = _Ring([_Sample(codec.pose_batch_key(lab, s), p) for s, p in batches])


def _big_batch(prefix: str, n: int = codec.MAX_BATCH_BODIES) -> bytes:
    """A batch of ``n`` bodies with long names (~27 KB for the most a batch may have)."""
    return batch(**{f"{prefix}{i:03d}xxxxxxxxxxxxxxxxxxxxxxx": entry(1, 1.0 + i, 1.0e9) for i in range(n)})


def test_a_flood_of_batches_costs_one_batch_per_drain(monkeypatch):
    """32 senders' full batches of bodies the source does not take: one drain parses at most one
    batch's bytes, looks at at most one batch's entries, fully checks none of them (the name is
    tested first), and counts every batch it did not read; single samples keep their own budget."""
    source = make_source("tcp/127.0.0.1:1", {}, bodies={"R1", "R2"})
    spy = _Spy(monkeypatch, source)
    flood = [(f"s{n}", _big_batch("U")) for n in range(pose_source.BATCH_RING_CAPACITY)]
    assert len(flood[0][1]) <= codec.MAX_BATCH_BYTES
    _flooded(source, flood, [("R1", codec.encode_pose(1, 0.5, 0.0, 0.0))])
    frame = source.latest()
    assert spy.parsed <= pose_source.BATCH_BYTES_MAX and spy.looked_at <= pose_source.BATCH_ENTRIES_MAX
    assert spy.checked == 0
    assert source.dropped["unknown body"] == spy.looked_at == codec.MAX_BATCH_BODIES
    assert source.dropped[pose_source.OVER_BUDGET] == len(flood) - 1  # every batch not read is counted
    assert frame is not None and set(frame.poses) == {"R1"}  # the single sample still gets through


def test_a_flood_of_valid_batches_checks_at_most_one_batch_of_entries(monkeypatch):
    """Bodies the source takes (unknown ones accepted): the entries fully checked in a drain are at
    most ``BATCH_ENTRIES_MAX``; a sender whose newest batch is over budget gives no pose (its older
    batches are not read instead: they would be stale)."""
    source = make_source("tcp/127.0.0.1:1", {}, bodies={"R1"})
    source.expected_bodies = None
    spy = _Spy(monkeypatch, source)
    stale, fresh = batch(R1=entry(1, 0.1)), batch(R1=entry(2, 0.2), **{f"V{i}": entry(2) for i in range(40)})
    first = _big_batch("A", codec.MAX_BATCH_BODIES - 1)  # leaves room for R1 among the tracked bodies
    _flooded(source, [("s0", first), ("late", stale), ("s1", _big_batch("B")), ("late", fresh)])
    frame = source.latest()
    assert spy.checked <= pose_source.BATCH_ENTRIES_MAX and spy.parsed <= pose_source.BATCH_BYTES_MAX
    assert len(frame.poses) == codec.MAX_BATCH_BODIES - 1 and "R1" not in frame.poses
    assert source.dropped[pose_source.OVER_BUDGET] == 2  # late's newest (41 entries > 1 left) and s1's (bytes)
    _flooded(source, [("late", fresh)])  # the next drain has a budget of its own
    frame = source.latest()
    assert frame.poses["R1"] == (0.2, 0.0, 0.0) and frame.stamps["R1"].counter == 2
