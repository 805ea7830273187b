"""The default Rerun blueprint of a run: the arena zoomed to where the run happens, the safety
events under it, and on the right an overview of every robot (errors with their settling
bands, ẑ per channel, commands, timing and faults) beside one tab per robot, so the layout
stays readable with 10+ robots.

Every time-series view shows a trailing window (``window_s`` before the time cursor, on each
time line): what a view draws stays bounded however long the run, so a live viewer keeps up
(drawing all history made it fall further behind the longer it ran)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from labctl.telemetry.rerun.layout import RunLayout
from labctl.telemetry.rerun.series import SERIES, SeriesGroup, series_groups

if TYPE_CHECKING:
    import rerun.blueprint as rrb

WINDOW_S = 15.0
"""Trailing window [s] of the time-series views (the time panel still holds the whole run)."""


def time_ranges(layout: RunLayout, window_s: float = WINDOW_S) -> list["rrb.VisibleTimeRange"]:
    """``window_s`` [s] before the cursor up to it on ``control_time``, ``wall_time`` and ``tick``."""
    import rerun.blueprint as rrb

    cursor = rrb.TimeRangeBoundary.cursor_relative
    ticks = max(int(round(window_s / layout.tick_s)), 1)
    return [rrb.VisibleTimeRange("control_time", start=cursor(seconds=-window_s), end=cursor()),
            rrb.VisibleTimeRange("wall_time", start=cursor(seconds=-window_s), end=cursor()),
            rrb.VisibleTimeRange("tick", start=cursor(seq=-ticks), end=cursor())]


def make_blueprint(layout: RunLayout, window_s: float = WINDOW_S) -> "rrb.Blueprint":
    """Arena (from above, bounded by :meth:`RunLayout.arena_bounds`) over the safety events on
    the left; tabs on the right: "All robots" (one view per quantity) and one per robot."""
    import rerun as rr
    import rerun.blueprint as rrb

    ranges = time_ranges(layout, window_s)
    groups = series_groups(layout)
    total = sum(len(g.labels) for g in groups)

    def ts(title: str, path: str, overrides: dict | None = None, legend: bool = True) -> "rrb.TimeSeriesView":
        return rrb.TimeSeriesView(name=title, origin="/", contents=[f"+ /{path}"],
                                  plot_legend=rrb.PlotLegend(corner="RightBottom", visible=legend),
                                  time_ranges=ranges, overrides=overrides)

    def group_view(g: SeriesGroup, robot: str | None = None) -> "rrb.TimeSeriesView":
        """The group's instances of ``series`` (only ``robot``'s lines and the bands if given);
        no legend (it would list every instance): the lines take the robots' arena colours,
        references a lighter tone, bands grey."""
        mask = rr.SeriesLines.from_fields(visible_series=g.visible(total, robot))
        return ts(g.title if robot is None else f"{robot}: {g.title}", SERIES, {f"/{SERIES}": mask}, legend=False)

    def robot_tab(name: str) -> "rrb.Grid":
        views = [group_view(g, name) for g in groups if name in g.robots]
        return rrb.Grid(*views, grid_columns=3, name=name)

    x_range, y_range = layout.arena_bounds()
    arena = rrb.Spatial2DView(name="Arena (top view) [m]", origin="/arena",
                              visual_bounds=rrb.VisualBounds2D(x_range=list(x_range), y_range=list(y_range)))
    overview = rrb.Grid(*(group_view(g) for g in groups), ts("faults", "faults"), grid_columns=3, name="All robots")
    right = rrb.Tabs(overview, *(robot_tab(n) for n in layout.names), active_tab=0, name="Time series")
    lower = rrb.Tabs(
        rrb.TextLogView(name="Safety events", origin="/events"),
        rrb.GraphView(name="Formation", origin="/formation_graph"),
        rrb.TextDocumentView(name="Run", origin="/run"),
        active_tab=0,
    )
    left = rrb.Vertical(arena, lower, row_shares=[3, 1])
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.TimePanel(timeline="control_time", state="collapsed"),
        rrb.SelectionPanel(state="hidden"),
        rrb.BlueprintPanel(state="hidden"),
    )
