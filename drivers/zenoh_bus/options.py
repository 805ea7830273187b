"""Profile options of the Zenoh drivers (pydantic only: importing this never imports zenoh).

A profile section looks like::

    drivers:
      pose_source: {driver: zenoh, listen: ["tcp/127.0.0.1:7460"], lab: lab}
      default_link: {driver: zenoh, listen: ["tcp/127.0.0.1:7460"], lab: lab}

Every Zenoh driver of one run with the same session settings (mode, endpoints, scouting)
shares one Zenoh session. Endpoints are only checked for their ``<protocol>/<address>`` form
here; whether they parse and bind is found out when the session opens (``open``/``start``
raise :class:`labctl.runtime.ports.DriverError` naming the endpoint).

Safe by default: a session that names no ``listen`` endpoint listens nowhere (Zenoh's own
default is every interface), and scouting is off (Zenoh's multicast scouting answers, and
links to, anyone on the network). Listening beyond loopback is the profile's explicit
choice, checked by :mod:`labctl.security`.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .ros2 import ZenohRos2LinkOptions, ZenohRos2PoseOptions
from .tls import ZenohTlsOptions, check_endpoints

SESSION_POOL_KEY = "zenoh_sessions"  # DriverContext.shared key of the run's Zenoh session pool

DEFAULT_PORT = 7460
"""labctl's own Zenoh port (a router's default listen port, the shipped profiles' port).
Not Zenoh's 7447, which zenohd, rmw_zenohd and zenoh-bridge-ros2dds take by default, nor
7446 (Zenoh's multicast scouting): a lab host running ROS 2 over Zenoh keeps both."""

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]

# A single chunk of a key expression: no separators, no wildcards, no selector characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
_ENDPOINT = re.compile(r"^[a-z][a-z0-9+\-]*/\S+$")


def _check_chunk(value: str, what: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} must be one key-expression chunk: letters, digits, '_', '.', '-'")
    return value


class ZenohSessionOptions(BaseModel):
    """How to join the Zenoh network, and the lab's key prefix ``labctl/<lab>``.

    mode: ``peer`` (talk to peers and routers directly) or ``client`` (through a router);
    listen / connect: Zenoh endpoints such as ``tcp/127.0.0.1:7460`` (``<protocol>/<address>``);
    no ``listen``: the session listens nowhere (never Zenoh's every-interface default);
    multicast_scouting / gossip_scouting: Zenoh's discovery (both off by default, unlike Zenoh:
    sessions meet through explicit endpoints; multicast scouting listens on UDP on every
    interface and links to whatever answers);
    lab: the ``<lab>`` chunk of every key (``labctl/<lab>/...``);
    tls: TLS / mutual TLS settings (:class:`ZenohTlsOptions`, see ``tls.py``); with it every
    endpoint is ``tls/<host>:<port>``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    lab: str = "lab"
    tls: ZenohTlsOptions | None = None

    @model_validator(mode="after")
    def _tls_endpoints(self) -> ZenohSessionOptions:
        check_endpoints(self.tls, self.listen, self.connect)
        return self

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in value:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:{DEFAULT_PORT}")
        return value

    @field_validator("lab")
    @classmethod
    def _lab(cls, value: str) -> str:
        return _check_chunk(value, "lab")

    def session_key(self) -> tuple:
        """What identifies a session: drivers with equal keys share one Zenoh session."""
        return (self.mode, self.listen, self.connect, self.multicast_scouting, self.gossip_scouting, self.tls)


class ZenohPoseSourceOptions(ZenohSessionOptions):
    """Poses read from ``labctl/<lab>/pose/**`` (one body per sample, see KEYS.md).

    accept_unknown_bodies: keep bodies the profile does not name (default: drop and count them);
    ros2: read the poses instead from ROS 2 topics on rmw_zenoh (``PoseStamped`` or
    ``Odometry`` per body, :class:`ros2.ZenohRos2PoseOptions`).
    """

    driver: Literal["zenoh"] = "zenoh"
    accept_unknown_bodies: bool = False
    ros2: ZenohRos2PoseOptions | None = None


class ZenohLinkOptions(ZenohSessionOptions):
    """A robot reached through Zenoh.

    robot_key: the ``<robot>`` chunk of the robot's keys (default: the robot's name in the profile);
    ros2_cmd_vel_namespace: also publish each command as ``geometry_msgs/msg/Twist`` (CDR) on
    ``<namespace>/cmd_vel``, the key zenoh-bridge-ros2dds maps the ROS 2 topic
    ``/<namespace>/cmd_vel`` to (leading and trailing '/' are ignored);
    liveliness_required: the link is down while the robot's liveliness token is absent;
    status_timeout_s: the link is down when no status came for this long [s]; ``null`` for
    robots that publish no status (e.g. ROS 2 robots behind the bridge);
    ros2: publish the commands to a stock ROS 2 robot on rmw_zenoh instead
    (:class:`ros2.ZenohRos2LinkOptions`: rmw_zenoh's key, attachment and liveliness tokens;
    ``Twist`` or ``TwistStamped``). The link is then up while a ROS 2 subscription on that
    topic and type is alive (its rmw_zenoh token; ``liveliness_required``), and
    ``status_timeout_s`` defaults to ``null`` (a ROS 2 robot sends no labctl status).
    express: send each command at once instead of through Zenoh's batching queue. Measured on
    loopback (five links in one process, 200 Hz): an express put takes 45–80 µs against 8–10 µs,
    with the same one-way latency (median 0.14–0.21 ms, p99 3–4 ms) and some express commands
    dropped; in a 30-robot fleet on two loaded cores express puts took 260 µs each, most of an
    agent's tick. ``false`` for agents that drive several robots on a shared host.
    """

    driver: Literal["zenoh"] = "zenoh"
    robot_key: Optional[str] = None
    express: bool = True
    ros2_cmd_vel_namespace: Optional[str] = None
    liveliness_required: bool = True
    status_timeout_s: Optional[PositiveFloat] = 0.25
    ros2: ZenohRos2LinkOptions | None = None

    @model_validator(mode="before")
    @classmethod
    def _ros2_sends_no_status(cls, data):
        if isinstance(data, dict) and data.get("ros2") is not None and "status_timeout_s" not in data:
            data = {**data, "status_timeout_s": None}
        return data

    @field_validator("robot_key")
    @classmethod
    def _robot_key(cls, value: Optional[str]) -> Optional[str]:
        return None if value is None else _check_chunk(value, "robot_key")

    @field_validator("ros2_cmd_vel_namespace")
    @classmethod
    def _namespace(cls, value: Optional[str]) -> Optional[str]:
        if value is None:
            return None
        stripped = value.strip("/")
        if not stripped:
            raise ValueError(f"ros2_cmd_vel_namespace {value!r} is empty; use null for no ROS 2 output")
        for chunk in stripped.split("/"):
            _check_chunk(chunk, "ros2_cmd_vel_namespace chunk")
        return stripped
