"""Mocap frame counters beyond int64 are refused at the wire and counted (``counter_out_of_range``),
never handed to the tick (whose array path holds frame numbers in int64).

A fake child (an executable that stands in for the interpreter the source starts) writes the
frames a child with a garbled counter would write; every wait is bounded, the source is closed.
"""

from __future__ import annotations

import asyncio
import itertools
import sys
import textwrap
import time

import pytest
from labctl.drivers.mocap import MocapPoseSource, MocapSourceOptions, wire
from labctl.drivers.mocap.source import _ChildEnded

from labctl.core.kinematics import Pose
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.ports import PoseFrame
from labctl.runtime.pose_gate_array import ArrayPoseGate

pytest.importorskip("motioncapture")  # the source refuses to start without it


def test_the_wire_refuses_a_counter_beyond_int64_and_keeps_the_largest():
    for counter in (2**63, 2**64 - 1):
        payload = wire.encode_frame(counter, 1.0, [("R1", 0.0, 0.0, 0.0)])[4:]
        with pytest.raises(wire.CounterOutOfRange, match="64-bit"):
            wire.decode_payload(payload)
        with pytest.raises(wire.CounterOutOfRange):
            wire.frame_header(payload)
    largest = wire.encode_frame(wire.MAX_COUNTER, 1.0, [])[4:]
    assert wire.decode_payload(largest).counter == wire.frame_header(largest)[0] == 2**63 - 1


def test_the_largest_counter_is_one_the_array_gate_takes():
    gate = ArrayPoseGate(["R1", "R2"], 0.005, 0.1, 2.0, 10.0)
    gate.ingest(PoseFrame(1, 0.0, {"R1": Pose(0, 0, 0), "R2": Pose(1, 0, 0)}, None), 0.0)
    gate.ingest(PoseFrame(wire.MAX_COUNTER, 0.005, {"R1": Pose(0, 0, 0), "R2": Pose(1, 0, 0)}, None), 0.005)


FAKE_CHILD = textwrap.dedent('''\
    #!{python}
    import json, os, sys, time
    sys.path[:0] = {path!r}
    from labctl.drivers.mocap import wire
    fd = json.loads(sys.argv[-1])["fd"]
    os.write(fd, wire.encode_status(wire.CONNECTED, "fake"))
    for counter in (1, 2, 3, {bad}, 4):
        os.write(fd, wire.encode_frame(counter, time.monotonic(), [("R1", 1.0, 2.0, 0.5)]))
        time.sleep(0.02)
    time.sleep(30)
''')


def _source(tmp_path, bad: int) -> MocapPoseSource:
    fake = tmp_path / "fake-python"
    fake.write_text(FAKE_CHILD.format(python=sys.executable, path=sys.path, bad=bad))
    fake.chmod(0o755)
    opts = MocapSourceOptions(system="mock", mock_bodies={"R1": (0.0,) * 7}, restart_backoff_initial_s=0.05,
                              restart_backoff_max_s=0.1)
    return MocapPoseSource(opts, RealTimeClock(), python=str(fake))


def test_a_child_sending_counter_2_63_is_counted_restarted_and_never_published(tmp_path):
    source = _source(tmp_path, 2**63)

    async def run() -> list[int]:
        numbers: list[int] = []
        await source.start()
        try:
            deadline = time.monotonic() + 20.0
            while source.restarts < 2 and time.monotonic() < deadline:
                frame = source.latest()
                if frame is not None:
                    numbers.append(frame.frame_number)
                await asyncio.sleep(0.002)
        finally:
            await source.close()
        return numbers

    numbers = asyncio.run(run())
    counts = source.fault_counts()
    assert counts["counter_out_of_range"] >= 2 and counts["decode_errors"] == 0
    assert source.restarts >= 2
    assert numbers and all(0 < n <= wire.MAX_COUNTER for n in numbers)
    assert all(b > a for a, b in itertools.pairwise(numbers))  # still increasing across restarts
    assert any("64-bit" in cause for cause in source.rejected)


def test_frame_numbers_that_would_pass_int64_across_restarts_fail_the_source():
    opts = MocapSourceOptions(system="mock", mock_bodies={"R1": (0.0,) * 7})
    source = MocapPoseSource(opts, RealTimeClock())
    source._number_offset = wire.MAX_COUNTER - 1
    with pytest.raises(_ChildEnded) as end:
        source._publish(wire.FrameRecord(2, 0.0, (("R1", 0.0, 0.0, 0.0),)), 0.0)
    assert end.value.fatal and "int64" in end.value.reason
    assert source.latest() is None and source.fault_counts()["counter_out_of_range"] == 1
