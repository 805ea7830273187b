"""The scalar series of a run: every series is an instance of one entity, :data:`SERIES` (pure).

A live web viewer takes in a few chunks per drawn frame, whatever their size (under software
rendering: ~5 chunks/s at 1 frame/s), and a flush is one chunk per entity: so all scalars go
out as one chunk per flush, whatever the robot count. The series come in groups — a view
each: ``errors/distance`` is every follower's d − d* and the ± band — and a view shows its
group's instances only (``visible_series``); a robot's own tab shows only its lines. A
sample that is not finite is a NaN: a gap in its line.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from labctl.telemetry.rerun.layout import (
    C_COMP,
    C_DROPS,
    C_LATE,
    R_E0,
    R_E1,
    R_M0,
    R_M1,
    R_R0,
    R_R1,
    R_V,
    R_W,
    R_Z0,
    R_Z1,
    RunLayout,
)

Rgb = tuple[int, int, int]
BAND_COLOR: Rgb = (150, 150, 150)
TIMING_COLORS: tuple[Rgb, ...] = ((31, 119, 180), (255, 127, 14), (214, 39, 40))


SERIES = "series"
"""The entity that holds every scalar series of a run, one instance each."""


@dataclass(frozen=True)
class SeriesGroup:
    """The series of one view, instances ``first`` … ``first + k − 1`` of :data:`SERIES`:
    series i is ``column[i]`` of a row times ``scale[i]``, or the constant ``scale[i]``
    where ``column[i]`` is −1 (a band)."""

    name: str
    title: str
    first: int
    quantities: tuple[str, ...]
    robots: tuple[Optional[str], ...]
    labels: tuple[str, ...]
    columns: tuple[int, ...]
    scale: tuple[float, ...]
    colors: tuple[Rgb, ...]
    widths: tuple[float, ...]

    def visible(self, total: int, robot: Optional[str] = None) -> list[bool]:
        """The ``visible_series`` mask over all ``total`` instances of :data:`SERIES` that shows
        this group (only ``robot``'s lines and the bands when a robot is given)."""
        mask = [False] * total
        for i, r in enumerate(self.robots):
            mask[self.first + i] = robot is None or r is None or r == robot
        return mask


def _shade(c: Rgb) -> Rgb:
    """A lighter tone of a robot's colour for its reference lines (d*, α*, χ*)."""
    return tuple(int(0.55 * v + 0.45 * 255) for v in c)  # type: ignore[return-value]


class _Builder:
    """Collects a group's series: (quantity, robot, label, column, scale, colour, width)."""

    def __init__(self, path: str, title: str) -> None:
        self.path, self.title = path, title
        self.items: list[tuple[str, Optional[str], str, int, float, Rgb, float]] = []

    def robot(self, layout: RunLayout, name: str, quantity: str, label: str, offset: int,
              reference: bool = False) -> None:
        c = layout.color(name)
        self.items.append((quantity, name, f"{name} {label}", layout.base(name) + offset, 1.0,
                           _shade(c) if reference else c, 1.0 if reference else 1.5))

    def band(self, value: float, label: str) -> None:
        for sign, mark in ((1.0, "+"), (-1.0, "−")):
            self.items.append((f"{mark}band", None, f"{mark}{label}", -1, sign * value, BAND_COLOR, 0.75))

    def build(self, first: int) -> Optional[SeriesGroup]:
        if not any(robot is not None for _, robot, *_ in self.items) and self.path != "timing":
            return None
        q, r, lab, col, sc, colr, w = (tuple(x) for x in zip(*self.items))
        return SeriesGroup(self.path, self.title, first, q, r, lab, col, sc, colr, w)  # type: ignore[arg-type]


def series_groups(layout: RunLayout) -> tuple[SeriesGroup, ...]:
    """The run's series in view order (bands from :attr:`RunLayout.bands`)."""
    root = layout.root
    followers = [n for n in layout.names if layout.leader_of[n] is not None]
    pos_band, dist_band, angle_band = layout.bands

    tracking = _Builder(f"tracking/{root}", f"{root}: χ vs χ* [m]")
    for q, label, off, ref in (("chi_x", "χx", R_M0, False), ("chi_x_ref", "χx*", R_R0, True),
                               ("chi_y", "χy", R_M1, False), ("chi_y_ref", "χy*", R_R1, True)):
        tracking.robot(layout, root, q, label, off, ref)
    position = _Builder("errors/position", f"{root}: position errors χ − χ* [m] (± band)")
    position.robot(layout, root, "e_x", "ex", R_E0)
    position.robot(layout, root, "e_y", "ey", R_E1)
    position.band(pos_band, "position band")
    distance = _Builder("errors/distance", "distance errors d − d* [m] (± band)")
    angle = _Builder("errors/angle", "angle errors α − α* [rad] (± band)")
    d_vs = _Builder("formation/distance", "d vs d* [m]")
    a_vs = _Builder("formation/angle", "α vs α* [rad]")
    for n in followers:
        distance.robot(layout, n, "e_d", "ed", R_E0)
        angle.robot(layout, n, "e_alpha", "eα", R_E1)
        d_vs.robot(layout, n, "d", "d", R_M0)
        d_vs.robot(layout, n, "d_ref", "d*", R_R0, True)
        a_vs.robot(layout, n, "alpha", "α", R_M1)
        a_vs.robot(layout, n, "alpha_ref", "α*", R_R1, True)
    distance.band(dist_band, "distance band")
    angle.band(angle_band, "angle band")
    ch1 = _Builder("estimates/channel_1", "ẑ channel 1 (leader x, followers d)")
    ch2 = _Builder("estimates/channel_2", "ẑ channel 2 (leader y, followers α)")
    v = _Builder("commands/v", "v [m/s]")
    w = _Builder("commands/omega", "ω [rad/s]")
    for n in layout.names:
        leader = n == root
        ch1.robot(layout, n, "z_x" if leader else "z_d", "ẑx" if leader else "ẑd", R_Z0)
        ch2.robot(layout, n, "z_y" if leader else "z_alpha", "ẑy" if leader else "ẑα", R_Z1)
        v.robot(layout, n, "v", "v", R_V)
        w.robot(layout, n, "omega", "ω", R_W)
    timing = _Builder("timing", "tick timing [ms] / drops")
    for (q, label, col, sc), c in zip((("lateness_ms", "tick lateness [ms]", C_LATE, 1e3),
                                       ("compute_ms", "tick compute [ms]", C_COMP, 1e3),
                                       ("telemetry_drops", "telemetry drops", C_DROPS, 1.0)), TIMING_COLORS):
        timing.items.append((q, None, label, col, sc, c, 1.0))
    groups: list[SeriesGroup] = []
    first = 0
    for b in (position, distance, angle, d_vs, a_vs, ch1, ch2, v, w, tracking, timing):
        g = b.build(first)
        if g is not None:
            groups.append(g)
            first += len(g.labels)
    return tuple(groups)


def series_values(groups: tuple[SeriesGroup, ...], rows: np.ndarray) -> np.ndarray:
    """n × (all instances) values of ``rows`` (n × layout.width); NaN where not finite."""
    cols = np.array([c for g in groups for c in g.columns], dtype=int)
    scale = np.array([c for g in groups for c in g.scale], dtype=float)
    out = np.empty((len(rows), len(cols)))
    data = cols >= 0
    out[:, data] = rows[:, cols[data]] * scale[data]
    out[:, ~data] = scale[~data]
    return out


def series_index(groups: tuple[SeriesGroup, ...]) -> dict[tuple[Optional[str], str], tuple[str, int]]:
    """(robot, quantity) → (group name, instance of :data:`SERIES`), e.g. ``("R2", "e_d") →
    ("errors/distance", 4)``; robot None for timing and the bands (first group holding it)."""
    out: dict[tuple[Optional[str], str], tuple[str, int]] = {}
    for g in groups:
        for i, (robot, q) in enumerate(zip(g.robots, g.quantities)):
            out.setdefault((robot, q), (g.name, g.first + i))
    return out
