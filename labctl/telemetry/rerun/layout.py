"""The row layout: one tick as a flat vector of floats, packed from a TelemetrySample (live) or
taken from a RunLog (replay), and the run's shape (robots, formation, arena, reference path).

Row = ``HEAD`` run columns (tick, k·h [s], lateness [s], compute [s], drops, wall clock
[s since the Unix epoch; NaN when unknown]), then
``PER_ROBOT`` columns per robot in formation order: pose (x, y [m], θ [rad]; world frame),
measurement, reference, error, ẑ (two channels each), applied (v [m/s], ω [rad/s]), status
code, saturated, link up. Fault totals travel beside the rows (:func:`fault_sample`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from labctl.runlog import STATUS_CODES, RunLog
from labctl.telemetry import TelemetrySample

if TYPE_CHECKING:
    from labctl.profile import Profile
    from labctl.runtime.safety import SafetyEvent

# -- the row: one tick as a flat vector of floats --------------------------------------------
C_TICK, C_TIME, C_LATE, C_COMP, C_DROPS, C_WALL = range(6)
HEAD = 6
# per robot, in formation order, at HEAD + i * PER_ROBOT:
R_X, R_Y, R_TH, R_M0, R_M1, R_R0, R_R1, R_E0, R_E1, R_Z0, R_Z1, R_V, R_W, R_STATUS, R_SAT, R_LINK = range(16)
PER_ROBOT = 16

_NAN = float("nan")
_NAN2 = (_NAN, _NAN)
_NAN3 = (_NAN, _NAN, _NAN)
_NAN8 = (_NAN,) * 8
_NO_DATA = float(STATUS_CODES["no_data"])


PALETTE_NAMES = ("blue", "orange", "green", "red", "purple", "brown", "pink", "grey", "olive", "cyan")
PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]


@dataclass(frozen=True)
class RunLayout:
    """What the writer needs to know about a run: robots, formation, arena, reference path."""

    names: tuple[str, ...]
    leader_of: dict[str, Optional[str]]
    root: str
    front_point_l: float
    tick_s: float
    geofence: Optional[tuple[tuple[float, float], tuple[float, float]]]
    reference_path: np.ndarray = field(repr=False)
    profile_name: str = ""
    controller: str = ""
    initial_xy: tuple[tuple[float, float], ...] = ()
    bands: tuple[float, float, float] = (0.01, 0.01, 0.05)
    """Settling bands: position [m], distance [m], angle [rad] (the profile's metrics)."""
    duration_s: float = 0.0

    @classmethod
    def from_profile(cls, profile: "Profile", path_step_s: float = 0.02) -> "RunLayout":
        graph = profile.graph()
        trajectory = profile.trajectory()
        n = max(int(math.ceil(profile.duration_s / path_step_s)), 1)
        path = np.array([trajectory.point(i * profile.duration_s / n) for i in range(n + 1)], dtype=float)
        fence = profile.safety.geofence
        return cls(
            names=tuple(graph.order),
            leader_of=dict(graph.leader_of),
            root=graph.root,
            front_point_l=profile.geometry.front_point_l,
            tick_s=profile.tick_s,
            geofence=(tuple(fence.x), tuple(fence.y)) if fence is not None else None,
            reference_path=path,
            profile_name=profile.name,
            controller=profile.controller,
            initial_xy=tuple((p.x, p.y) for p in profile.initial_poses().values()),
            bands=(profile.metrics.position_band_m, profile.metrics.distance_band_m, profile.metrics.angle_band_rad),
            duration_s=profile.duration_s,
        )

    @property
    def width(self) -> int:
        return HEAD + PER_ROBOT * len(self.names)

    def base(self, name: str) -> int:
        return HEAD + PER_ROBOT * self.names.index(name)

    def color(self, name: str) -> tuple[int, int, int]:
        return PALETTE[self.names.index(name) % len(PALETTE)]

    def arena_bounds(self, margin_m: float = 0.3) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x range, y range) [m] of where the run happens: the reference path and the robots'
        start, plus ``margin_m`` (followers trail the leader by their distance), within the
        geofence; square-ish, so the top view is not stretched."""
        pts = np.asarray(self.reference_path, dtype=float).reshape(-1, 2)
        if self.initial_xy:
            pts = np.vstack([pts, np.asarray(self.initial_xy, dtype=float)])
        pts = pts[np.isfinite(pts).all(axis=1)]
        if not len(pts):
            return self.geofence or ((-1.0, 1.0), (-1.0, 1.0))
        (x0, y0), (x1, y1) = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
        if self.geofence is not None:
            (gx0, gx1), (gy0, gy1) = self.geofence
            x0, x1, y0, y1 = max(x0, gx0), min(x1, gx1), max(y0, gy0), min(y1, gy1)
        half = max(x1 - x0, y1 - y0) / 2.0
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        return (float(cx - half), float(cx + half)), (float(cy - half), float(cy + half))


# -- packing: TelemetrySample / RunLog → rows -------------------------------------------------
def pack_sample(s: TelemetrySample, names: Sequence[str], drops: int, row: list[float], wall_offset_s: float = _NAN) -> None:
    """Append one sample's row to ``row`` (flat list of floats); layout of the C_/R_ constants.

    ``wall_offset_s``: Unix time minus the daemon clock [s] (:func:`wall_offset`); wall = offset + ``s.now``.
    """
    out = s.out
    row.extend((s.tick, s.time_s, s.lateness_s, s.compute_s, drops, wall_offset_s + s.now))
    fresh, results, applied, link_up = out.fresh, out.results, out.applied, s.link_up
    for name in names:
        pose = fresh.get(name)
        row.extend(pose if pose is not None else _NAN3)
        res = results.get(name)
        if res is None:
            row.extend(_NAN8)
            status, sat = _NO_DATA, 0.0
        else:
            o = res.output
            row.extend(res.measurement)
            row.extend(o.reference)
            row.extend(o.e)
            row.extend(o.z_hat)
            status, sat = float(STATUS_CODES[o.status]), 1.0 if res.saturated else 0.0
        row.extend(applied.get(name, _NAN2))
        row.extend((status, sat, 1.0 if link_up.get(name) else 0.0))


def wall_offset(now: float, unix_s: float, monotonic_s: float, same_clock_within_s: float = 60.0) -> float:
    """Unix time minus the daemon clock [s], from the first sample's ``now`` and the clocks read
    as it is packed: a real-time daemon clock is ``time.monotonic`` (offset exact, whatever the
    batching delay); a virtual clock (far from it) is anchored at that moment instead."""
    if abs(monotonic_s - now) < same_clock_within_s:
        return unix_s - monotonic_s
    return unix_s - now


def rows_from_runlog(log: RunLog, layout: RunLayout, wall_s: Optional[np.ndarray] = None) -> np.ndarray:
    """The rows of a recorded run: tick, pose, measurement, reference, error, ẑ, command, status.

    Lateness, compute time, drops and link state are not in a RunLog (NaN); ``wall_s`` [s since
    the Unix epoch] per tick when known, else the wall-clock column is NaN.
    """
    n = len(log.t)
    rows = np.full((n, layout.width), np.nan)
    rows[:, C_TICK] = np.rint(log.t / log.tick_s)
    rows[:, C_TIME] = log.t
    if wall_s is not None:
        rows[:, C_WALL] = wall_s
    for name in layout.names:
        i, b = log.index(name), layout.base(name)
        rows[:, b + R_X : b + R_TH + 1] = log.pose_measured[:, i, :]
        rows[:, b + R_M0 : b + R_M1 + 1] = log.measurement[:, i, :]
        rows[:, b + R_R0 : b + R_R1 + 1] = log.reference[:, i, :]
        rows[:, b + R_E0 : b + R_E1 + 1] = log.error[:, i, :]
        rows[:, b + R_Z0 : b + R_Z1 + 1] = log.z_hat[:, i, :]
        rows[:, b + R_V : b + R_W + 1] = log.command[:, i, :]
        rows[:, b + R_STATUS] = log.status[:, i]
        rows[:, b + R_SAT] = log.saturated[:, i]
    return rows


def event_tuple(e: "SafetyEvent") -> tuple[int, float, str, Optional[str], str]:
    """(tick, time_s as the event carries it [s, daemon clock], kind, robot, reason); the writer
    places it at its tick's control time k·h, never at ``time_s``."""
    return (e.tick, e.time_s, e.kind, e.robot, e.reason)


FaultSample = tuple[int, float, dict[str, int]]
"""(tick k, k·h [s], fault totals by flat key) of a sample that carried fault totals."""


def fault_sample(s: TelemetrySample) -> Optional[FaultSample]:
    """The sample's fault totals as plain data for the writer (None when it has none)."""
    if not s.faults:
        return None
    return (s.tick, s.time_s, {str(k): int(v) for k, v in s.faults.items()})
