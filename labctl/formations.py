"""Profile generators for large formations: chains, trees and grids of followers behind a leader.

Pure functions: the same arguments give the same profile mapping (``labctl profile generate``
writes it as YAML). The formation is laid out in the leader's body frame (x forward, y left,
front points χ [m]), every follower behind the robot it follows; each follower's set-point
(d [m], α [rad]) is read off that layout: with Δ = χ_leader − χ_follower in the follower's
frame, Δ = d (cos α, −sin α) (the inverse of eq. 3's placement in ``Profile.initial_poses``).
The leader's path (a circle or a figure-eight) is sized so the formation's tail clears the
crossing before the head comes back and its outer robots ride a gentle curve; the geofence
holds the path plus the formation's reach.

What the profile's own checks need holds by construction: every leader ahead of its follower
(|α| ≤ :data:`MAX_ALPHA_RAD` < π/2: in view, away from the singular set), every d above the
minimum distance, neighbours in the layout at least ``spacing_m`` apart, the path inside the
geofence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from labctl.errors import ConfigurationError
from labctl.profile_types import MAX_COORDINATE_M, MAX_DURATION_S, MAX_ROBOTS

Shape = Literal["chain", "tree", "grid"]
Path = Literal["circle", "lemniscate"]
SHAPES: tuple[str, ...] = ("chain", "tree", "grid")
PATHS: tuple[str, ...] = ("circle", "lemniscate")

MAX_ALPHA_RAD = math.radians(60.0)
"""Widest formation angle generated: rows behind fall back until the leader is within ±60°."""
MIN_SPACING_M = 0.2
TOP_SPEED_FRACTION = 0.25
"""The fastest robot (outermost on the tightest curve) at this fraction of the wheels' top speed."""
MAX_LEADER_SPEED_MPS = 0.3
REACH_MARGIN_M = 1.0


@dataclass(frozen=True)
class FormationRequest:
    """What to generate. spacing_m: distance between neighbours in the layout [m]; branching:
    children per robot of a tree; columns: followers per row of a grid (0: about √N); path: the
    leader's reference; duration_s, tick_s [s]."""

    shape: Shape
    robots: int
    spacing_m: float = 0.3
    branching: int = 2
    columns: int = 0
    path: Path = "circle"
    duration_s: float = 30.0
    tick_s: float = 0.005
    seed: int = 0
    controller: Literal["adrc", "pi"] = "adrc"
    name: str | None = None


@dataclass(frozen=True)
class Layout:
    """Front points [m; leader's body frame] in formation order (leader first at the origin) and
    each robot's leader index (−1 for the leader)."""

    points: np.ndarray
    parent: list[int]


def _check(req: FormationRequest) -> None:
    if req.shape not in SHAPES:
        raise ConfigurationError(f"formation shape {req.shape!r}: expected one of {', '.join(SHAPES)}")
    if req.path not in PATHS:
        raise ConfigurationError(f"leader path {req.path!r}: expected one of {', '.join(PATHS)}")
    if not 2 <= req.robots <= MAX_ROBOTS:
        raise ConfigurationError(f"--robots {req.robots}: expected 2 to {MAX_ROBOTS} robots (leader included)")
    if not (math.isfinite(req.spacing_m) and MIN_SPACING_M <= req.spacing_m <= 10.0):
        raise ConfigurationError(f"--spacing {req.spacing_m} m: expected {MIN_SPACING_M} to 10 m between neighbours")
    if not (math.isfinite(req.duration_s) and 0.0 < req.duration_s <= MAX_DURATION_S):
        raise ConfigurationError(f"--duration {req.duration_s} s: expected more than 0 and at most {MAX_DURATION_S:g} s")
    if not 1 <= req.branching <= 16:
        raise ConfigurationError(f"--branching {req.branching}: expected 1 to 16 children per robot")
    if not 0 <= req.columns <= MAX_ROBOTS:
        raise ConfigurationError(f"--columns {req.columns}: expected 0 (about √N) to {MAX_ROBOTS}")


def parents(shape: Shape, n: int, branching: int = 2, columns: int = 0) -> list[int]:
    """Leader index of each of n robots (robot 0 leads): chain i−1, tree ⌊(i−1)/b⌋, grid the robot
    ahead in its column (the first row follows the leader)."""
    if shape == "chain":
        return [-1] + list(range(n - 1))
    if shape == "tree":
        return [-1] + [(i - 1) // branching for i in range(1, n)]
    cols = grid_columns(n, columns)
    return [-1] + [0 if i - 1 < cols else i - cols for i in range(1, n)]


def grid_columns(n: int, columns: int = 0) -> int:
    """Followers per grid row: ``columns`` or ⌈√(n−1)⌉."""
    return max(1, min(columns or math.ceil(math.sqrt(n - 1)), n - 1))


def layout(req: FormationRequest) -> Layout:
    """The formation's front points: level by level (depth from the leader), each level in rows of
    at most ``width`` robots centred on the leader's track, ordered by their leader's lateral place;
    a row sits ``spacing_m`` behind the one ahead, further where needed so that every robot's
    leader is within ±:data:`MAX_ALPHA_RAD` of straight ahead."""
    n, s = req.robots, req.spacing_m
    parent = parents(req.shape, n, req.branching, req.columns)
    if req.shape == "chain":
        width = 1
    elif req.shape == "grid":
        width = grid_columns(n, req.columns)
    else:
        width = max(req.branching, math.ceil(math.sqrt(n)))
    depth = [0] * n
    for i in range(1, n):
        depth[i] = depth[parent[i]] + 1
    points = np.zeros((n, 2))
    x_row = 0.0
    tan_max = math.tan(MAX_ALPHA_RAD)
    for level in range(1, max(depth) + 1):
        members = sorted((i for i in range(n) if depth[i] == level), key=lambda i: (points[parent[i], 1], i))
        for start in range(0, len(members), width):
            row = members[start : start + width]
            ys = [(k - 0.5 * (len(row) - 1)) * s for k in range(len(row))]
            if req.shape == "grid":  # full-width rows stay aligned with the columns they follow
                ys = [points[parent[i], 1] if level > 1 else y for i, y in zip(row, ys)]
            x_row -= s
            for i, y in zip(row, ys):
                x_row = min(x_row, points[parent[i], 0] - abs(points[parent[i], 1] - y) / tan_max)
            for i, y in zip(row, ys):
                points[i] = (x_row, y)
    return Layout(points, parent)


def set_points(lay: Layout) -> list[tuple[float, float]]:
    """(d [m], α [rad]) per robot from its layout: Δ = χ_leader − χ_follower = d (cos α, −sin α)."""
    out = [(0.0, 0.0)]
    for i in range(1, len(lay.parent)):
        dx, dy = lay.points[lay.parent[i]] - lay.points[i]
        out.append((math.hypot(dx, dy), math.atan2(-dy, dx)))
    return out


def bend_sum(lay: Layout, sp: list[tuple[float, float]]) -> float:
    """max over robots of Σ d² [m²] along the links from the leader to it. Each follower holds (d, α)
    in its own frame, whose heading on a curve of radius R lags its leader's by about d/R, so a
    robot drifts ~Σd²/R from the rigid layout; neighbours on different branches drift differently."""
    acc = [0.0] * len(lay.parent)
    for i in range(1, len(lay.parent)):
        acc[i] = acc[lay.parent[i]] + sp[i][0] ** 2
    return max(acc)


def _path_shape(path: Path) -> tuple[float, float, float, float]:
    """For the unit-size path: (lap length [m], loop length before it meets itself [m], smallest
    radius of curvature [m], half-height [m] of its bounding box)."""
    if path == "circle":
        return 2.0 * math.pi, 2.0 * math.pi, 1.0, 1.0
    s = np.linspace(0.0, 2.0 * math.pi, 20001)  # Gerono: x = sin s, y = sin s cos s
    dx, dy = np.cos(s), np.cos(2.0 * s)
    ddx, ddy = -np.sin(s), -2.0 * np.sin(2.0 * s)
    speed = np.hypot(dx, dy)
    lap = float(np.trapezoid(speed, s))
    radius = float(np.min(speed**3 / np.maximum(np.abs(dx * ddy - dy * ddx), 1e-12)))
    return lap, 0.5 * lap, radius, 0.5


def generate_profile(req: FormationRequest, wheel_radius: float = 0.045, wheel_speed_max: float = 30.0) -> dict:
    """A profile mapping (for :func:`labctl.profile.parse_profile` or YAML) of the requested formation."""
    _check(req)
    lay = layout(req)
    sp = set_points(lay)
    half_width = float(np.max(np.abs(lay.points[:, 1])))
    length = float(-np.min(lay.points[:, 0]))
    reach = float(np.max(np.hypot(lay.points[:, 0], lay.points[:, 1])))
    bend = bend_sum(lay, sp)
    lap1, loop1, radius1, half_height1 = _path_shape(req.path)
    size = max(
        (1.5 * (length + 2.0 * half_width) + REACH_MARGIN_M) / loop1,  # the tail clears the loop before the head returns
        (3.0 * half_width + 0.5) / radius1,  # the outermost robot rides at most ~1.3x the leader's speed
        bend / (2.0 * req.spacing_m) / radius1,  # on the curve the formation bends by ~Σd²/R: half a spacing
        0.5,
    )
    curve = size * radius1
    leader_speed = min(MAX_LEADER_SPEED_MPS, TOP_SPEED_FRACTION * wheel_speed_max * wheel_radius * curve / (curve + half_width))
    period = round(size * lap1 / leader_speed, 3)
    size = round(size, 3)
    if req.path == "circle":
        trajectory: dict = {"kind": "circle", "center": [0.0, 0.0], "radius": size, "period_s": period}
        bbox = (size, size)
    else:
        trajectory = {"kind": "lemniscate", "center": [0.0, 0.0], "size": size, "period_s": period}
        bbox = (size, size * half_height1)
    fence = [round(bbox[0] + reach + REACH_MARGIN_M, 3), round(bbox[1] + reach + REACH_MARGIN_M, 3)]
    if max(fence) > MAX_COORDINATE_M:
        raise ConfigurationError(
            f"--robots {req.robots} at --spacing {req.spacing_m:g} m in a {req.shape}: the leader's path ({size:g} m) and the "
            f"formation's reach ({reach:.1f} m) need an arena of ±{max(fence):.0f} m, more than the ±{MAX_COORDINATE_M:g} m a "
            f"profile holds; use fewer robots, a smaller spacing or a wider shape (tree --branching, grid --columns)")
    names = [f"R{i}" for i in range(req.robots)]
    robots: list[dict] = [{"name": names[0], "trajectory": trajectory}]
    for i in range(1, req.robots):
        d, alpha = sp[i]
        robots.append({"name": names[i], "follows": names[lay.parent[i]],
                       "formation": [{"from_s": 0.0, "d": round(d, 9), "alpha": round(alpha, 12)}]})
    shape_text = {"chain": "a chain", "tree": f"a tree (branching {req.branching})",
                  "grid": f"a grid ({grid_columns(req.robots, req.columns)} columns)"}[req.shape]
    duration = req.duration_s
    return {
        "name": req.name or f"{req.shape}-{req.robots}",
        "description": f"Generated: {req.robots} robots in {shape_text}, {req.spacing_m} m apart, "
                       f"the leader on a {req.path} ({leader_speed:.2f} m/s)",
        "tick_s": req.tick_s,
        "duration_s": duration,
        "seed": req.seed,
        "controller": req.controller,
        "robots": robots,
        "safety": {"geofence": {"x": [-fence[0], fence[0]], "y": [-fence[1], fence[1]]}},
        "metrics": {"windows_s": [[0.0, duration], [0.5 * duration, duration]]},
    }
