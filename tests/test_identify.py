"""labctl identify: plants recovered from simulated sessions, the CLI's plant section, bad sessions."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose
from labctl.identification import IdentificationError, Wheels, identify, prepare
from labctl.identification.model import body_travel, tick_travel, wheel_targets
from labctl.profile import PlantSpec, load_profile, parse_profile
from labctl.session.format import new_session_dir
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from labctl.sim.plant import Plant, PlantConfig
from tests.conftest import profile_dict

NO_SLIP = {"longitudinal": 0.0, "lateral": 0.0, "variation": 0.0, "period_s": 6.0}
PAPER_SLIP = {"longitudinal": 0.05, "lateral": 0.03, "variation": 0.5, "period_s": 6.0}
STRONG_SLIP = {"longitudinal": 0.10, "lateral": -0.05, "variation": 0.3, "period_s": 4.0}


def case_profile(tau, delay, scale, slip, duration=12.0, seed=1):
    data = profile_dict("paper-exp1-adrc")
    data.update(duration_s=duration, seed=seed, name="ident-case")
    data["plant"].update(motor_time_constant_s=tau, command_delay_ticks=delay, wheel_speed_scale=scale, slip=slip)
    return parse_profile(data)


def wheels_of(profile):
    g = profile.geometry
    return Wheels(g.wheel_radius, g.wheel_base, g.wheel_speed_max, profile.tick_s, profile.plant.substeps)


def record_session(profile, root):
    folder = new_session_dir(root, profile.name)
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, None, recorder)
    recorder.finalize(exit_code=0, reason="simulation completed")
    return folder


def labctl(*args):
    return subprocess.run([sys.executable, "-m", "labctl", *map(str, args)], capture_output=True, text=True, timeout=120, check=False)


def test_model_travel_matches_the_simulator_plant():
    """The array model moves one robot exactly as labctl.sim.plant does (no slip, no noise)."""
    geom = WheelGeometry(0.045, 0.25, 30.0)
    wheels = Wheels(0.045, 0.25, 30.0, 0.005, 2)
    rng = np.random.default_rng(3)
    command = np.stack([0.1 + 0.05 * rng.standard_normal(300), 0.5 * rng.standard_normal(300)], axis=1)[:, None, :]
    command[:20, 0, 0] = 2.0  # saturating wheels
    plant = Plant(PlantConfig(motor_time_constant_s=0.013, command_delay_ticks=2, wheel_speed_scale=1.07,
                              position_noise_m=0.0, heading_noise_rad=0.0), {"a": (Pose(0.0, 0.0, 0.0), geom)})
    heading = [0.0]
    for v, w in command[:, 0]:
        plant.apply({"a": (v, w)})
        plant.advance()
        heading.append(plant.true_poses()["a"].theta)
    _, turn = body_travel(tick_travel(wheel_targets(command, wheels, 1.07), 0.013, 2, wheels), wheels)
    np.testing.assert_allclose(np.cumsum(turn[:, 0]), heading[1:], atol=1e-12)


@pytest.mark.parametrize("tau, delay, scale, slip", [
    (0.01, 0, 1.1, NO_SLIP),
    (0.04, 3, 0.9, PAPER_SLIP),
    (0.02, 1, 1.0, STRONG_SLIP),
])
def test_known_plants_are_recovered_within_10_percent(tau, delay, scale, slip):
    profile = case_profile(tau, delay, scale, slip)
    log = simulate(profile)
    result = identify(prepare(log.command, log.pose_measured, wheels_of(profile)), replicates=40)
    est = result.estimates
    assert est["command_delay_ticks"].value == delay
    assert est["motor_time_constant_s"].value == pytest.approx(tau, rel=0.1)
    assert est["wheel_speed_scale"].value == pytest.approx(scale, rel=0.01)
    assert est["position_noise_m"].value == pytest.approx(0.0005, rel=0.1)
    assert est["heading_noise_rad"].value == pytest.approx(0.002, rel=0.1)
    for key in ("longitudinal", "lateral"):
        assert est[f"slip.{key}"].value == pytest.approx(slip[key], abs=max(0.1 * abs(slip[key]), 0.005))
    for e in est.values():
        assert e.low <= e.value <= e.high or not e.identifiable, e
    if slip["variation"] and slip["period_s"] < 5:
        assert est["slip.variation"].identifiable and est["slip.variation"].value == pytest.approx(slip["variation"], rel=0.1)
        assert est["slip.period_s"].value == pytest.approx(slip["period_s"], rel=0.1)
    if not slip["longitudinal"]:
        assert not est["slip.variation"].identifiable and est["slip.variation"].value == 0.0


def test_cli_writes_a_plant_section_and_profile_that_sim_loads(tmp_path):
    folder = record_session(case_profile(0.03, 2, 0.95, STRONG_SLIP, duration=10.0), tmp_path)
    out, prof = folder / "identified-plant.yaml", tmp_path / "identified.yaml"
    proc = labctl("identify", folder, "--profile-out", prof, "--replicates", 30, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["plant_file"] == str(out) and doc["robots"] == ["R3", "R2", "R1"]
    names = [e["name"] for e in doc["estimates"]]
    assert names[:3] == ["motor_time_constant_s", "command_delay_ticks", "wheel_speed_scale"]
    assert "95 % CI" in proc.stderr and "motor_time_constant_s" in proc.stderr
    plant = PlantSpec.model_validate(yaml.safe_load(out.read_text())["plant"])
    assert plant.command_delay_ticks == 2
    assert plant.motor_time_constant_s == pytest.approx(0.03, rel=0.1)
    assert plant.wheel_speed_scale == pytest.approx(0.95, rel=0.01)
    profile = load_profile(prof)
    assert profile.plant == plant and profile.name.endswith("-identified")


def test_bad_sessions_exit_2_naming_what_is_wrong(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, expected in ((tmp_path / "missing", "no such session folder"), (empty, "not a labctl session")):
        proc = labctl("identify", path)
        assert proc.returncode == 2 and expected in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    short = record_session(case_profile(0.02, 1, 1.0, NO_SLIP, duration=3.0), tmp_path)
    proc = labctl("identify", short)
    assert proc.returncode == 2 and "expected a run of at least" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    (short / "log.mcap").write_bytes(b"")
    proc = labctl("identify", short)
    assert proc.returncode == 2 and "log.mcap" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_a_run_without_motion_is_refused():
    wheels = Wheels(0.045, 0.25, 30.0, 0.005, 2)
    n = 2400
    pose = np.zeros((n, 1, 3)) + 1e-4 * np.random.default_rng(0).standard_normal((n, 1, 3))
    with pytest.raises(IdentificationError, match="where a robot moves"):
        identify(prepare(np.zeros((n, 1, 2)), pose, wheels), replicates=20)


def test_a_delay_at_the_searched_limit_is_refused():
    profile = case_profile(0.02, 3, 1.0, NO_SLIP, duration=8.0)
    log = simulate(profile)
    with pytest.raises(IdentificationError, match="--max-delay"):
        identify(prepare(log.command, log.pose_measured, wheels_of(profile)), max_delay=1, replicates=20)


def test_an_unwritable_output_is_refused_before_identifying(tmp_path):
    proc = labctl("identify", tmp_path, "--profile-out", tmp_path / "no-such-folder" / "p.yaml")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "--profile-out" in proc.stderr and "cannot write into" in proc.stderr
