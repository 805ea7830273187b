"""The default Rerun blueprint of a run: arena, time series (with the fault totals), events."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from labctl.telemetry.rerun.layout import RunLayout

if TYPE_CHECKING:
    import rerun.blueprint as rrb


def make_blueprint(layout: RunLayout) -> "rrb.Blueprint":
    """Arena from above on the left (big), time series on the right (the last one: fault totals by
    cause), events and graph below."""
    import rerun.blueprint as rrb

    names = layout.names
    followers = [n for n in names if layout.leader_of[n] is not None]
    root = layout.root

    def ts(title: str, paths: list[str]) -> "rrb.TimeSeriesView":
        return rrb.TimeSeriesView(name=title, origin="/", contents=[f"+ /{p}" for p in paths] or ["- /**"],
                                  plot_legend=rrb.PlotLegend(corner="RightBottom"))

    arena_kwargs: dict[str, Any] = {}
    if layout.geofence is not None:
        (x0, x1), (y0, y1) = layout.geofence
        arena_kwargs["visual_bounds"] = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1])
    arena = rrb.Spatial2DView(name="Arena (top view) [m]", origin="/arena", **arena_kwargs)
    series = rrb.Grid(
        ts("d vs d* [m]", [f"formation/{n}/{c}" for n in followers for c in ("d", "d_ref")]),
        ts("α vs α* [rad]", [f"formation/{n}/{c}" for n in followers for c in ("alpha", "alpha_ref")]),
        ts(f"{root}: χ vs χ* [m]", [f"tracking/{root}/**"]),
        ts("errors [m]", [f"errors/{root}/e_x", f"errors/{root}/e_y"] + [f"errors/{n}/e_d" for n in followers]),
        ts("angle errors α − α* [rad]", [f"errors/{n}/e_alpha" for n in followers]),
        ts("disturbance estimates ẑ", ["estimates/**"]),
        ts("v [m/s]", [f"commands/{n}/v" for n in names]),
        ts("ω [rad/s]", [f"commands/{n}/omega" for n in names]),
        ts("tick timing [ms] / drops", ["timing/**"]),
        ts("faults", ["faults/**"]),
        grid_columns=3,
        name="Time series",
    )
    lower = rrb.Tabs(
        rrb.TextLogView(name="Safety events", origin="/events"),
        rrb.GraphView(name="Formation", origin="/formation_graph"),
        rrb.TextDocumentView(name="Run", origin="/run"),
    )
    left = rrb.Vertical(arena, lower, row_shares=[3, 1])
    return rrb.Blueprint(
        rrb.Horizontal(left, series, column_shares=[2, 3]),
        rrb.TimePanel(timeline="control_time"),
        collapse_panels=True,
    )

