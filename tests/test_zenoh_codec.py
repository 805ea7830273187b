"""Zenoh drivers without a network: payload codecs, CDR bytes, options, plugin registration."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labctl.errors import ProfileError
from labctl.runtime.registry import POSE_SOURCES, ROBOT_LINKS, DriverPlugin, load, validate_options
from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.options import ZenohLinkOptions


def test_cdr_twist_bytes_exact():
    payload = codec.encode_twist((1.0, 0.0, 0.0), (0.0, 0.0, -0.5))
    expected = bytes.fromhex(
        "00010000"  # encapsulation: CDR_LE, options 0
        "000000000000f03f"  # linear.x = 1.0
        "0000000000000000"  # linear.y
        "0000000000000000"  # linear.z
        "0000000000000000"  # angular.x
        "0000000000000000"  # angular.y
        "000000000000e0bf"  # angular.z = -0.5
    )
    assert payload == expected
    assert len(payload) == 52
    assert codec.decode_twist(payload) == ((1.0, 0.0, 0.0), (0.0, 0.0, -0.5))


def test_cdr_twist_rejects_wrong_length_and_header():
    with pytest.raises(codec.PayloadError):
        codec.decode_twist(b"\x00\x01\x00\x00" + b"\x00" * 40)
    with pytest.raises(codec.PayloadError):
        codec.decode_twist(b"\x00\x00\x00\x00" + b"\x00" * 48)  # CDR_BE header


def test_command_round_trip_and_key_layout():
    payload = codec.encode_command(7, 3, 12.5, 0.2, -0.1, 4.2, 4.7, False)
    assert json.loads(payload) == {
        "seq": 7,
        "tick": 3,
        "t": 12.5,
        "v": 0.2,
        "omega": -0.1,
        "wheel_right": 4.2,
        "wheel_left": 4.7,
        "stop": False,
    }
    assert codec.decode_command(payload) == codec.Command(7, 3, 12.5, 0.2, -0.1, 4.2, 4.7, False)
    assert codec.robot_key("lab", "R1", "cmd") == "labctl/lab/robot/R1/cmd"
    assert codec.pose_key("lab", "R1") == "labctl/lab/pose/R1"
    assert codec.estop_key("lab2") == "labctl/lab2/estop"
    assert codec.cmd_vel_key("/robot1/") == "robot1/cmd_vel"


def test_non_finite_command_goes_out_as_a_stop():
    decoded = codec.decode_command(codec.encode_command(1, 0, 0.0, math.nan, 0.0, 0.0, 0.0, False))
    assert decoded.stop and decoded.v == 0.0


@pytest.mark.parametrize(
    "payload, cause",
    [
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2, 3]", "not a JSON object"),
        (b'{"frame": 1, "x": "a", "y": 0, "theta": 0}', "bad field 'x'"),
        (b'{"frame": 1, "y": 0, "theta": 0}', "missing field 'x'"),
        (b'{"frame": 1, "x": NaN, "y": 0, "theta": 0}', "non-finite pose"),
        (b'{"frame": 1, "x": 0, "y": Infinity, "theta": 0}', "non-finite pose"),
        (b'{"frame": 1.5, "x": 0, "y": 0, "theta": 0}', "bad field 'frame'"),
        (b'{"frame": 1, "x": true, "y": 0, "theta": 0}', "bad field 'x'"),
        (b'{"frame": 9223372036854775808, "x": 0, "y": 0, "theta": 0}', "field 'frame' out of range"),  # 2**63: int64 overflows
    ],
)
def test_bad_pose_payloads_name_their_cause(payload, cause):
    with pytest.raises(codec.PayloadError) as info:
        codec.decode_pose(payload)
    assert info.value.cause == cause


@settings(deadline=None)
@given(st.binary(max_size=200))
def test_decoders_raise_only_payload_errors_on_arbitrary_bytes(data):
    for decode in (codec.decode_pose, codec.decode_command, codec.decode_status, codec.decode_estop):
        try:
            decode(data)
        except codec.PayloadError:
            pass


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.dictionaries(
        st.sampled_from(["frame", "capture_time", "x", "y", "theta", "seq", "stop", "active"]),
        st.one_of(
            st.none(),
            st.booleans(),
            st.integers(),
            st.floats(),
            st.text(max_size=5),
            st.lists(st.integers(), max_size=3),
        ),
        max_size=8,
    )
)
def test_decoders_raise_only_payload_errors_on_arbitrary_objects(obj):
    data = json.dumps(obj).encode()
    for decode in (codec.decode_pose, codec.decode_command, codec.decode_status, codec.decode_estop):
        try:
            decode(data)
        except codec.PayloadError:
            pass


def test_package_import_does_not_import_zenoh():
    code = "import sys, labctl.drivers.zenoh_bus as z; assert 'zenoh' not in sys.modules; print(z.ROBOT_LINK.summary)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_plugins_are_registered_and_validate_options():
    assert isinstance(load(POSE_SOURCES, "zenoh"), DriverPlugin)
    assert isinstance(load(ROBOT_LINKS, "zenoh"), DriverPlugin)
    _, options = validate_options(
        ROBOT_LINKS,
        "drivers.default_link",
        {"driver": "zenoh", "listen": ["tcp/127.0.0.1:7447"], "ros2_cmd_vel_namespace": "/robot1/"},
    )
    assert isinstance(options, ZenohLinkOptions)
    assert options.listen == ("tcp/127.0.0.1:7447",) and options.ros2_cmd_vel_namespace == "robot1"
    assert options.liveliness_required and options.lab == "lab"


@pytest.mark.parametrize(
    "raw, field",
    [
        ({"driver": "zenoh", "listne": []}, "listne"),
        ({"driver": "zenoh", "listen": ["127.0.0.1:7447"]}, "listen"),
        ({"driver": "zenoh", "mode": "broker"}, "mode"),
        ({"driver": "zenoh", "lab": "a/b"}, "lab"),
        ({"driver": "zenoh", "robot_key": "R*"}, "robot_key"),
        ({"driver": "zenoh", "status_timeout_s": 0}, "status_timeout_s"),
    ],
)
def test_bad_link_options_are_profile_errors_naming_the_field(raw, field):
    with pytest.raises(ProfileError, match=f"drivers.default_link.{field}"):
        validate_options(ROBOT_LINKS, "drivers.default_link", raw)


def test_bad_source_options_are_profile_errors():
    with pytest.raises(ProfileError, match="drivers.pose_source.connect"):
        validate_options(POSE_SOURCES, "drivers.pose_source", {"driver": "zenoh", "connect": ["nonsense"]})


def test_build_drivers_from_a_profile_creates_zenoh_adapters_without_opening(exp1_dict):
    from labctl.profile import parse_profile
    from labctl.runtime.assembly import build_drivers
    from labctl.drivers.zenoh_bus.link import ZenohLink
    from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource

    session = {"listen": ["tcp/127.0.0.1:7447"], "multicast_scouting": False, "gossip_scouting": False}
    exp1_dict["drivers"] = {
        "pose_source": {"driver": "zenoh", **session},
        "default_link": {"driver": "zenoh", **session},
    }
    profile = parse_profile(exp1_dict, "zenoh-exp1")
    source, links, context = build_drivers(profile, clock=None)
    assert isinstance(source, ZenohPoseSource)
    names = {robot.name for robot in profile.robots}
    assert source.expected_bodies == {profile.body_of(name) for name in names}
    assert set(links) == names and all(isinstance(link, ZenohLink) for link in links.values())
    assert {link.cmd_key for link in links.values()} == {f"labctl/lab/robot/{name}/cmd" for name in names}
    assert context.shared == {}  # nothing opened before open()/start()


def test_ros2_link_and_source_options_validate_through_the_plugins():
    _, link = validate_options(
        ROBOT_LINKS,
        "drivers.default_link",
        {"driver": "zenoh", "connect": ["tcp/127.0.0.1:7447"], "mode": "client", "ros2": {"namespace": "/R1"}},
    )
    assert link.ros2.distro == "jazzy" and link.ros2.message == "TwistStamped" and link.status_timeout_s is None
    _, source = validate_options(
        POSE_SOURCES, "drivers.pose_source", {"driver": "zenoh", "ros2": {"topics": {"R1": "/R1/odom"}}}
    )
    assert source.ros2.message == "Odometry"
    with pytest.raises(ProfileError, match=r"drivers.default_link.ros2.domain_id"):
        validate_options(ROBOT_LINKS, "drivers.default_link", {"driver": "zenoh", "ros2": {"domain_id": -1}})
    with pytest.raises(ProfileError, match=r"drivers.pose_source.ros2.topics"):
        validate_options(POSE_SOURCES, "drivers.pose_source", {"driver": "zenoh", "ros2": {"topics": {}}})


def test_a_ros2_link_watches_the_robots_rmw_zenoh_subscription_token():
    from labctl.drivers.zenoh_bus.link import ZenohLink

    link = ZenohLink("R1", ZenohLinkOptions(ros2={"namespace": "/R1", "distro": "humble"}), {})
    assert link.alive_key == (
        "@ros2_lv/0/*/*/*/MS/*/*/*/%R1%cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported/*"
    )
    assert link._ros2.key == "0/R1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"


def test_a_ros2_default_link_gives_each_robot_of_a_profile_its_namespace(exp1_dict):
    from labctl.profile import parse_profile
    from labctl.runtime.assembly import build_drivers

    exp1_dict["drivers"] = {"default_link": {"driver": "zenoh", "connect": ["tcp/127.0.0.1:7447"], "ros2": {}}}
    profile = parse_profile(exp1_dict, "ros2-exp1")
    _, links, _ = build_drivers(profile, clock=None)
    assert {name: link._ros2.topic for name, link in links.items()} == {name: f"/{name}/cmd_vel" for name in links}
