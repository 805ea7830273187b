"""Reference schedules: leader trajectories χ*(t) and follower formation schedules η*(t).

Time t in seconds from the start of the run; positions in metres (world frame), angles in
radians. Controllers only evaluate these at t — never their derivatives.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Protocol, Sequence

from labctl.core.kinematics import PairMeasurement, Vector2
from labctl.errors import ConfigurationError


class Trajectory(Protocol):
    """A leader reference: χ*(t) [m; world frame]."""

    def point(self, t: float) -> Vector2: ...


@dataclass(frozen=True)
class Circle:
    """Circle of ``radius`` [m] about ``center`` [m], one lap per ``period`` [s].

    Starts at angle ``phase`` [rad] from the +x axis; ``clockwise`` selects the direction.
    """

    center: Vector2 = (0.0, 0.0)
    radius: float = 0.5
    period: float = 30.0
    phase: float = 0.0
    clockwise: bool = False

    def point(self, t: float) -> Vector2:
        sign = -1.0 if self.clockwise else 1.0
        angle = self.phase + sign * 2.0 * math.pi * t / self.period
        return (self.center[0] + self.radius * math.cos(angle), self.center[1] + self.radius * math.sin(angle))


@dataclass(frozen=True)
class Lemniscate:
    """Figure-eight (lemniscate of Gerono) of half-width ``size`` [m], one loop per ``period`` [s]."""

    center: Vector2 = (0.0, 0.0)
    size: float = 0.5
    period: float = 40.0

    def point(self, t: float) -> Vector2:
        s = 2.0 * math.pi * t / self.period
        return (self.center[0] + self.size * math.sin(s), self.center[1] + self.size * math.sin(s) * math.cos(s))


class Polyline:
    """Constant ``speed`` [m/s] along straight segments through ``waypoints`` [m].

    Holds the last waypoint at the end, or starts again from the first when ``loop``.
    """

    def __init__(self, waypoints: Sequence[Vector2], speed: float, loop: bool = False) -> None:
        points = [(float(p[0]), float(p[1])) for p in waypoints]
        if len(points) < 2:
            raise ConfigurationError(f"a polyline needs at least 2 waypoints, got {len(points)}")
        if not (math.isfinite(speed) and speed > 0.0):
            raise ConfigurationError(f"polyline speed must be a positive number [m/s], got {speed!r}")
        if loop:
            points.append(points[0])
        self.points = points
        self.speed = speed
        self.loop = loop
        self.arc = [0.0]
        for a, b in zip(points, points[1:]):
            self.arc.append(self.arc[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
        if self.arc[-1] <= 0.0:
            raise ConfigurationError("polyline waypoints must not all coincide")

    def point(self, t: float) -> Vector2:
        s = self.speed * max(t, 0.0)
        total = self.arc[-1]
        if self.loop:
            s %= total
        elif s >= total:
            return self.points[-1]
        i = min(bisect.bisect_right(self.arc, s) - 1, len(self.points) - 2)
        seg = self.arc[i + 1] - self.arc[i]
        f = 0.0 if seg == 0.0 else (s - self.arc[i]) / seg
        a, b = self.points[i], self.points[i + 1]
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))


class FormationSchedule:
    """Piecewise-constant η*(t) = (d* [m], α* [rad]): each segment holds from its start time [s]."""

    def __init__(self, segments: Sequence[tuple[float, float, float]]) -> None:
        ordered = sorted((float(t), float(d), float(a)) for t, d, a in segments)
        if not ordered:
            raise ConfigurationError("a formation schedule needs at least one segment")
        self.starts = [s[0] for s in ordered]
        self.values = [PairMeasurement(s[1], s[2]) for s in ordered]
        self._segment = self._segment_at(-math.inf)

    def _segment_at(self, t: float) -> tuple[float, float, PairMeasurement]:
        """(from [s], until [s], η*) of the segment holding at t: the first segment also holds before its start."""
        starts = self.starts
        i = max(bisect.bisect_right(starts, t) - 1, 0)
        until = starts[i + 1] if i + 1 < len(starts) else math.inf
        return (starts[i] if i > 0 else -math.inf), until, self.values[i]

    def reference(self, t: float) -> PairMeasurement:
        """η* at t [s]. The segment found last is kept: a tick inside it needs no search."""
        since, until, value = self._segment
        if since <= t < until:
            return value
        self._segment = segment = self._segment_at(t)
        return segment[2]
