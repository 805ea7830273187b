"""Figures of simulated runs: every PNG is written, is a real PNG, and no figure is left open;
one column per run with a colour per controller, PI's integral labelled as such, slopes drawn,
metric windows clipped to the run (inspected on the matplotlib Figure objects, not pixels)."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import json

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.patches import Rectangle
from typer.testing import CliRunner

import labctl.figures as figures
from labctl.cli import app
from labctl.figures import CONTROLLER_COLOURS, FIGURE_NAMES, build_figures, pair_label, write_figures
from labctl.metrics import clip_windows, compute_metrics
from labctl.profile import parse_profile
from labctl.runlog import STATUS_CODES, RunLog
from labctl.sim.experiment import simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FORMATION = [{"from_s": 0.0, "d": 0.25, "alpha": 1.5707963267948966}, {"from_s": 1.5, "d": 0.25, "alpha": 0.7853981633974483}]


def short_profile(controller: str) -> dict:
    return {
        "name": f"figures-{controller}",
        "duration_s": 3.0,
        "controller": controller,
        "robots": [
            {"name": "R3", "trajectory": {"kind": "circle", "radius": 0.5, "period_s": 30}},
            {"name": "R2", "follows": "R3", "formation": FORMATION},
            {"name": "R1", "follows": "R2", "formation": FORMATION},
        ],
    }


@pytest.fixture(scope="module")
def logs() -> dict[str, RunLog]:
    return {c: simulate(parse_profile(short_profile(c))) for c in ("adrc", "pi")}


def with_gaps(log: RunLog) -> RunLog:
    """A copy where R1 has no data for the first second and R2 none at the end (NaN rows)."""
    arrays = {k: np.array(getattr(log, k), copy=True) for k in RunLog.ARRAYS}
    for name, rows in (("R1", log.t < 1.0), ("R2", log.t > 2.5)):
        i = log.index(name)
        for key in ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance"):
            arrays[key][rows, i] = np.nan
        arrays["pose_true"][rows, i] = np.nan
        arrays["status"][rows, i] = STATUS_CODES["no_data"]
    return dataclasses.replace(log, **arrays)


def without_robot_data(log: RunLog, name: str) -> RunLog:
    """A copy where ``name`` never has data (all rows NaN)."""
    arrays = {k: np.array(getattr(log, k), copy=True) for k in RunLog.ARRAYS}
    i = log.index(name)
    for key in ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance", "pose_true"):
        arrays[key][:, i] = np.nan
    return dataclasses.replace(log, **arrays)


def assert_pngs(paths: list[Path], out_dir: Path) -> None:
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for path in paths:
        assert path.parent == out_dir
        assert path.is_file(), path
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC, path
        assert data[12:16] == b"IHDR"
        width, height = struct.unpack(">II", data[16:24])
        assert 500 <= width <= 3000 and 400 <= height <= 3000, (path, width, height)
        assert 15_000 < len(data) < 5_000_000, (path, len(data))


def assert_no_open_figures() -> None:
    import matplotlib.pyplot as plt

    assert plt.get_fignums() == []


def test_single_run(logs, tmp_path):
    out = tmp_path / "single"
    paths = write_figures([("ADRC", logs["adrc"])], out)
    assert_pngs(paths, out)
    assert_no_open_figures()


def test_comparison_with_missing_data(logs, tmp_path):
    runs = [("ADRC", with_gaps(logs["adrc"])), ("PI", without_robot_data(logs["pi"], "R1"))]
    with np.errstate(all="raise"):
        paths = write_figures(runs, tmp_path)
    assert_pngs(paths, tmp_path)
    assert_no_open_figures()


def test_pair_label_is_follower_to_leader(logs):
    log = logs["adrc"]
    assert pair_label(log, "R1") == "R1→R2"
    assert pair_label(log, "R2") == "R2→R3"


def test_no_runs_is_an_error(tmp_path):
    with pytest.raises(ValueError):
        write_figures([], tmp_path)


ROWS = {"paths.png": 1, "leader_tracking.png": 4, "formation.png": 2, "formation_errors.png": 2,
        "control_inputs.png": 2, "disturbance_estimates.png": 4}
NEUTRAL = {to_rgba(c)[:3] for c in ("k", "0.3")}


def column_of(fig, ax) -> int:
    return list(fig.subfigs).index(ax.get_figure(root=False))


def robot_line_colours(fig, col: int) -> set[tuple]:
    """Colours of the data lines of one run's column (references and zero lines left out)."""
    out = set()
    for ax in fig.axes:
        if column_of(fig, ax) != col:
            continue
        for line in ax.get_lines():
            rgb = to_rgba(line.get_color())[:3]
            if rgb not in NEUTRAL and line.get_linestyle() != "--" and len(line.get_xdata()) > 1:
                out.add(rgb)
    return out


@pytest.fixture(scope="module")
def comparison(logs):
    figs = build_figures([("ADRC", logs["adrc"]), ("PI", logs["pi"])])
    yield figs
    for fig in figs.values():
        fig.clear()


def test_one_column_per_controller_in_its_own_colours(comparison):
    assert list(comparison) == list(FIGURE_NAMES)
    for name, fig in comparison.items():
        assert len(fig.subfigs) == 2, name
        assert len(fig.axes) == 2 * ROWS[name], name
        assert [column_of(fig, ax) for ax in fig.axes].count(0) == ROWS[name]
        adrc, pi = robot_line_colours(fig, 0), robot_line_colours(fig, 1)
        assert adrc and pi, name
        assert not adrc & pi, f"{name}: ADRC and PI share a line colour"
        titles = [sub._suptitle.get_text() for sub in fig.subfigs]
        assert titles == ["ADRC", "PI"], (name, titles)
        assert to_rgba(fig.subfigs[0]._suptitle.get_color()) != to_rgba(fig.subfigs[1]._suptitle.get_color())
        legend = fig.legends[0]
        assert [t.get_text() for t in legend.get_texts()] == ["ADRC", "PI"], name
        for ax in fig.axes:
            assert ax.get_legend() is not None, (name, ax.get_title())


def test_controller_colour_is_fixed_by_controller_not_position(logs):
    """PI first still draws PI in its oranges: the colour belongs to the controller."""
    figs = build_figures([("PI", logs["pi"]), ("ADRC", logs["adrc"])])
    ours = build_figures([("ADRC", logs["adrc"])])
    try:
        flipped = robot_line_colours(figs["control_inputs.png"], 1)
        assert flipped == robot_line_colours(ours["control_inputs.png"], 0)
        assert CONTROLLER_COLOURS["adrc"] != CONTROLLER_COLOURS["pi"]
    finally:
        for fig in [*figs.values(), *ours.values()]:
            fig.clear()


def test_pi_integral_term_is_not_called_a_disturbance_estimate(comparison):
    fig = comparison["disturbance_estimates.png"]
    for ax in fig.axes:
        text = ax.get_ylabel() + " " + ax.get_title()
        if column_of(fig, ax) == 1:
            assert "PI integral term" in ax.get_title() and "K_I∫e" in ax.get_ylabel(), text
            assert "ẑ" not in text and "estimate" not in text, text
        else:
            assert "ẑ" in ax.get_ylabel() and "disturbance estimate" in ax.get_title(), text
    assert "PI integral terms" in fig._suptitle.get_text()


def slope_patches(ax) -> list[Rectangle]:
    return [p for p in ax.patches if isinstance(p, Rectangle) and p.get_gid() == "slope"]


def test_sim_cli_figures_for_exp2(tmp_path, monkeypatch):
    """``labctl sim paper-exp2-adrc paper-exp2-pi --duration 3 --figures``, in-process."""
    captured = {}

    def keep(fig, path):
        captured[path.name] = fig
        fig.savefig(path, dpi=40)
        return path

    monkeypatch.setattr(figures, "_save", keep)
    result = CliRunner().invoke(app, ["sim", "paper-exp2-adrc", "paper-exp2-pi", "--duration", "3", "--figures",
                                      "--out", str(tmp_path), "-q", "--no-record"])
    assert result.exit_code == 0, result.output
    assert sorted(captured) == sorted(FIGURE_NAMES)
    try:
        paths = captured["paths.png"]
        assert [sub._suptitle.get_text() for sub in paths.subfigs] == ["paper-exp2-adrc", "paper-exp2-pi"]
        for ax in paths.axes:
            (patch,) = slope_patches(ax)
            assert patch.get_bbox().bounds == pytest.approx((0.15, -0.45, 1.25, 0.9))
            labels = [t.get_text() for t in ax.get_legend().get_texts()]
            assert any(lab.startswith("sloped floor 10°") for lab in labels), labels
            assert any("10° slope" in t.get_text() for t in ax.texts)
        assert not robot_line_colours(captured["formation_errors.png"], 0) & robot_line_colours(captured["formation_errors.png"], 1)
        # metric windows of the 3 s run: [0, 30] shown as 0–3 s, [5, 15] and [20, 30] left out
        assert "RMS 0–3 s" in result.output and "0–30" not in result.output and "5–15" not in result.output
        summaries = sorted(tmp_path.glob("*-paper-exp2-adrc*/summary.json"))
        rms = json.loads(summaries[0].read_text())["robots"][0]["signals"][0]["rms"]
        assert list(rms) == ["0-3s"]
        assert (tmp_path / "comparison-paper-exp2-adrc-vs-paper-exp2-pi" / "paths.png").is_file()
    finally:
        for fig in captured.values():
            fig.clear()


def test_no_slopes_no_patch(logs):
    figs = build_figures([("ADRC", logs["adrc"])])
    try:
        assert all(not slope_patches(ax) for ax in figs["paths.png"].axes)
    finally:
        for fig in figs.values():
            fig.clear()


def test_windows_clipped_to_the_run():
    h = 0.005
    assert clip_windows([(0.0, 30.0), (5.0, 15.0), (20.0, 30.0)], 10.0, h) == [(0.0, 10.0), (5.0, 10.0)]
    assert clip_windows([(0.0, 30.0), (20.0, 30.0)], 30.0, h) == [(0.0, 30.0), (20.0, 30.0)]
    assert clip_windows([(10.0, 12.0)], 10.0, h) == []


def test_metrics_keys_describe_the_run(logs):
    log = logs["adrc"]  # 3 s
    metrics = compute_metrics(log, [(0.0, 30.0), (1.0, 2.0), (5.0, 15.0)], 0.01, 0.01, 0.05, {"R2": [0.0, 1.5, 20.0]})
    for rm in metrics:
        for sig in rm.signals:
            assert list(sig.rms) == ["0-3s", "1-2s"] and list(sig.max_abs) == ["0-3s", "1-2s"]
    follower = next(rm for rm in metrics if rm.robot == "R2")
    assert list(follower.signals[0].settling_s) == ["from 0s", "from 1.5s"]
