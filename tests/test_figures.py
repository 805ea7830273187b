"""Figures of simulated runs: every PNG is written, is a real PNG, and no figure is left open."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest

from labctl.figures import FIGURE_NAMES, pair_label, write_figures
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
