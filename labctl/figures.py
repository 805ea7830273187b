"""Figures of one or more runs in the style of the paper (Figs. 4–8 and 11–16).

``write_figures([("ADRC", log_a), ("PI", log_b)], out_dir)`` writes six PNGs. Each run has
its own column of panels, as the paper's (a)/(b) figures, rows sharing their y axis so the
runs compare at a glance. Each controller has a fixed colour family (ADRC blues, PI oranges)
and each run a line style; within a panel the robots are shades of the run's colour
(leader darkest), named in the panel's legend. For PI the "disturbance" channel holds the
integral term K_I∫e dt, and is labelled so. With ``profiles``, the sloped regions of each
run's simulated plant are drawn on its path panel.

Only ``matplotlib.figure.Figure`` with an Agg canvas is used: no pyplot, no global figure
state, nothing left open. Rows without data (NaN, e.g. a robot out of view) leave gaps in
the lines; a robot with no data at all in a run is simply not drawn for that run.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from labctl.runlog import RunLog

DPI = 130
FIGURE_NAMES = (
    "paths.png",
    "leader_tracking.png",
    "formation.png",
    "formation_errors.png",
    "control_inputs.png",
    "disturbance_estimates.png",
)

CONTROLLER_COLOURS = {"adrc": "Blues", "pi": "Oranges"}
"""Colour family (a matplotlib colormap) of each controller, the same in every figure."""
_SPARE_COLOURS = ("Greens", "Purples", "Reds", "Greys")
CONTROLLER_NAMES = {"adrc": "ADRC", "pi": "PI"}
_RUN_STYLES = ("-", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))
_REF_STYLE = dict(linestyle="--", linewidth=1.0, alpha=0.85)
_LINE_WIDTH = 1.3
_COLUMN_IN = 6.0  # width of one run's column [in]
_MAX_WIDTH_IN = 19.0
_SLOPE_COLOUR = "tab:brown"


def _default_front_point_l() -> float:
    from labctl.profile import RobotGeometrySpec

    return float(RobotGeometrySpec().front_point_l)


@dataclass(frozen=True)
class _Run:
    """One run as drawn: its column title, colours per robot, line style and plant slopes."""

    label: str
    log: RunLog
    controller: str
    colour: dict[str, tuple]
    key_colour: tuple
    style: object
    slopes: tuple

    @property
    def title(self) -> str:
        return self.label if self.controller.lower() in self.label.lower() else f"{self.controller}: {self.label}"

    @property
    def is_pi(self) -> bool:
        return self.log.controller == "pi"


def _prepare(runs: Sequence[tuple[str, RunLog]], profiles: Sequence | None) -> list[_Run]:
    spare = iter(_SPARE_COLOURS * (len(runs) + 1))
    families: dict[str, str] = dict(CONTROLLER_COLOURS)
    out = []
    for i, (label, log) in enumerate(runs):
        family = families.setdefault(log.controller, next(spare))
        cmap = colormaps[family]
        shades = [0.85] if len(log.names) == 1 else np.linspace(0.95, 0.5, len(log.names))
        profile = profiles[i] if profiles is not None and i < len(profiles) else None
        slopes = tuple(profile.plant.slopes) if profile is not None else ()
        out.append(_Run(
            label, log, CONTROLLER_NAMES.get(log.controller, log.controller.upper()),
            {name: tuple(cmap(float(v))) for name, v in zip(log.names, shades)}, tuple(cmap(0.8)),
            _RUN_STYLES[i % len(_RUN_STYLES)], slopes,
        ))
    return out


def _leaders(log: RunLog) -> list[str]:
    return [n for n in log.names if log.leader_of.get(n) is None]


def _followers(log: RunLog) -> list[str]:
    return [n for n in log.names if log.leader_of.get(n) is not None]


def pair_label(log: RunLog, follower: str) -> str:
    """``"R1→R2"``: follower → its leader."""
    return f"{follower}→{log.leader_of[follower]}"


def _has_data(y: np.ndarray) -> bool:
    return bool(np.isfinite(y).any())


def _plot(ax, t: np.ndarray, y: np.ndarray, **kw) -> bool:
    """Line of y(t) unless y has no finite sample; NaNs leave gaps. Returns whether drawn."""
    if not _has_data(y):
        return False
    ax.plot(t, y, **kw)
    return True


def _line(run: _Run, name: str) -> dict:
    return dict(color=run.colour[name], linestyle=run.style, lw=_LINE_WIDTH)


def _finish_axes(ax, xlabel: str, ylabel: str, title: str | None = None) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize="medium")
    ax.grid(True, alpha=0.4)


def _grid(runs: list[_Run], nrows: int, row_in: float, what: str):
    """Figure with one column per run (a subfigure titled in the run's colour); a row's panels
    share their y axis across the runs, a column's panels their time axis."""
    ncols = len(runs)
    fig = Figure(figsize=(min(_COLUMN_IN * ncols + 0.5, _MAX_WIDTH_IN), row_in * nrows + 1.2), layout="constrained")
    FigureCanvasAgg(fig)
    columns = fig.subfigures(1, ncols, squeeze=False)[0]
    axes = np.empty((nrows, ncols), dtype=object)
    for j, (sub, run) in enumerate(zip(columns, runs)):
        axes[:, j] = sub.subplots(nrows, 1, sharex=True, squeeze=False)[:, 0]
        sub.suptitle(run.title, color=run.key_colour, fontweight="bold")
        for r in range(nrows):
            if j:
                axes[r, j].sharey(axes[r, 0])
    fig.suptitle(what, fontsize="x-large")
    _controller_legend(fig, runs)
    return fig, axes


def _controller_legend(fig: Figure, runs: list[_Run]) -> None:
    """Figure legend: one entry per run, in its controller's colour and its line style."""
    if len(runs) < 2:
        return
    handles = [Line2D([], [], color=r.key_colour, lw=2.2, linestyle=r.style, label=r.title) for r in runs]
    fig.legend(handles=handles, loc="outside lower center", ncols=len(runs), fontsize="small")


def _legend(ax, run: _Run, names: Sequence[str], texts: Sequence[str] | None = None, reference: str | None = None) -> None:
    """Panel legend: the run's robots (their shade, the run's style) and the reference."""
    handles = [Line2D([], [], label=txt, **{**_line(run, n), "lw": 2.0}) for n, txt in zip(names, texts or names)]
    if reference is not None and handles:
        handles.append(Line2D([], [], color="0.3", label=reference, **_REF_STYLE))
    if handles:
        ax.legend(handles=handles, fontsize="small", loc="best", framealpha=0.85)


def _save(fig: Figure, path: Path) -> Path:
    for ax in fig.axes:  # time axes are shared per column: label only the bottom row
        spec = ax.get_subplotspec()
        if spec is not None and not spec.is_last_row() and ax.get_xlabel() == "t [s]":
            ax.set_xlabel("")
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        fig.clear()
    return path


def _front_points(log: RunLog, l: float) -> np.ndarray:
    """χ = (x + l cos θ, y + l sin θ) of every robot [tick, robot, 2] from the true poses."""
    p = log.pose_true
    return np.stack([p[..., 0] + l * np.cos(p[..., 2]), p[..., 1] + l * np.sin(p[..., 2])], axis=-1)


def _draw_slopes(ax, slopes) -> list:
    """Shaded rectangle per sloped region, its angle written in it and an arrow downhill."""
    handles = []
    for s in slopes:
        (x0, x1), (y0, y1) = s.x, s.y
        label = f"sloped floor {s.angle_deg:g}° (simulated)"
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=_SLOPE_COLOUR, edgecolor=_SLOPE_COLOUR,
                               alpha=0.16, lw=1.0, hatch="//", label=label, gid="slope", zorder=0))
        ax.text(x0 + 0.02 * (x1 - x0), y1 - 0.02 * (y1 - y0), f"{s.angle_deg:g}° slope", ha="left", va="top",
                fontsize="small", color=_SLOPE_COLOUR, zorder=1)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        r = 0.25 * min(x1 - x0, y1 - y0)
        a = np.deg2rad(s.downhill_deg)
        ax.annotate("", xy=(cx + r * np.cos(a), cy + r * np.sin(a)), xytext=(cx, cy),
                    arrowprops=dict(arrowstyle="->", color=_SLOPE_COLOUR, lw=1.2), zorder=1)
        if not handles:
            handles.append(Patch(facecolor=_SLOPE_COLOUR, alpha=0.3, hatch="//", label=f"{label}; arrow: downhill"))
    return handles


def _paths(runs: list[_Run], front_point_l: float | None) -> Figure:
    fig, axes = _grid(runs, 1, 4.7, "Front-point paths in the plane")
    for j, run in enumerate(runs):
        ax, log = axes[0, j], run.log
        l = front_point_l if front_point_l is not None else log.meta.get("front_point_l", _default_front_point_l())
        chi = _front_points(log, float(l))
        extra = _draw_slopes(ax, run.slopes)
        robots = []
        for i, name in enumerate(log.names):
            xy = chi[:, i]
            ok = np.isfinite(xy).all(axis=1)
            if not ok.any():
                continue
            ax.plot(xy[:, 0], xy[:, 1], **_line(run, name))
            first, last = xy[ok][0], xy[ok][-1]
            ax.plot(*first, marker="o", color=run.colour[name], ms=7, mfc="white", mew=1.8, linestyle="none")
            ax.plot(*last, marker="s", color=run.colour[name], ms=6, linestyle="none")
            robots.append(name)
        ref_drawn = False
        for name in _leaders(log):
            ref = log.reference[:, log.index(name)]
            if _has_data(ref):
                ax.plot(ref[:, 0], ref[:, 1], color="k", **_REF_STYLE)
                ref_drawn = True
        ax.set_aspect("equal", adjustable="box")
        _finish_axes(ax, "x [m]", "y [m]")
        handles = [Line2D([], [], label=r, **{**_line(run, r), "lw": 2.0}) for r in robots]
        if ref_drawn:
            handles.append(Line2D([], [], color="k", label="leader reference χ*", **_REF_STYLE))
        handles += extra + [
            Line2D([], [], color="k", marker="o", mfc="white", linestyle="none", label="start"),
            Line2D([], [], color="k", marker="s", linestyle="none", label="end"),
        ]
        ax.legend(handles=handles, fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.1), ncols=3)
    return fig


def _leader_tracking(runs: list[_Run]) -> Figure:
    fig, axes = _grid(runs, 4, 2.2, "Leader trajectory tracking")
    for j, run in enumerate(runs):
        log, drawn = run.log, []
        for name in _leaders(log):
            i, ok = log.index(name), False
            for k in range(2):
                ok |= _plot(axes[k, j], log.t, log.measurement[:, i, k], **_line(run, name))
                _plot(axes[k, j], log.t, log.reference[:, i, k], color="k", **_REF_STYLE)
                ok |= _plot(axes[2 + k, j], log.t, log.error[:, i, k], **_line(run, name))
            if ok:
                drawn.append(name)
        for k, axis in enumerate("xy"):
            _finish_axes(axes[k, j], "t [s]", f"χ_{axis} [m]", f"leader {axis} tracking")
            _finish_axes(axes[2 + k, j], "t [s]", f"e_{axis} = χ_{axis} − χ*_{axis} [m]", f"leader {axis} position error")
            axes[2 + k, j].axhline(0.0, color="k", lw=0.6)
            _legend(axes[k, j], run, drawn, reference=f"χ*_{axis}")
            _legend(axes[2 + k, j], run, drawn)
    return fig


def _followers_figure(runs: list[_Run], what: str, series: str, rows: Sequence[tuple[str, str]], zero: bool) -> Figure:
    """Two rows (distance, angle channel) of each follower's ``series`` (a RunLog array)."""
    fig, axes = _grid(runs, 2, 3.0, what)
    for j, run in enumerate(runs):
        log, drawn = run.log, []
        for name in _followers(log):
            i, ok = log.index(name), False
            for k in range(2):
                ok |= _plot(axes[k, j], log.t, getattr(log, series)[:, i, k], **_line(run, name))
                if series == "measurement":
                    _plot(axes[k, j], log.t, log.reference[:, i, k], color=run.colour[name], **_REF_STYLE)
            if ok:
                drawn.append(name)
        for k, (ylabel, title) in enumerate(rows):
            _finish_axes(axes[k, j], "t [s]", ylabel, title)
            if zero:
                axes[k, j].axhline(0.0, color="k", lw=0.6)
            ref = "reference (d*, α*)" if series == "measurement" else None
            _legend(axes[k, j], run, drawn, [pair_label(log, n) for n in drawn], reference=ref)
    return fig


def _control_inputs(runs: list[_Run]) -> Figure:
    fig, axes = _grid(runs, 2, 3.0, "Control inputs")
    for j, run in enumerate(runs):
        log, drawn = run.log, []
        for i, name in enumerate(log.names):
            ok = False
            for k in range(2):
                ok |= _plot(axes[k, j], log.t, log.command[:, i, k], **_line(run, name))
            if ok:
                drawn.append(name)
        _finish_axes(axes[0, j], "t [s]", "v [m/s]", "longitudinal velocity (applied)")
        _finish_axes(axes[1, j], "t [s]", "ω [rad/s]", "angular velocity (applied)")
        for k in range(2):
            _legend(axes[k, j], run, drawn)
    return fig


_CHANNELS = (("x", "m/s", "leader, x channel"), ("y", "m/s", "leader, y channel"),
             ("d", "m/s", "followers, distance channel"), ("α", "rad/s", "followers, angle channel"))


def _disturbance_estimates(runs: list[_Run]) -> Figure:
    """Rows: leader channels x, y [m/s], follower channels d [m/s], α [rad/s]. ADRC columns show
    the GPIO's total-disturbance estimate ẑ; PI columns the integral term K_I∫e dt in its place."""
    kinds = sorted({"PI integral terms K_I∫e dt" if r.is_pi else "Total disturbance estimates ẑ" for r in runs}, reverse=True)
    fig, axes = _grid(runs, 4, 2.2, " and ".join(kinds))
    for j, run in enumerate(runs):
        log = run.log
        lead = set(_leaders(log))
        drawn: dict[bool, list[str]] = {True: [], False: []}
        for i, name in enumerate(log.names):
            row0 = 0 if name in lead else 2
            ok = False
            for k in range(2):
                ok |= _plot(axes[row0 + k, j], log.t, log.z_hat[:, i, k], **_line(run, name))
            if ok:
                drawn[name in lead].append(name)
        for row, (ch, unit, title) in enumerate(_CHANNELS):
            quantity = f"K_I∫e_{ch} dt" if run.is_pi else f"ẑ_{ch}"
            kind = "PI integral term" if run.is_pi else "disturbance estimate"
            _finish_axes(axes[row, j], "t [s]", f"{quantity} [{unit}]", f"{title}: {kind}")
            axes[row, j].axhline(0.0, color="k", lw=0.6)
            names = drawn[row < 2]
            _legend(axes[row, j], run, names, names if row < 2 else [pair_label(log, n) for n in names])
    return fig


def build_figures(
    runs: Sequence[tuple[str, RunLog]], *, front_point_l: float | None = None, profiles: Sequence | None = None
) -> dict[str, Figure]:
    """The six figures of ``runs`` (label, log) by file name, not yet saved (see :func:`write_figures`)."""
    runs = list(runs)
    if not runs:
        raise ValueError("write_figures needs at least one (label, RunLog) run")
    prepared = _prepare(runs, profiles)
    with np.errstate(invalid="ignore"):
        figs = [
            _paths(prepared, front_point_l),
            _leader_tracking(prepared),
            _followers_figure(prepared, "Distances and formation angles", "measurement",
                              [("d [m]", "distance follower→leader (dashed: d*)"),
                               ("α [rad]", "formation angle follower→leader (dashed: α*)")], zero=False),
            _followers_figure(prepared, "Distance and formation angle errors", "error",
                              [("e_d = d − d* [m]", "distance error"), ("e_α = α − α* [rad]", "formation angle error")],
                              zero=True),
            _control_inputs(prepared),
            _disturbance_estimates(prepared),
        ]
    return dict(zip(FIGURE_NAMES, figs))


def write_figures(
    runs: Sequence[tuple[str, RunLog]], out_dir: Path, *, front_point_l: float | None = None,
    profiles: Sequence | None = None,
) -> list[Path]:
    """Write the six figures of ``runs`` (label, log) into ``out_dir``; returns their paths.

    ``front_point_l`` [m] places the plotted front point χ ahead of each robot's true position
    in ``paths.png``; by default ``log.meta["front_point_l"]`` or the profile default.
    ``profiles`` (one per run, or None): their plants' sloped regions are drawn on the paths.
    """
    figs = build_figures(runs, front_point_l=front_point_l, profiles=profiles)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with np.errstate(invalid="ignore"):
        return [_save(fig, out / name) for name, fig in figs.items()]
