"""Simulation at scale: the array plant against the scalar plant, the formation generators, a 100-robot chain."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

from labctl.build import build_plant
from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose
from labctl.errors import ConfigurationError
from labctl.formations import MAX_ALPHA_RAD, FormationRequest, generate_profile, layout, parents
from labctl.profile import parse_profile
from labctl.sim.experiment import simulate
from labctl.sim.plant import Plant, PlantConfig, SlipModel, SlopeRegion
from labctl.sim.plant_array import ARRAY_MIN_ROBOTS, ArrayPlant, make_plant

WHEELS = WheelGeometry(0.045, 0.25, 30.0)


def _formation(shape: str, n: int, rng: np.random.Generator) -> dict[str, tuple[Pose, WheelGeometry]]:
    """Robots of a chain or tree laid out by the generator, jittered (poses [m, rad])."""
    req = FormationRequest(shape, n, branching=int(rng.integers(1, 5)))  # type: ignore[arg-type]
    points = layout(req).points
    heading = float(rng.uniform(-math.pi, math.pi))
    c, s = math.cos(heading), math.sin(heading)
    jitter = rng.normal(0.0, 0.02, (n, 3))
    return {
        f"R{i}": (Pose(c * px - s * py + jitter[i, 0], s * px + c * py + jitter[i, 1], heading + jitter[i, 2]), WHEELS)
        for i, (px, py) in enumerate(points)
    }


@settings(max_examples=10, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([3, 4, 17, 120, 1000]),
    shape=st.sampled_from(["chain", "tree"]),
    delay=st.integers(0, 3),
    substeps=st.integers(1, 3),
    slip=st.booleans(),
    slope=st.booleans(),
)
def test_array_plant_agrees_with_the_scalar_plant(seed, n, shape, delay, substeps, slip, slope):
    rng = np.random.default_rng(seed)
    robots = _formation(shape, n, rng)
    config = PlantConfig(
        substeps=substeps,
        command_delay_ticks=delay,
        wheel_speed_scale=float(rng.uniform(0.8, 1.2)),
        slip=SlipModel(0.05, 0.03, 0.5, 6.0) if slip else SlipModel(),
        slopes=(SlopeRegion(-1.0, 0.5, -0.5, 1.0, edge_m=0.3, downhill_rad=0.7),) if slope else (),
        seed=seed,
    )
    scalar, array = Plant(config, robots), ArrayPlant(config, robots)
    ticks = 20 if n >= 1000 else 60
    worst = 0.0
    for _ in range(ticks):  # random commands, some beyond the wheel limit, some robots left out
        cmd = rng.uniform((-1.5, -12.0), (1.5, 12.0), (n, 2))
        commands = {name: (float(v), float(w)) for name, (v, w) in zip(scalar.names, cmd) if rng.random() > 0.05}
        for plant in (scalar, array):
            plant.apply(commands)
            plant.advance()
        (t_s, m_s), (t_a, m_a) = scalar.observe(), array.observe()
        for a, b in ((t_s, t_a), (m_s, m_a)):
            worst = max(worst, float(np.max(np.abs(np.array(list(a.values())) - np.array(list(b.values()))))))
        d_s, d_a = scalar.disturbances(), array.disturbances()
        worst = max(worst, float(np.max(np.abs(np.array(list(d_s.values())) - np.array(list(d_a.values()))))))
    assert worst <= 1e-12


def test_make_plant_picks_the_path_by_size_and_the_paper_keeps_the_scalar_plant():
    config = PlantConfig()
    small = {f"R{i}": (Pose(i, 0.0, 0.0), WHEELS) for i in range(ARRAY_MIN_ROBOTS - 1)}
    large = {f"R{i}": (Pose(i, 0.0, 0.0), WHEELS) for i in range(ARRAY_MIN_ROBOTS)}
    assert type(make_plant(config, small)) is Plant
    assert type(make_plant(config, large)) is ArrayPlant
    assert type(make_plant(config, small, vectorised=True)) is ArrayPlant
    from labctl.cli.common import resolve_profile

    assert type(build_plant(resolve_profile("paper-exp1-adrc"))) is Plant


def test_array_plant_refuses_two_commands_for_one_tick():
    plant = ArrayPlant(PlantConfig(), {"R1": (Pose(0.0, 0.0, 0.0), WHEELS)})
    plant.apply({"R1": (0.1, 0.0)})
    with pytest.raises(RuntimeError, match="twice"):
        plant.apply({"R1": (0.1, 0.0)})
    plant.advance()
    with pytest.raises(RuntimeError, match="apply first"):
        plant.advance()


def _min_pair_distance(points: np.ndarray) -> float:
    diff = points[:, None, :] - points[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    return float(dist.min())


@pytest.mark.parametrize("shape", ["chain", "tree", "grid"])
@pytest.mark.parametrize("n", [2, 3, 10, 57, 100, 500])
@pytest.mark.parametrize("path", ["circle", "lemniscate"])
def test_generated_profiles_are_valid_and_deterministic(shape, n, path):
    req = FormationRequest(shape, n, branching=3, path=path)  # type: ignore[arg-type]
    data = generate_profile(req)
    assert data == generate_profile(req)
    profile = parse_profile(data, "generated")  # the profile's own checks: view, singular set, d, geofence
    assert len(profile.robots) == n and profile.graph().root == "R0"
    spacing = req.spacing_m
    for robot in profile.robots[1:]:
        seg = robot.formation[0]
        assert abs(seg.alpha) <= MAX_ALPHA_RAD + 1e-9 and seg.d >= spacing - 1e-9
    poses = profile.initial_poses()
    centres = np.array([(p.x, p.y) for p in poses.values()])
    assert _min_pair_distance(centres) >= spacing - 1e-5  # every pair, not only leader and follower
    (x0, x1), (y0, y1) = profile.safety.geofence.x, profile.safety.geofence.y
    assert np.all((x0 < centres[:, 0]) & (centres[:, 0] < x1) & (y0 < centres[:, 1]) & (centres[:, 1] < y1))


def test_generator_shapes():
    assert parents("chain", 4) == [-1, 0, 1, 2]
    assert parents("tree", 7, branching=3) == [-1, 0, 0, 0, 1, 1, 1]
    assert parents("grid", 7, columns=3) == [-1, 0, 0, 0, 1, 2, 3]
    with pytest.raises(ConfigurationError, match="robots"):
        generate_profile(FormationRequest("chain", 1))
    with pytest.raises(ConfigurationError, match="shape"):
        generate_profile(FormationRequest("ring", 5))  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="--duration -5"):
        generate_profile(FormationRequest("chain", 5, duration_s=-5.0))


@pytest.mark.parametrize("req", [FormationRequest("chain", 2300), FormationRequest("tree", 5000, branching=1),
                                 FormationRequest("grid", 5000, spacing_m=10.0), FormationRequest("chain", 200, spacing_m=10.0)])
def test_a_formation_too_big_for_a_profile_names_the_options(req):
    """Sizes the options allow but no arena of ±1000 m holds: the message names --robots and
    --spacing and the arena needed, not the profile's internal geofence fields."""
    with pytest.raises(ConfigurationError, match=r"^--robots \d+ at --spacing .* need an arena of ±\d+ m") as caught:
        generate_profile(req)
    assert "geofence" not in str(caught.value)


def test_a_100_robot_chain_simulates_without_safety_stops():
    profile = parse_profile(generate_profile(FormationRequest("chain", 100, duration_s=2.0)))
    log = simulate(profile)
    assert log.meta["events"] == []
    assert log.pose_true.shape == (400, 100, 3)
    assert float(np.nanmax(np.abs(log.error[:, 1:, 0]))) < 0.1  # distance errors [m] stay well inside d = 0.3 m


def test_cli_profile_generate(tmp_path):
    out = tmp_path / "chain100.yaml"
    labctl = [sys.executable, "-m", "labctl"]
    proc = subprocess.run([*labctl, "profile", "generate", "chain", "--robots", "100", "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == yaml.safe_load(out.read_text())
    assert len(json.loads(proc.stdout)["robots"]) == 100
    proc = subprocess.run([*labctl, "profile", "generate", "tree", "--robots", "0"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--robots 0" in proc.stderr


def test_closed_loop_on_the_array_plant_matches_the_scalar_plant(monkeypatch):
    profile = parse_profile(generate_profile(FormationRequest("tree", 20, branching=3, duration_s=1.0, seed=4)))
    monkeypatch.setattr("labctl.sim.plant_array.ARRAY_MIN_ROBOTS", 1)
    array_log = simulate(profile)
    monkeypatch.setattr("labctl.sim.plant_array.ARRAY_MIN_ROBOTS", 10**6)
    scalar_log = simulate(profile)
    for key in ("pose_true", "pose_measured", "command", "disturbance"):
        np.testing.assert_allclose(getattr(array_log, key), getattr(scalar_log, key), rtol=0.0, atol=1e-12)


def test_sim_world_holds_commands_per_robot_on_the_array_plant(monkeypatch):
    from labctl.sim.world import SimWorld

    monkeypatch.setattr("labctl.sim.plant_array.ARRAY_MIN_ROBOTS", 1)
    world = SimWorld(parse_profile(generate_profile(FormationRequest("grid", 16, duration_s=1.0))))
    assert isinstance(world.plant, ArrayPlant)
    world.apply({"R3": (0.2, 0.5), "nobody": (1.0, 1.0)})
    world.apply({"R4": (0.1, 0.0)})
    world.frame(1)
    expected = np.zeros((16, 2))
    expected[3], expected[4] = (0.2, 0.5), (0.1, 0.0)
    np.testing.assert_array_equal(world._rows, expected)


class _ArrayCommands(dict):
    """Applied commands that also carry their arrays (as the array tick's views do)."""

    def __init__(self, names, v, w):
        super().__init__({n: (float(a), float(b)) for n, a, b in zip(names, v, w)})
        self.v, self.w = v, w


def test_array_plant_takes_whole_command_arrays():
    robots = {f"R{i}": (Pose(float(i), 0.0, 0.0), WHEELS) for i in range(5)}
    plant = ArrayPlant(PlantConfig(), robots)
    v, w = np.linspace(0.0, 0.4, 5), np.linspace(-1.0, 1.0, 5)
    np.testing.assert_array_equal(plant.command_rows(_ArrayCommands(plant.names, v, w)), np.stack((v, w), axis=1))
    assert plant.command_rows(_ArrayCommands(plant.names[::-1], v, w)) is None  # other order: per name
    assert plant.command_rows({"R1": (0.1, 0.0)}) is None
