"""The ROS 2 messages labctl sends and reads, in CDR (pure functions, no zenoh import).

Sent: ``geometry_msgs/msg/Twist`` (:func:`codec.encode_twist`) and ``TwistStamped``
(:func:`encode_twist_stamped`). Read: ``geometry_msgs/msg/PoseStamped`` and
``nav_msgs/msg/Odometry`` (:func:`decode_pose_stamped`, :func:`decode_odometry`), little- or
big-endian. Layout: a 4-byte encapsulation header (``00 01`` CDR_LE, ``00 00`` CDR_BE, then
two option bytes), then the fields in order, each aligned to its size counted from after the
header (float64 on 8 bytes); a string is a uint32 length counting its NUL, the UTF-8 bytes
and the NUL. Decoders raise :class:`codec.PayloadError` (a stable ``cause``) and nothing else.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

from .codec import CDR_LE_HEADER, PayloadError

MAX_FRAME_ID_BYTES = 256
"""Longest ``frame_id`` / ``child_frame_id`` accepted [bytes]; real ones are under 32."""


def _pad(n: int) -> int:
    return (8 - n % 8) % 8


def encode_twist_stamped(
    stamp_ns: int, frame_id: str, linear: tuple[float, float, float], angular: tuple[float, float, float]
) -> bytes:
    """``geometry_msgs/msg/TwistStamped`` in CDR_LE; ``stamp_ns`` [ns since the Unix epoch]
    becomes the header's ``sec`` and ``nanosec``."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    name = frame_id.encode() + b"\x00"
    body = struct.pack("<iII", sec, nanosec, len(name)) + name
    return CDR_LE_HEADER + body + b"\x00" * _pad(len(body)) + struct.pack("<6d", *linear, *angular)


class RosPose(NamedTuple):
    """A pose read from a ROS 2 message: header stamp [ns since the Unix epoch], frame,
    position [m] and heading = yaw of the orientation [rad, (-π, π]]."""

    stamp_ns: int
    frame_id: str
    x: float
    y: float
    z: float
    yaw: float

    @property
    def stamp(self) -> float:
        """The header stamp [s since the Unix epoch]."""
        return self.stamp_ns * 1e-9


class _Reader:
    """Bounds-checked CDR reader over one payload (offsets count from after the header)."""

    def __init__(self, payload: bytes, what: str) -> None:
        if len(payload) < 4 or payload[0] != 0 or payload[1] not in (0, 1):
            raise PayloadError(f"not a CDR {what}", "bad encapsulation header")
        self.data = payload
        self.pos = 4
        self.endian = "<" if payload[1] == 1 else ">"
        self.what = what

    def _take(self, fmt: str, size: int, align: int):
        self.pos += (align - (self.pos - 4) % align) % align
        end = self.pos + size
        if end > len(self.data):
            raise PayloadError(f"truncated {self.what}", f"{len(self.data)} bytes")
        values = struct.unpack_from(self.endian + fmt, self.data, self.pos)
        self.pos = end
        return values

    def time_ns(self) -> int:
        sec, nanosec = self._take("iI", 8, 4)
        if nanosec >= 1_000_000_000:
            raise PayloadError(f"bad stamp in {self.what}", f"nanosec {nanosec}")
        return sec * 1_000_000_000 + nanosec

    def string(self) -> str:
        (n,) = self._take("I", 4, 4)
        if n == 0 or n > MAX_FRAME_ID_BYTES + 1 or self.pos + n > len(self.data):
            raise PayloadError(f"bad string in {self.what}", f"length {n}")
        raw = self.data[self.pos : self.pos + n]
        self.pos += n
        if raw[-1] != 0:
            raise PayloadError(f"bad string in {self.what}", "no terminating NUL")
        try:
            return raw[:-1].decode()
        except UnicodeDecodeError:
            raise PayloadError(f"bad string in {self.what}", "not UTF-8") from None

    def doubles(self, n: int) -> tuple[float, ...]:
        return self._take(f"{n}d", 8 * n, 8)


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """Heading [rad] of a quaternion: rotation about z, from ``atan2(2(wz + xy), w² + x² − y² − z²)``
    (independent of the quaternion's norm)."""
    return math.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)


def _pose(reader: _Reader, stamp_ns: int, frame_id: str) -> RosPose:
    x, y, z, qx, qy, qz, qw = reader.doubles(7)
    if not all(math.isfinite(v) for v in (x, y, z, qx, qy, qz, qw)):
        raise PayloadError("non-finite pose", f"({x}, {y}, {z}) q=({qx}, {qy}, {qz}, {qw})")
    if qx * qx + qy * qy + qz * qz + qw * qw < 1e-12:
        raise PayloadError("zero quaternion")
    return RosPose(stamp_ns, frame_id, x, y, z, yaw_of(qx, qy, qz, qw))


def decode_pose_stamped(payload: bytes) -> RosPose:
    """``geometry_msgs/msg/PoseStamped``: header, then pose (position, orientation)."""
    reader = _Reader(payload, "PoseStamped")
    stamp = reader.time_ns()
    return _pose(reader, stamp, reader.string())


def decode_odometry(payload: bytes) -> RosPose:
    """``nav_msgs/msg/Odometry``'s pose (header, child_frame_id, then pose.pose); the
    covariances and the twist must be present but are not read."""
    reader = _Reader(payload, "Odometry")
    stamp = reader.time_ns()
    frame_id = reader.string()
    reader.string()  # child_frame_id
    pose = _pose(reader, stamp, frame_id)
    reader.doubles(36 + 6 + 36)  # pose covariance, twist, twist covariance: length check only
    return pose
