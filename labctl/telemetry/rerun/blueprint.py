"""The default Rerun blueprint of a run: the arena zoomed to where the run happens, the safety
events under it, and on the right an overview of every robot (errors with their settling
bands, ẑ per channel, commands, timing and faults) beside one tab per robot, so the layout
stays readable with 10+ robots."""

from __future__ import annotations

from typing import TYPE_CHECKING

from labctl.telemetry.rerun.layout import RunLayout

if TYPE_CHECKING:
    import rerun.blueprint as rrb


def make_blueprint(layout: RunLayout) -> "rrb.Blueprint":
    """Arena (from above, bounded by :meth:`RunLayout.arena_bounds`) over the safety events on
    the left; tabs on the right: "all robots" (a grid of the run's time series) and one per robot."""
    import rerun.blueprint as rrb

    names = layout.names
    followers = [n for n in names if layout.leader_of[n] is not None]
    root = layout.root

    def ts(title: str, paths: list[str]) -> "rrb.TimeSeriesView":
        return rrb.TimeSeriesView(name=title, origin="/", contents=[f"+ /{p}" for p in paths] or ["- /**"],
                                  plot_legend=rrb.PlotLegend(corner="RightBottom"))

    x_range, y_range = layout.arena_bounds()
    arena = rrb.Spatial2DView(name="Arena (top view) [m]", origin="/arena",
                              visual_bounds=rrb.VisualBounds2D(x_range=list(x_range), y_range=list(y_range)))
    channel_1 = [f"estimates/{root}/z_x"] + [f"estimates/{n}/z_d" for n in followers]
    channel_2 = [f"estimates/{root}/z_y"] + [f"estimates/{n}/z_alpha" for n in followers]
    overview = rrb.Grid(
        ts("position / distance errors [m] (± bands)",
           [f"errors/{root}/e_x", f"errors/{root}/e_y"] + [f"errors/{n}/e_d" for n in followers]
           + ["bands/position", "bands/distance"]),
        ts("angle errors α − α* [rad] (± band)", [f"errors/{n}/e_alpha" for n in followers] + ["bands/angle"]),
        ts("d vs d* [m]", [f"formation/{n}/{c}" for n in followers for c in ("d", "d_ref")]),
        ts("ẑ channel 1 (leader x, followers d)", channel_1),
        ts("ẑ channel 2 (leader y, followers α)", channel_2),
        ts("α vs α* [rad]", [f"formation/{n}/{c}" for n in followers for c in ("alpha", "alpha_ref")]),
        ts("v [m/s]", [f"commands/{n}/v" for n in names]),
        ts("ω [rad/s]", [f"commands/{n}/omega" for n in names]),
        ts(f"{root}: χ vs χ* [m]", [f"tracking/{root}/**"]),
        ts("tick timing [ms] / drops", ["timing/**"]),
        ts("faults", ["faults/**"]),
        grid_columns=3,
        name="All robots",
    )
    per_robot = [_robot_tab(rrb, ts, layout, n) for n in names]
    right = rrb.Tabs(overview, *per_robot, active_tab=0, name="Time series")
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


def _robot_tab(rrb, ts, layout: RunLayout, name: str) -> "rrb.Grid":
    """One robot's series: what it tracks vs its reference, its errors (with bands), ẑ, commands."""
    if name == layout.root:
        views = [ts(f"{name}: χ vs χ* [m]", [f"tracking/{name}/**"]),
                 ts(f"{name}: errors [m] (± band)", [f"errors/{name}/**", "bands/position"]),
                 ts(f"{name}: ẑ (x, y)", [f"estimates/{name}/**"])]
    else:
        views = [ts(f"{name}: d vs d* [m]", [f"formation/{name}/d", f"formation/{name}/d_ref"]),
                 ts(f"{name}: α vs α* [rad]", [f"formation/{name}/alpha", f"formation/{name}/alpha_ref"]),
                 ts(f"{name}: e_d [m] (± band)", [f"errors/{name}/e_d", "bands/distance"]),
                 ts(f"{name}: e_α [rad] (± band)", [f"errors/{name}/e_alpha", "bands/angle"]),
                 ts(f"{name}: ẑ (d, α)", [f"estimates/{name}/**"])]
    views.append(ts(f"{name}: v [m/s], ω [rad/s]", [f"commands/{name}/**"]))
    return rrb.Grid(*views, grid_columns=3, name=name)
