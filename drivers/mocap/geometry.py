"""Planar pose from a motion-capture rigid body: position [m] and yaw from the quaternion.

Stdlib only: the child process imports this without pydantic or numpy.

Axis conventions (``up_axis``), both right-handed as seen from above:

* ``"z"`` (VICON, Qualisys, libmotioncapture's default mapping): plane (x, y) = (X, Y),
  yaw = rotation about +Z.
* ``"y"`` (OptiTrack Motive's default): plane (x, y) = (X, −Z), yaw = rotation about +Y.
  (The same map ROS uses to turn a Y-up frame into a Z-up one.)

Yaw is the heading of the body's forward (+x) axis projected onto the ground plane, so it
does not depend on roll and pitch, and it is taken from the quaternion without normalising
it first (the formulas below are homogeneous of degree 2 in (w, x, y, z)).
"""

from __future__ import annotations

import math
from typing import Literal

UpAxis = Literal["z", "y"]
UP_AXES: tuple[str, ...] = ("z", "y")

_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [−π, π) [rad]."""
    r = (a + math.pi) % _TWO_PI - math.pi
    if r >= math.pi:  # float rounding of (tiny negative) % 2π can give exactly 2π
        r -= _TWO_PI
    return r


def yaw_from_quaternion(w: float, x: float, y: float, z: float, up_axis: UpAxis = "z") -> float:
    """Yaw [rad, in [−π, π)] of the rotation q = (w, x, y, z) about the world ``up_axis``.

    With R the rotation matrix of q, the body's forward axis is R·eₓ = (R00, R10, R20);
    for Z up, yaw = atan2(R10, R00); for Y up the plane is (X, −Z), yaw = atan2(−R20, R00).
    """
    r00 = w * w + x * x - y * y - z * z
    if up_axis == "z":
        return wrap_angle(math.atan2(2.0 * (x * y + w * z), r00))
    if up_axis == "y":
        return wrap_angle(math.atan2(2.0 * (w * y - x * z), r00))
    raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")


def planar_position(px: float, py: float, pz: float, up_axis: UpAxis = "z") -> tuple[float, float]:
    """Ground-plane position (x, y) of a 3-D point [same unit as the input]."""
    if up_axis == "z":
        return px, py
    if up_axis == "y":
        return px, -pz
    raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")


def planar_pose(
    position: tuple[float, float, float],
    rotation: tuple[float, float, float, float],
    up_axis: UpAxis = "z",
    yaw_offset_rad: float = 0.0,
    position_scale: float = 1.0,
) -> tuple[float, float, float]:
    """(x [m], y [m], θ [rad]) from a position (scaled by ``position_scale`` into metres) and a
    quaternion (w, x, y, z); θ = yaw + ``yaw_offset_rad`` wrapped to [−π, π).

    Non-finite inputs give NaN components (the caller drops the body as occluded).
    """
    x, y = planar_position(*position, up_axis=up_axis)
    theta = wrap_angle(yaw_from_quaternion(*rotation, up_axis=up_axis) + yaw_offset_rad)
    return x * position_scale, y * position_scale, theta


def quaternion_is_valid(w: float, x: float, y: float, z: float) -> bool:
    """Finite and not (near) zero: a usable rotation."""
    n2 = w * w + x * x + y * y + z * z
    return math.isfinite(n2) and n2 > 1e-12
