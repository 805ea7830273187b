"""Figures of one or more runs in the style of the paper (Figs. 4–8 and 11–16).

``write_figures([("ADRC", log_a), ("PI", log_b)], out_dir)`` writes six PNGs. Several runs
share the same axes: a robot keeps its colour in every run and each run has its own line
style, so a comparison reads at a glance like the paper's (a)/(b) panels.

Only ``matplotlib.figure.Figure`` with an Agg canvas is used: no pyplot, no global figure
state, nothing left open. Rows without data (NaN, e.g. a robot out of view) leave gaps in
the lines; a robot with no data at all in a run is simply not drawn for that run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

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

# Robot colours in formation order (leader blue, first follower red, second green, as in the paper).
_COLOURS = (
    "tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple",
    "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray",
)
# Run line styles; "--" is kept for references.
_RUN_STYLES = ("-", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))
_REF_STYLE = dict(linestyle="--", linewidth=1.0, alpha=0.85)
_LINE_WIDTH = 1.3


def _default_front_point_l() -> float:
    from labctl.profile import RobotGeometrySpec

    return float(RobotGeometrySpec().front_point_l)


class _Style:
    """Colour per robot name (first-seen formation order over all runs), line style per run."""

    def __init__(self, runs: Sequence[tuple[str, RunLog]]) -> None:
        order: list[str] = []
        for _, log in runs:
            order.extend(n for n in log.names if n not in order)
        self.colour = {name: _COLOURS[i % len(_COLOURS)] for i, name in enumerate(order)}
        self.labels = [label for label, _ in runs]
        self.style = [_RUN_STYLES[i % len(_RUN_STYLES)] for i in range(len(runs))]

    @property
    def several(self) -> bool:
        return len(self.labels) > 1

    def title(self, what: str) -> str:
        return f"{what} — {' vs '.join(self.labels)}"

    def legend(self, ax, robots: Sequence[str], reference: str | None = None, ref_colour: str = "k") -> None:
        """Legend with one entry per robot (colour), per run (line style) and the reference."""
        handles = [Line2D([], [], color=self.colour[r], lw=2.0, label=r) for r in robots]
        if self.several:
            handles += [
                Line2D([], [], color="k", lw=_LINE_WIDTH, linestyle=s, label=lab)
                for lab, s in zip(self.labels, self.style)
            ]
        if reference is not None:
            handles.append(Line2D([], [], color=ref_colour, label=reference, **_REF_STYLE))
        if handles:
            ax.legend(handles=handles, fontsize="small", loc="best", framealpha=0.85)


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


def _finish_axes(ax, xlabel: str, ylabel: str, title: str | None = None) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize="medium")
    ax.grid(True, alpha=0.4)


def _new_figure(nrows: int, ncols: int, size: tuple[float, float], sharex: bool = True):
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    for ax in fig.axes:  # time axes are shared per column: label only the bottom row
        spec = ax.get_subplotspec()
        if spec is not None and not spec.is_last_row():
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


def _paths(runs, st: _Style, out: Path, front_point_l: float | None) -> Path:
    fig, axes = _new_figure(1, 1, (7.0, 6.5), sharex=False)
    ax = axes[0, 0]
    robots: list[str] = []
    ref_drawn = False
    for (label, log), ls in zip(runs, st.style):
        l = front_point_l if front_point_l is not None else log.meta.get("front_point_l", _default_front_point_l())
        chi = _front_points(log, float(l))
        for i, name in enumerate(log.names):
            xy = chi[:, i]
            ok = np.isfinite(xy).all(axis=1)
            if not ok.any():
                continue
            ax.plot(xy[:, 0], xy[:, 1], color=st.colour[name], linestyle=ls, lw=_LINE_WIDTH)
            first, last = xy[ok][0], xy[ok][-1]
            ax.plot(*first, marker="o", color=st.colour[name], ms=7, mfc="white", mew=1.8, linestyle="none")
            ax.plot(*last, marker="s", color=st.colour[name], ms=6, linestyle="none")
            if name not in robots:
                robots.append(name)
        for name in _leaders(log):
            ref = log.reference[:, log.index(name)]
            if _has_data(ref):
                ax.plot(ref[:, 0], ref[:, 1], color="k", **_REF_STYLE)
                ref_drawn = True
    ax.set_aspect("equal", adjustable="datalim")
    _finish_axes(ax, "x [m]", "y [m]")
    handles = [Line2D([], [], color=st.colour[r], lw=2.0, label=r) for r in robots]
    if st.several:
        handles += [Line2D([], [], color="k", lw=_LINE_WIDTH, linestyle=s, label=lab) for lab, s in zip(st.labels, st.style)]
    if ref_drawn:
        handles.append(Line2D([], [], color="k", label="leader reference χ*", **_REF_STYLE))
    handles += [
        Line2D([], [], color="k", marker="o", mfc="white", linestyle="none", label="start"),
        Line2D([], [], color="k", marker="s", linestyle="none", label="end"),
    ]
    ax.legend(handles=handles, fontsize="small", loc="best", framealpha=0.85)
    fig.suptitle(st.title("Front-point paths in the plane"))
    return _save(fig, out / "paths.png")


def _leader_tracking(runs, st: _Style, out: Path) -> Path:
    fig, axes = _new_figure(2, 2, (11.0, 7.0))
    robots: list[str] = []
    for (label, log), ls in zip(runs, st.style):
        for name in _leaders(log):
            i = log.index(name)
            c = st.colour[name]
            drawn = False
            for k, axis in enumerate("xy"):
                drawn |= _plot(axes[0, k], log.t, log.measurement[:, i, k], color=c, linestyle=ls, lw=_LINE_WIDTH)
                _plot(axes[0, k], log.t, log.reference[:, i, k], color="k", **_REF_STYLE)
                drawn |= _plot(axes[1, k], log.t, log.error[:, i, k], color=c, linestyle=ls, lw=_LINE_WIDTH)
            if drawn and name not in robots:
                robots.append(name)
    for k, axis in enumerate("xy"):
        _finish_axes(axes[0, k], "t [s]", f"χ_{axis} [m]", f"leader {axis} tracking")
        _finish_axes(axes[1, k], "t [s]", f"e_{axis} = χ_{axis} − χ*_{axis} [m]", f"leader {axis} position error")
        axes[1, k].axhline(0.0, color="k", lw=0.6)
        st.legend(axes[0, k], robots, reference=f"χ*_{axis}")
        st.legend(axes[1, k], robots)
    fig.suptitle(st.title("Leader trajectory tracking"))
    return _save(fig, out / "leader_tracking.png")


def _pair_labels(runs) -> dict[str, str]:
    labels: dict[str, str] = {}
    for _, log in runs:
        for n in _followers(log):
            labels.setdefault(n, pair_label(log, n))
    return labels


def _formation(runs, st: _Style, out: Path) -> Path:
    fig, axes = _new_figure(2, 1, (10.0, 7.0))
    labels = _pair_labels(runs)
    drawn: list[str] = []
    for (label, log), ls in zip(runs, st.style):
        for name in _followers(log):
            i = log.index(name)
            c = st.colour[name]
            ok = False
            for k in range(2):
                ok |= _plot(axes[k, 0], log.t, log.measurement[:, i, k], color=c, linestyle=ls, lw=_LINE_WIDTH)
                _plot(axes[k, 0], log.t, log.reference[:, i, k], color=c, **_REF_STYLE)
            if ok and name not in drawn:
                drawn.append(name)
    _finish_axes(axes[0, 0], "t [s]", "d [m]", "distance follower→leader (dashed: d*)")
    _finish_axes(axes[1, 0], "t [s]", "α [rad]", "formation angle follower→leader (dashed: α*)")
    for ax in axes[:, 0]:
        _pair_legend(ax, st, [labels[n] for n in drawn], drawn, reference="reference (d*, α*)")
    fig.suptitle(st.title("Distances and formation angles"))
    return _save(fig, out / "formation.png")


def _pair_legend(ax, st: _Style, texts: Sequence[str], names: Sequence[str], reference: str | None = None) -> None:
    handles = [Line2D([], [], color=st.colour[n], lw=2.0, label=txt) for n, txt in zip(names, texts)]
    if st.several:
        handles += [Line2D([], [], color="k", lw=_LINE_WIDTH, linestyle=s, label=lab) for lab, s in zip(st.labels, st.style)]
    if reference is not None and handles:
        handles.append(Line2D([], [], color="0.4", label=reference, **_REF_STYLE))
    if handles:
        ax.legend(handles=handles, fontsize="small", loc="best", framealpha=0.85)


def _formation_errors(runs, st: _Style, out: Path) -> Path:
    fig, axes = _new_figure(2, 1, (10.0, 7.0))
    labels = _pair_labels(runs)
    drawn: list[str] = []
    for (label, log), ls in zip(runs, st.style):
        for name in _followers(log):
            i = log.index(name)
            ok = False
            for k in range(2):
                ok |= _plot(axes[k, 0], log.t, log.error[:, i, k], color=st.colour[name], linestyle=ls, lw=_LINE_WIDTH)
            if ok and name not in drawn:
                drawn.append(name)
    _finish_axes(axes[0, 0], "t [s]", "e_d = d − d* [m]", "distance error")
    _finish_axes(axes[1, 0], "t [s]", "e_α = α − α* [rad]", "formation angle error")
    for ax in axes[:, 0]:
        ax.axhline(0.0, color="k", lw=0.6)
        _pair_legend(ax, st, [labels[n] for n in drawn], drawn)
    fig.suptitle(st.title("Distance and formation angle errors"))
    return _save(fig, out / "formation_errors.png")


def _control_inputs(runs, st: _Style, out: Path) -> Path:
    fig, axes = _new_figure(2, 1, (10.0, 7.0))
    drawn: list[str] = []
    for (label, log), ls in zip(runs, st.style):
        for i, name in enumerate(log.names):
            ok = False
            for k in range(2):
                ok |= _plot(axes[k, 0], log.t, log.command[:, i, k], color=st.colour[name], linestyle=ls, lw=_LINE_WIDTH)
            if ok and name not in drawn:
                drawn.append(name)
    _finish_axes(axes[0, 0], "t [s]", "v [m/s]", "longitudinal velocity (applied)")
    _finish_axes(axes[1, 0], "t [s]", "ω [rad/s]", "angular velocity (applied)")
    for ax in axes[:, 0]:
        st.legend(ax, drawn)
    fig.suptitle(st.title("Control inputs"))
    return _save(fig, out / "control_inputs.png")


def _disturbance_estimates(runs, st: _Style, out: Path) -> Path:
    """Left column: leader channels x, y [m/s]; right column: follower channels d [m/s], α [rad/s]."""
    fig, axes = _new_figure(2, 2, (12.0, 7.0))
    labels = _pair_labels(runs)
    leaders: list[str] = []
    followers: list[str] = []
    for (label, log), ls in zip(runs, st.style):
        lead = set(_leaders(log))
        for i, name in enumerate(log.names):
            col = 0 if name in lead else 1
            ok = False
            for k in range(2):
                ok |= _plot(axes[k, col], log.t, log.z_hat[:, i, k], color=st.colour[name], linestyle=ls, lw=_LINE_WIDTH)
            bucket = leaders if col == 0 else followers
            if ok and name not in bucket:
                bucket.append(name)
    _finish_axes(axes[0, 0], "t [s]", "ẑ_x [m/s]", "leader, x channel")
    _finish_axes(axes[1, 0], "t [s]", "ẑ_y [m/s]", "leader, y channel")
    _finish_axes(axes[0, 1], "t [s]", "ẑ_d [m/s]", "followers, distance channel")
    _finish_axes(axes[1, 1], "t [s]", "ẑ_α [rad/s]", "followers, angle channel")
    for k in range(2):
        axes[k, 0].axhline(0.0, color="k", lw=0.6)
        axes[k, 1].axhline(0.0, color="k", lw=0.6)
        st.legend(axes[k, 0], leaders)
        _pair_legend(axes[k, 1], st, [labels[n] for n in followers], followers)
    fig.suptitle(st.title("Total disturbance estimates ẑ"))
    return _save(fig, out / "disturbance_estimates.png")


def write_figures(
    runs: Sequence[tuple[str, RunLog]], out_dir: Path, *, front_point_l: float | None = None
) -> list[Path]:
    """Write the six figures of ``runs`` (label, log) into ``out_dir``; returns their paths.

    ``front_point_l`` [m] places the plotted front point χ ahead of each robot's true position
    in ``paths.png``; by default ``log.meta["front_point_l"]`` or the profile default.
    """
    runs = list(runs)
    if not runs:
        raise ValueError("write_figures needs at least one (label, RunLog) run")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    st = _Style(runs)
    with np.errstate(invalid="ignore"):
        return [
            _paths(runs, st, out, front_point_l),
            _leader_tracking(runs, st, out),
            _formation(runs, st, out),
            _formation_errors(runs, st, out),
            _control_inputs(runs, st, out),
            _disturbance_estimates(runs, st, out),
        ]
