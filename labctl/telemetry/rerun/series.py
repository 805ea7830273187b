"""The scalar series of a run grouped into a few multi-instance entities (pure).

One entity per quantity across robots — ``errors/distance`` holds every follower's d − d* and
the ± band as instances 0…k−1 — so a flush is one chunk per quantity whatever the robot count
(a chunk per series per flush made a live viewer fall behind). A view plots a whole entity;
a robot's own tab hides the other robots' instances (``visible_series``).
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


@dataclass(frozen=True)
class SeriesEntity:
    """One entity of Scalars, instance i = series i: ``column[i]`` of a row times ``scale[i]``,
    or the constant ``scale[i]`` where ``column[i]`` is −1 (a band)."""

    path: str
    title: str
    quantities: tuple[str, ...]
    robots: tuple[Optional[str], ...]
    labels: tuple[str, ...]
    columns: tuple[int, ...]
    scale: tuple[float, ...]
    colors: tuple[Rgb, ...]
    widths: tuple[float, ...]

    def values(self, rows: np.ndarray) -> np.ndarray:
        """n × k values of ``rows`` (n × layout.width)."""
        cols = np.asarray(self.columns)
        scale = np.asarray(self.scale, dtype=float)
        out = np.empty((len(rows), len(cols)))
        data = cols >= 0
        out[:, data] = rows[:, cols[data]] * scale[data]
        out[:, ~data] = scale[~data]
        return out

    def visible_for(self, robot: str) -> list[bool]:
        """Which instances a robot's own tab shows: its series and the bands."""
        return [r is None or r == robot for r in self.robots]


def _shade(c: Rgb) -> Rgb:
    """A lighter tone of a robot's colour for its reference lines (d*, α*, χ*)."""
    return tuple(int(0.55 * v + 0.45 * 255) for v in c)  # type: ignore[return-value]


class _Builder:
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

    def build(self) -> Optional[SeriesEntity]:
        if not any(robot is not None for _, robot, *_ in self.items) and not self.path.startswith("timing"):
            return None
        q, r, lab, col, sc, colr, w = (tuple(x) for x in zip(*self.items))
        return SeriesEntity(self.path, self.title, q, r, lab, col, sc, colr, w)  # type: ignore[arg-type]


def scalar_entities(layout: RunLayout) -> tuple[SeriesEntity, ...]:
    """The run's scalar entities in view order (bands from :attr:`RunLayout.bands`)."""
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
    built = (b.build() for b in (position, distance, angle, d_vs, a_vs, ch1, ch2, v, w, tracking, timing))
    return tuple(e for e in built if e is not None)


def series_index(entities: tuple[SeriesEntity, ...]) -> dict[tuple[Optional[str], str], tuple[str, int]]:
    """(robot, quantity) → (entity path, instance), e.g. ``("R2", "e_d") → ("errors/distance", 0)``;
    robot None for timing and the bands."""
    out: dict[tuple[Optional[str], str], tuple[str, int]] = {}
    for e in entities:
        for i, (robot, q) in enumerate(zip(e.robots, e.quantities)):
            out.setdefault((robot, q), (e.path, i))
    return out
