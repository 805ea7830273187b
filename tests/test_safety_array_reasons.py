"""The array supervisor's stop-reason bits: any number of distinct extra-stop reasons (a replayed
session or the bus may carry many) stops the robot; past the 62nd they share one bit."""

from __future__ import annotations

from labctl.runtime.safety_array import OTHER_REASONS, ReasonBits


def test_reasons_beyond_the_bits_share_one_and_still_stop():
    bits = ReasonBits()
    fixed = len(bits.names)
    masks = [bits.of(f"agent reason {i}") for i in range(200)]
    assert len(bits.names) == 63 and bits.names[-1] == OTHER_REASONS
    assert all(0 < m < 2**63 for m in masks)  # every one a bit of an int64
    assert len(set(masks[: 62 - fixed])) == 62 - fixed  # own bits while they last
    assert set(masks[62 - fixed:]) == {bits.bit[OTHER_REASONS]}
    assert bits.set_of(masks[0] | masks[-1]) == {"agent reason 0", OTHER_REASONS}
    assert bits.of("agent reason 3") == masks[3] and bits.of(OTHER_REASONS) == masks[-1]
