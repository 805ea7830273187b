"""Profile validation: every user error is one clear message naming the field and value."""

from __future__ import annotations

import copy
import math
import subprocess
import sys

import pytest
import yaml

from labctl.errors import ProfileError
from labctl.profile import parse_profile
from tests.conftest import PROFILES, profile_dict


def _mutate(base: dict, path: list, value) -> dict:
    data = copy.deepcopy(base)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()

BAD = [
    ("unknown field", ["colour"], "blue", ["colour", "Extra inputs are not permitted"]),
    ("wrong type", ["duration_s"], "long", ["duration_s", "'long'"]),
    ("non-positive gain", ["leader_gains", "omega"], [40.0, -1.0], ["leader_gains.omega.1", "-1.0", "greater than 0"]),
    ("zero wbar", ["follower_gains", "wbar"], [0.0, 1.2], ["follower_gains.wbar.0", "greater than 0"]),
    ("non-positive tick", ["tick_s"], 0.0, ["tick_s", "greater than 0"]),
    ("negative tick", ["tick_s"], -0.005, ["tick_s", "-0.005"]),
    ("unknown controller", ["controller"], "lqr", ["controller", "'lqr'", "'adrc' or 'pi'"]),
    ("unknown trajectory", ["robots", 0, "trajectory", "kind"], "spiral", ["trajectory", "'spiral'"]),
    ("missing leader", ["robots", 1, "follows"], "R9", ["R2", "R9", "not a robot"]),
    ("duplicate name", ["robots", 2, "name"], "R2", ["duplicate", "R2"]),
    ("singular angle", ["robots", 1, "formation", 1, "alpha"], 2.5, ["robots[1] (R2).formation[1].alpha", "2.5", "field of view"]),
    ("near-singular", ["robots", 2, "formation", 0, "alpha"], math.acos(-0.1 / 0.25) - 0.03, ["formation[0].alpha"]),
    ("follower without formation", ["robots", 2, "formation"], _DELETE, ["R1", "formation"]),
]


@pytest.mark.parametrize("label,path,value,expected", BAD, ids=[b[0] for b in BAD])
def test_bad_profile_message_names_field_and_value(exp1_dict, label, path, value, expected):
    with pytest.raises(ProfileError) as info:
        parse_profile(_mutate(exp1_dict, path, value), "p.yaml")
    message = str(info.value)
    for fragment in expected:
        assert fragment in message, f"{label}: {fragment!r} not in {message!r}"


def test_cycle_is_refused(exp1_dict):
    data = _mutate(exp1_dict, ["robots", 0, "follows"], "R1")
    del data["robots"][0]["trajectory"]
    data["robots"][0]["formation"] = [{"d": 0.25, "alpha": 1.0}]
    with pytest.raises(ProfileError, match="exactly one leader"):
        parse_profile(data)
    # a cycle among followers while a leader exists
    data = copy.deepcopy(exp1_dict)
    data["robots"].append({"name": "R4", "follows": "R5", "formation": [{"d": 0.25, "alpha": 1.0}]})
    data["robots"].append({"name": "R5", "follows": "R4", "formation": [{"d": 0.25, "alpha": 1.0}]})
    with pytest.raises(ProfileError, match="cycle"):
        parse_profile(data)


def test_two_leaders_refused(exp1_dict):
    data = copy.deepcopy(exp1_dict)
    data["robots"][2] = {"name": "R1", "trajectory": {"kind": "circle"}}
    with pytest.raises(ProfileError, match=r"exactly one leader.*got 2"):
        parse_profile(data)


@pytest.mark.parametrize("name", sorted(p.stem for p in PROFILES.glob("*.yaml")))
def test_bundled_profiles_are_valid(name):
    profile = parse_profile(profile_dict(name), name)
    assert profile.tick_s == 0.005
    assert profile.graph().order == ["R3", "R2", "R1"]


def test_default_initial_placement_sits_on_the_set_point(exp1_dict):
    from labctl.core.kinematics import pair_measurement

    data = copy.deepcopy(exp1_dict)
    for robot in data["robots"]:
        robot.pop("initial_pose")
    profile = parse_profile(data)
    poses = profile.initial_poses()
    eta = pair_measurement(poses["R2"], poses["R3"], profile.geometry.front_point_l)
    assert eta.d == pytest.approx(0.25)
    assert eta.alpha == pytest.approx(math.pi / 2)


def test_cli_reports_bad_profile_with_exit_code_2_and_no_traceback(tmp_path, exp1_dict):
    bad = _mutate(exp1_dict, ["follower_gains", "zeta"], [4.0, 0.0])
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(bad))
    for command in (["sim", str(path)], ["check", str(path)], ["sim", str(tmp_path / "missing.yaml")]):
        proc = subprocess.run([sys.executable, "-m", "labctl", *command], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr + proc.stdout
        assert "error" in proc.stderr
    assert "follower_gains.zeta.1" in subprocess.run(
        [sys.executable, "-m", "labctl", "check", str(path)], capture_output=True, text=True, timeout=60
    ).stderr


def test_not_yaml_and_not_a_mapping(tmp_path):
    from labctl.profile import load_profile

    p = tmp_path / "x.yaml"
    p.write_text("robots: [unclosed")
    with pytest.raises(ProfileError, match="not valid YAML"):
        load_profile(p)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ProfileError, match="expected a mapping"):
        load_profile(p)
