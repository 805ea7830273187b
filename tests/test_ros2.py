"""Stock ROS 2 robots on rmw_zenoh: labctl's CDR checked against an independent implementation
(rosbags), its keys and tokens against rmw_zenoh's documented examples (docs/design.md), its
type hashes against the published RIHS01 values, and a loopback Zenoh run where a peer in
rmw_zenoh's place receives the commands with their attachment and sees labctl's tokens.
"""

from __future__ import annotations

import asyncio
import math
import re
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext as zext
from hypothesis import given, settings
from hypothesis import strategies as st
from labctl.drivers.zenoh_bus import codec, ros2, ros2_msgs
from labctl.drivers.zenoh_bus.link import ZenohLink
from labctl.drivers.zenoh_bus.options import ZenohLinkOptions, ZenohPoseSourceOptions
from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource
from labctl.drivers.zenoh_bus.session import open_session
from pydantic import ValidationError
from rosbags.typesys import Stores, get_typestore

from labctl.runtime.ports import RobotCommand
from tests.conftest import free_port

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types

# Published values: `ros2 topic info -v` on Jazzy, and rmw_zenoh's docs/design.md (String).
PUBLISHED_RIHS01 = {
    ros2.TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    ros2.TWIST_STAMPED: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    ros2.STRING: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


# -- CDR against rosbags -----------------------------------------------------------------------
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite))
@settings(max_examples=50, deadline=None)
def test_twist_decodes_exactly_with_rosbags(linear, angular):
    msg = STORE.deserialize_cdr(codec.encode_twist(linear, angular), ros2.TWIST)
    assert (msg.linear.x, msg.linear.y, msg.linear.z) == linear
    assert (msg.angular.x, msg.angular.y, msg.angular.z) == angular


@pytest.mark.parametrize("frame_id", ["", "a", "odom", "base_link", "abcdefg", "a_frame_of_19_bytes"])
def test_twist_stamped_decodes_exactly_with_rosbags(frame_id):
    stamp_ns = 1_765_800_000_123_456_789
    linear, angular = (0.25, -1e-300, 3.5), (-0.0, 1.0 / 3.0, -0.75)
    payload = ros2_msgs.encode_twist_stamped(stamp_ns, frame_id, linear, angular)
    msg = STORE.deserialize_cdr(payload, ros2.TWIST_STAMPED)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_800_000, 123_456_789)
    assert msg.header.frame_id == frame_id
    assert (msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z) == linear
    assert (msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z) == angular
    assert math.copysign(1.0, msg.twist.angular.x) == -1.0  # bit for bit: the sign of zero too
    # and rosbags writes the very same bytes
    assert bytes(STORE.serialize_cdr(msg, ros2.TWIST_STAMPED)) == payload


def _header(stamp: float, frame_id: str):
    sec = math.floor(stamp)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9)), frame_id=frame_id
    )


def _pose(x: float, y: float, z: float, yaw: float, scale: float = 1.0):
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=scale * math.sin(yaw / 2), w=scale * math.cos(yaw / 2))
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z), orientation=q)


def pose_stamped(x, y, yaw, frame_id="map", stamp=1_765_800_000.25, scale=1.0):
    return T[ros2.POSE_STAMPED](header=_header(stamp, frame_id), pose=_pose(x, y, 0.1, yaw, scale))


def odometry(x, y, yaw, frame_id="odom", child="base_link", stamp=1_765_800_000.5):
    cov = np.arange(36, dtype=np.float64)
    twist = T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=0.3, y=0.0, z=0.0),
        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.2),
    )
    return T[ros2.ODOMETRY](
        header=_header(stamp, frame_id),
        child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, 0.0, yaw), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
    )


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("yaw", [0.0, 0.5, -2.0, math.pi - 1e-9, -math.pi / 2])
@pytest.mark.parametrize("frame_id", ["", "map", "world_frame"])
def test_pose_stamped_from_rosbags_is_read_exactly(little_endian, yaw, frame_id):
    raw = bytes(
        STORE.serialize_cdr(
            pose_stamped(1.5, -2.25, yaw, frame_id, scale=2.0), ros2.POSE_STAMPED, little_endian=little_endian
        )
    )
    pose = ros2_msgs.decode_pose_stamped(raw)
    assert (pose.x, pose.y, pose.z, pose.frame_id) == (1.5, -2.25, 0.1, frame_id)
    assert pose.stamp == pytest.approx(1_765_800_000.25, abs=1e-9)
    assert pose.yaw == pytest.approx(yaw, abs=1e-12)  # a quaternion of norm 2: the heading is the same


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("child", ["", "base_link", "b"])
def test_odometry_from_rosbags_is_read_exactly(little_endian, child):
    msg = odometry(-0.75, 4.0, 1.25, child=child)
    raw = bytes(STORE.serialize_cdr(msg, ros2.ODOMETRY, little_endian=little_endian))
    pose = ros2_msgs.decode_odometry(raw)
    assert (pose.x, pose.y, pose.frame_id) == (-0.75, 4.0, "odom")
    assert pose.yaw == pytest.approx(1.25, abs=1e-12)
    with pytest.raises(codec.PayloadError, match="truncated Odometry"):
        ros2_msgs.decode_odometry(raw[:-8])


def test_bad_pose_messages_name_their_cause():
    raw = bytes(STORE.serialize_cdr(pose_stamped(float("nan"), 0.0, 0.0), ros2.POSE_STAMPED))
    with pytest.raises(codec.PayloadError, match="non-finite pose"):
        ros2_msgs.decode_pose_stamped(raw)
    zero_q = pose_stamped(0.0, 0.0, 0.0, scale=0.0)
    with pytest.raises(codec.PayloadError, match="zero quaternion"):
        ros2_msgs.decode_pose_stamped(bytes(STORE.serialize_cdr(zero_q, ros2.POSE_STAMPED)))
    with pytest.raises(codec.PayloadError, match="not a CDR"):
        ros2_msgs.decode_pose_stamped(b"\x01\x00\x00\x00" + bytes(80))


@given(st.binary(max_size=800))
@settings(max_examples=300, deadline=None)
def test_pose_decoders_raise_only_payload_errors_on_arbitrary_bytes(data):
    for decode in (ros2_msgs.decode_pose_stamped, ros2_msgs.decode_odometry):
        for payload in (data, b"\x00\x01\x00\x00" + data):
            try:
                decode(payload)
            except codec.PayloadError:
                pass


# -- type hashes, keys and tokens against rmw_zenoh's format -----------------------------------
@pytest.mark.parametrize("type_name", sorted(PUBLISHED_RIHS01))
def test_type_hashes_equal_the_published_rihs01_values(type_name):
    assert ros2.type_hash(type_name) == PUBLISHED_RIHS01[type_name]


@pytest.mark.parametrize("type_name", [ros2.TWIST, ros2.TWIST_STAMPED, ros2.POSE_STAMPED, ros2.ODOMETRY, ros2.STRING])
def test_type_hashes_equal_an_independent_computation(type_name):
    assert ros2.type_hash(type_name) == STORE.hash_rihs01(type_name)


def test_data_keys_match_rmw_zenoh_design_examples():
    chatter = "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert ros2.topic_key(0, "/chatter", ros2.STRING, "jazzy") == f"0/chatter/{chatter}"
    assert (
        ros2.topic_key(0, ros2.qualified_name("/robot1", "chatter"), ros2.STRING, "jazzy")
        == f"0/robot1/chatter/{chatter}"
    )
    assert ros2.topic_key(0, "/robot1/cmd_vel", ros2.TWIST_STAMPED, "jazzy") == (
        "0/robot1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    )
    assert ros2.topic_key(3, "/cmd_vel", ros2.TWIST, "humble") == (
        "3/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    )


def test_liveliness_tokens_match_rmw_zenoh_design_examples():
    assert ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    talker = ros2.publisher_token(
        2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "/", "talker", "/chatter", ros2.STRING, "jazzy", ros2.Qos(depth=7)
    )
    assert talker == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
    )
    listener_sub = (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"
    )
    selector = zenoh.KeyExpr(ros2.subscription_selector(2, "/chatter", ros2.STRING, "jazzy"))
    assert selector.intersects(zenoh.KeyExpr(listener_sub))
    assert not selector.intersects(zenoh.KeyExpr(talker))


def test_attachment_is_zenoh_serializer_layout():
    gid = bytes(range(16))
    raw = ros2.encode_attachment(7, 1_765_800_000_000_000_001, gid)
    assert len(raw) == 33
    assert (
        raw
        == zext.z_serialize(
            (zext.Int64(7), zext.Int64(1_765_800_000_000_000_001), [zext.UInt8(b) for b in gid])
        ).to_bytes()
    )
    assert ros2.decode_attachment(raw) == (7, 1_765_800_000_000_000_001, gid)
    assert ros2.decode_attachment(raw[:-1]) is None


def test_ros2_options_defaults_and_errors():
    jazzy = ZenohLinkOptions(ros2={"namespace": "R1"})
    assert jazzy.ros2.message == "TwistStamped" and jazzy.ros2.type_name == ros2.TWIST_STAMPED
    assert jazzy.ros2.namespace == "/R1" and jazzy.status_timeout_s is None  # a ROS robot sends no status
    assert ZenohLinkOptions(ros2={"distro": "humble"}).ros2.type_name == ros2.TWIST
    assert ZenohLinkOptions(ros2={}, status_timeout_s=0.5).status_timeout_s == 0.5
    assert ZenohLinkOptions().status_timeout_s == 0.25
    assert jazzy.ros2.node_name("R-1.a") == "labctl_R_1_a"
    root = ZenohLinkOptions(ros2={"namespace": "/"}).ros2
    assert root.namespace_of("R1") == "/" and ros2.qualified_name(root.namespace_of("R1"), "cmd_vel") == "/cmd_vel"
    by_robot = ZenohLinkOptions(ros2={}).ros2
    assert by_robot.namespace_of("R2") == "/R2" and by_robot.namespace_of("2-b") == "/_2_b"
    for bad in (
        {"namespace": "/1robot"},
        {"topic": "cmd vel"},
        {"domain_id": 233},
        {"message": "Odometry"},
        {"node": "a/b"},
        {"distro": "iron"},
    ):
        with pytest.raises(ValidationError):
            ZenohLinkOptions(ros2=bad)
    source = ZenohPoseSourceOptions(ros2={"topics": {"R1": "/R1/odom"}})
    assert list(source.ros2.keys().values()) == ["R1"]
    with pytest.raises(ValidationError, match="fully qualified"):
        ZenohPoseSourceOptions(ros2={"topics": {"R1": "odom"}})


# -- loopback Zenoh: a peer in the ROS 2 robot's place -----------------------------------------
def pinned(endpoint: str, **extra) -> dict:
    return dict(listen=[endpoint], multicast_scouting=False, gossip_scouting=False, **extra)


async def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


TOKEN = re.compile(
    r"^@ros2_lv/0/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P<eid>\d+)/MP/%/%R1/labctl_R1/%R1%cmd_vel/"
    r"geometry_msgs::msg::dds_::TwistStamped_/RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64/"
    r"2::,1:,:,:,,$"
)


def test_rmw_zenoh_subscriber_gets_commands_with_attachment_and_sees_the_tokens():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohLinkOptions(**pinned(endpoint, ros2={"namespace": "/R1", "frame_id": "base_footprint"}))
    key = ros2.topic_key(0, "/R1/cmd_vel", ros2.TWIST_STAMPED, "jazzy")

    async def scenario():
        link = ZenohLink("R1", options, {})
        await link.open()
        robot = open_session("peer", [], [endpoint], False, False)
        received: list[tuple[bytes, bytes | None]] = []
        subscriber = robot.declare_subscriber(
            key, lambda s: received.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else None))
        )
        # the robot's subscription token, as rmw_zenoh declares it: the link is up while it lives
        sub_token = robot.liveliness().declare_token(
            f"@ros2_lv/0/{robot.info.zid()}/0/10/MS/%/%R1/diff_drive/%R1%cmd_vel/"
            f"geometry_msgs::msg::dds_::TwistStamped_/{ros2.type_hash(ros2.TWIST_STAMPED)}/::,10:,:,:,,"
        )
        try:
            await wait_for(lambda: link.health().up, 5.0, "the link up on the robot's subscription token")
            await asyncio.sleep(0.2)  # the subscriber's declaration reaches the link's session
            before = time.time_ns()
            link.send(RobotCommand(0, 0.0, 0.25, -0.75, 0.0, 0.0))
            link.send(RobotCommand(1, 0.005, 0.5, 0.125, 0.0, 0.0))
            await wait_for(lambda: len(received) == 2, 5.0, "two TwistStamped")
            after = time.time_ns()
            tokens = [str(r.result.key_expr) for r in robot.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
            for i, (payload, attachment) in enumerate(received):
                msg = STORE.deserialize_cdr(payload, ros2.TWIST_STAMPED)
                assert (msg.twist.linear.x, msg.twist.angular.z) == [(0.25, -0.75), (0.5, 0.125)][i]
                assert msg.header.frame_id == "base_footprint"
                stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                assert before <= stamp_ns <= after
                seq, source_ns, gid = zext.z_deserialize(
                    tuple[zext.Int64, zext.Int64, list[zext.UInt8]], zenoh.ZBytes(attachment)
                )
                assert seq == i + 1 and source_ns == stamp_ns
                assert bytes(gid) == ros2.gid_of(link._ros2.publisher_token)
            publishers = [t for t in tokens if "/MP/" in t]
            assert len(publishers) == 1 and TOKEN.match(publishers[0]), tokens
            assert TOKEN.match(publishers[0])["zid"] == str(link._session.info.zid())
            nid = TOKEN.match(publishers[0])["nid"]
            assert f"@ros2_lv/0/{link._session.info.zid()}/{nid}/{nid}/NN/%/%R1/labctl_R1" in tokens
            sub_token.undeclare()
            await wait_for(lambda: not link.health().up, 5.0, "the link down without a subscriber")
            await link.close()  # a final zero command, then the tokens go
            await wait_for(lambda: len(received) == 3, 5.0, "the final stop")
            final = STORE.deserialize_cdr(received[2][0], ros2.TWIST_STAMPED)
            assert (final.twist.linear.x, final.twist.angular.z) == (0.0, 0.0)
            await asyncio.sleep(0.2)
            left = [str(r.result.key_expr) for r in robot.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
            assert left == []
        finally:
            subscriber.undeclare()
            await link.close()
            robot.close()

    asyncio.run(scenario())


class _Clock:
    def now(self) -> float:
        return time.monotonic()


def test_pose_source_reads_odometry_and_pose_stamped_from_rmw_zenoh_keys():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohPoseSourceOptions(**pinned(endpoint, ros2={"topics": {"R1": "/R1/odom"}, "message": "Odometry"}))
    stamped = ZenohPoseSourceOptions(**pinned(endpoint, ros2={"topics": {"R2": "/R2/pose"}, "message": "PoseStamped"}))
    odom_key = ros2.topic_key(0, "/R1/odom", ros2.ODOMETRY, "jazzy")
    pose_key = ros2.topic_key(0, "/R2/pose", ros2.POSE_STAMPED, "jazzy")

    async def scenario():
        shared: dict = {}
        source = ZenohPoseSource(options, _Clock(), shared, {"R1"})
        source2 = ZenohPoseSource(stamped, _Clock(), shared, {"R2"})
        await source.start()
        await source2.start()
        robot = open_session("peer", [], [endpoint], False, False)
        try:
            await asyncio.sleep(0.3)  # the subscriptions reach the robot's session
            odom = bytes(STORE.serialize_cdr(odometry(1.0, 2.0, 0.75), ros2.ODOMETRY))
            robot.put(odom_key, odom, attachment=ros2.encode_attachment(41, time.time_ns(), bytes(16)))
            robot.put(pose_key, bytes(STORE.serialize_cdr(pose_stamped(-1.0, 0.5, -2.5), ros2.POSE_STAMPED)))
            robot.put(odom_key, b"\x00\x01\x00\x00garbage")
            frames = []
            await wait_for(lambda: frames.append(source.latest()) or frames[-1] is not None, 5.0, "an odometry frame")
            frame = frames[-1]
            assert frame.poses["R1"].x == 1.0 and frame.poses["R1"].y == 2.0
            assert frame.poses["R1"].theta == pytest.approx(0.75, abs=1e-12)
            assert frame.stamps["R1"].counter == 41  # the attachment's sequence number
            assert frame.stamps["R1"].capture_time == pytest.approx(1_765_800_000.5)
            frames2 = []
            await wait_for(lambda: frames2.append(source2.latest()) or frames2[-1] is not None, 5.0, "a pose frame")
            assert frames2[-1].poses["R2"].theta == pytest.approx(-2.5, abs=1e-12)
            assert frames2[-1].stamps["R2"].counter == 1_765_800_000_250_000_000  # no attachment: the stamp [ns]
            await wait_for(lambda: source.latest() is None and source.fault_counts(), 5.0, "the garbage counted")
            assert source.fault_counts() == {"truncated_odometry": 1}
        finally:
            robot.close()
            await source.close()
            await source2.close()

    asyncio.run(scenario())
