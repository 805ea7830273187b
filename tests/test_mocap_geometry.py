"""Yaw from a quaternion, the planar pose, and the child → parent record codec (pure code)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.drivers.mocap import planar_pose, wrap_angle, yaw_from_quaternion
from labctl.drivers.mocap import wire

PI = math.pi


def about(axis: tuple[float, float, float], angle: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``angle`` about the unit ``axis``."""
    s = math.sin(angle / 2.0)
    return (math.cos(angle / 2.0), axis[0] * s, axis[1] * s, axis[2] * s)


def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def angle_diff(a: float, b: float) -> float:
    return abs(wrap_angle(a - b))


@pytest.mark.parametrize(
    ("q", "up", "expected"),
    [
        ((1.0, 0.0, 0.0, 0.0), "z", 0.0),
        ((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), "z", PI / 2),  # +90° about z
        ((math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)), "z", -PI / 2),
        ((0.0, 0.0, 0.0, 1.0), "z", -PI),  # 180°: the half-open range gives −π
        ((math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), "y", PI / 2),  # +90° about y (Y up)
        ((math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), "z", 0.0),  # pitch only: no yaw with Z up
        ((math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0), "z", 0.0),  # roll only
        ((2.0 * math.sqrt(0.5), 0.0, 0.0, 2.0 * math.sqrt(0.5)), "z", PI / 2),  # not normalised
    ],
)
def test_known_rotations(q, up, expected):
    assert yaw_from_quaternion(*q, up_axis=up) == pytest.approx(expected, abs=1e-12)


def test_unknown_up_axis_is_a_clear_error():
    with pytest.raises(ValueError, match="up_axis"):
        yaw_from_quaternion(1.0, 0.0, 0.0, 0.0, up_axis="x")


angles = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(angle=angles, up=st.sampled_from(["z", "y"]), scale=st.floats(0.1, 10.0))
def test_pure_rotation_about_up_axis_recovers_the_angle(angle, up, scale):
    axis = (0.0, 0.0, 1.0) if up == "z" else (0.0, 1.0, 0.0)
    q = tuple(scale * c for c in about(axis, angle))
    yaw = yaw_from_quaternion(*q, up_axis=up)
    assert -PI <= yaw < PI
    assert angle_diff(yaw, angle) < 1e-9


@settings(max_examples=300, deadline=None)
@given(yaw=angles, tilt=st.floats(-1.2, 1.2), tilt_axis=st.sampled_from([(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]))
def test_yaw_ignores_roll_and_pitch_and_the_sign_of_q(yaw, tilt, tilt_axis):
    # yaw ∘ (roll or pitch below 90°): the forward axis still projects onto the heading
    q = qmul(about((0.0, 0.0, 1.0), yaw), about(tilt_axis, tilt))
    assert angle_diff(yaw_from_quaternion(*q), yaw) < 1e-9
    assert angle_diff(yaw_from_quaternion(*(-c for c in q)), yaw) < 1e-9  # q and −q: one rotation


@given(a=st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -PI <= w < PI
    assert abs(math.remainder(w - a, 2 * PI)) < 1e-6


def test_wrap_angle_edges():
    assert wrap_angle(PI) == -PI
    assert wrap_angle(-PI) == -PI
    assert wrap_angle(-1e-300) < PI


def test_planar_pose_y_up_maps_minus_z_to_plane_y():
    q = about((0.0, 1.0, 0.0), PI / 2)
    x, y, theta = planar_pose((1.0, 5.0, -2.0), q, up_axis="y", position_scale=1e-3)
    assert (x, y) == pytest.approx((1e-3, 2e-3))
    assert theta == pytest.approx(PI / 2)
    # yaw offset wraps
    assert planar_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), yaw_offset_rad=3 * PI / 2)[2] == pytest.approx(-PI / 2)


# -- wire codec -------------------------------------------------------------------------------


def test_frame_record_exact_bytes():
    rec = wire.encode_frame(7, 1.5, [("r1", 1.0, -2.0, 0.5)])
    payload = b"F" + struct.pack("<QdH", 7, 1.5, 1) + b"\x02r1" + struct.pack("<ddd", 1.0, -2.0, 0.5)
    assert rec == struct.pack("<I", len(payload)) + payload
    assert len(payload) == 1 + 8 + 8 + 2 + 1 + 2 + 24


def test_status_record_exact_bytes():
    assert wire.encode_status(wire.CONNECTING, "hi") == b"\x04\x00\x00\x00S\x01hi"


def test_round_trip_through_a_split_stream():
    records = [
        wire.encode_status(wire.CONNECTED, "connected to mock"),
        wire.encode_frame(1, 10.0, [("a", 1.0, 2.0, 3.0), ("bé", math.nan, math.nan, math.nan)]),
        wire.encode_frame(2, 10.01, []),
    ]
    stream = b"".join(records)
    reader = wire.RecordReader()
    got = []
    for i in range(0, len(stream), 5):  # arrives in arbitrary pieces
        reader.feed(stream[i : i + 5])
        got += [wire.decode_payload(p) for p in reader.payloads()]
    assert reader.pending == 0
    assert got[0] == wire.StatusRecord(wire.CONNECTED, "connected to mock")
    assert got[1].counter == 1 and got[1].bodies[0] == ("a", 1.0, 2.0, 3.0)
    assert got[1].bodies[1][0] == "bé" and math.isnan(got[1].bodies[1][1])
    assert got[2] == wire.FrameRecord(2, 10.01, ())


@pytest.mark.parametrize(
    "payload",
    [b"", b"X123", b"F\x00", wire.encode_frame(1, 0.0, [("a", 1.0, 2.0, 3.0)])[4:-3], b"S\x09oops",
     wire.encode_frame(1, 0.0, [])[4:] + b"junk"],
)
def test_malformed_payloads_raise_wire_error(payload):
    with pytest.raises(wire.WireError):
        wire.decode_payload(payload)


def test_impossible_length_is_a_wire_error():
    reader = wire.RecordReader()
    reader.feed(b"\xff\xff\xff\xff")
    with pytest.raises(wire.WireError, match="length"):
        reader.payloads()


@pytest.mark.parametrize("n", [0, wire.MAX_RECORD_BYTES + 1, 0xFFFFFFFF])
def test_a_length_outside_the_record_bound_is_an_oversized_record(n):
    reader = wire.RecordReader()
    reader.feed(n.to_bytes(4, "little") + b"F")
    with pytest.raises(wire.OversizedRecord):
        reader.payloads()


def test_the_reader_buffers_at_most_one_record_bound():
    reader = wire.RecordReader()
    reader.feed(wire.MAX_RECORD_BYTES.to_bytes(4, "little") + b"F" * (wire.MAX_RECORD_BYTES - 1))
    assert reader.payloads() == [] and reader.pending == 4 + wire.MAX_RECORD_BYTES - 1
    reader.feed(b"F")
    assert len(reader.payloads()[0]) == wire.MAX_RECORD_BYTES and reader.pending == 0


def test_frame_header_reads_counter_and_time_without_the_bodies():
    payload = wire.encode_frame(41, 2.25, [("a", 1.0, 2.0, 3.0)])[4:]
    assert wire.frame_header(payload) == (41, 2.25)
    with pytest.raises(wire.WireError):
        wire.frame_header(b"S\x01")
