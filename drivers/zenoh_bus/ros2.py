"""rmw_zenoh's wire conventions, as pure functions (no zenoh import): keys, liveliness tokens,
the publication attachment, RIHS01 type hashes, and the ``ros2:`` profile options.

What a stock ROS 2 node on ``rmw_zenoh_cpp`` (Humble or Jazzy) expects, per rmw_zenoh's
``docs/design.md``:

* a topic's data key is ``<domain_id>/<fully qualified name without the leading '/'>/<DDS
  type name>/<type hash>``, e.g. ``0/robot1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/
  RIHS01_5f0f…``. Jazzy puts the REP-2011 hash ``RIHS01_<sha256 hex>`` there; Humble, whose
  rosidl has no type hashes, puts ``TypeHashNotSupported``;
* every entity announces itself with a liveliness token
  ``@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>``
  (kind ``NN`` for a node), followed for a publisher (``MP``) or subscription (``MS``) by
  ``/<topic>/<type>/<hash>/<qos>``; ``/`` inside a name is written ``%`` ("mangled");
* each put carries a 33-byte attachment: sequence number (int64 LE), source timestamp
  (int64 LE, ns since the Unix epoch), the GID length (one byte, 16) and the 16-byte GID.

rmw_zenoh derives an entity's GID from XXH3-128 of its token; labctl derives it from
SHA-256 of the token (:func:`gid_of`): unique and stable all the same, and no rmw_zenoh code
compares the two (the GID only labels the sender in ``MessageInfo``).
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

ADMIN_SPACE = "@ros2_lv"
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
Distro = Literal["humble", "jazzy"]

# -- type descriptions and RIHS01 hashes (REP-2011) -------------------------------------------
# field type ids of type_description_interfaces/msg/FieldType
_INT32, _UINT32, _FLOAT64, _STRING, _NESTED = 6, 7, 11, 17, 1
_ARRAY_OFFSET = 48  # a fixed-size array of T has id T + 48


class _Field(NamedTuple):
    name: str
    type_id: int
    nested: str = ""
    capacity: int = 0


_TIME = "builtin_interfaces/msg/Time"
_HEADER = "std_msgs/msg/Header"
_VECTOR3 = "geometry_msgs/msg/Vector3"
_POINT = "geometry_msgs/msg/Point"
_QUATERNION = "geometry_msgs/msg/Quaternion"
_POSE = "geometry_msgs/msg/Pose"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
STRING = "std_msgs/msg/String"  # rmw_zenoh's documented examples (the talker's chatter)

_DEFINITIONS: dict[str, tuple[_Field, ...]] = {
    STRING: (_Field("data", _STRING),),
    _TIME: (_Field("sec", _INT32), _Field("nanosec", _UINT32)),
    _HEADER: (_Field("stamp", _NESTED, _TIME), _Field("frame_id", _STRING)),
    _VECTOR3: tuple(_Field(n, _FLOAT64) for n in "xyz"),
    _POINT: tuple(_Field(n, _FLOAT64) for n in "xyz"),
    _QUATERNION: tuple(_Field(n, _FLOAT64) for n in "xyzw"),
    _POSE: (_Field("position", _NESTED, _POINT), _Field("orientation", _NESTED, _QUATERNION)),
    TWIST: (_Field("linear", _NESTED, _VECTOR3), _Field("angular", _NESTED, _VECTOR3)),
    TWIST_STAMPED: (_Field("header", _NESTED, _HEADER), _Field("twist", _NESTED, TWIST)),
    POSE_STAMPED: (_Field("header", _NESTED, _HEADER), _Field("pose", _NESTED, _POSE)),
    "geometry_msgs/msg/PoseWithCovariance": (
        _Field("pose", _NESTED, _POSE),
        _Field("covariance", _FLOAT64 + _ARRAY_OFFSET, capacity=36),
    ),
    "geometry_msgs/msg/TwistWithCovariance": (
        _Field("twist", _NESTED, TWIST),
        _Field("covariance", _FLOAT64 + _ARRAY_OFFSET, capacity=36),
    ),
    ODOMETRY: (
        _Field("header", _NESTED, _HEADER),
        _Field("child_frame_id", _STRING),
        _Field("pose", _NESTED, "geometry_msgs/msg/PoseWithCovariance"),
        _Field("twist", _NESTED, "geometry_msgs/msg/TwistWithCovariance"),
    ),
}


def _description(type_name: str) -> dict:
    fields = [
        {
            "name": f.name,
            "type": {"type_id": f.type_id, "capacity": f.capacity, "string_capacity": 0, "nested_type_name": f.nested},
        }
        for f in _DEFINITIONS[type_name]
    ]
    return {"type_name": type_name, "fields": fields}


def _referenced(type_name: str, into: set[str]) -> set[str]:
    for f in _DEFINITIONS[type_name]:
        if f.nested and f.nested not in into:
            into.add(f.nested)
            _referenced(f.nested, into)
    return into


def type_hash(type_name: str) -> str:
    """REP-2011 ``RIHS01_<hex>`` of a message labctl speaks: SHA-256 of the JSON type
    description (the type, then every type it references sorted by name; no defaults, no
    comments), serialised with Python's default separators as rosidl does."""
    referenced = sorted(_referenced(type_name, set()) - {type_name})
    document = {
        "type_description": _description(type_name),
        "referenced_type_descriptions": [_description(name) for name in referenced],
    }
    return "RIHS01_" + hashlib.sha256(json.dumps(document).encode()).hexdigest()


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_``, the type chunk of rmw_zenoh's keys."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash_chunk(type_name: str, distro: Distro) -> str:
    return HUMBLE_TYPE_HASH if distro == "humble" else type_hash(type_name)


# -- names and keys ----------------------------------------------------------------------------
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_name(name: str, what: str) -> str:
    """A ROS 2 namespace or topic made of ``/``-separated tokens (letters, digits, '_', not
    starting with a digit); leading '/' kept, trailing '/' dropped. ``"/"`` or ``""`` is the root."""
    stripped = name.strip("/")
    if stripped:
        for token in stripped.split("/"):
            if not _NAME.match(token):
                raise ValueError(f"{what} {name!r}: token {token!r} is not a ROS 2 name (letters, digits, '_')")
    return ("/" if name.startswith("/") else "") + stripped


def qualified_name(namespace: str, topic: str) -> str:
    """The fully qualified topic name: an absolute ``topic`` as it is, a relative one under ``namespace``."""
    if topic.startswith("/"):
        return topic
    ns = namespace.strip("/")
    return f"/{ns}/{topic}" if ns else f"/{topic}"


def mangle(name: str) -> str:
    """rmw_zenoh's mangling: every ``/`` becomes ``%`` (``"/"`` → ``"%"``)."""
    return name.replace("/", "%")


def topic_key(domain_id: int, fq_topic: str, type_name: str, distro: Distro) -> str:
    """The data key of a topic: ``<domain>/<topic without leading '/'>/<dds type>/<hash>``."""
    return f"{domain_id}/{fq_topic.strip('/')}/{dds_type_name(type_name)}/{type_hash_chunk(type_name, distro)}"


class Qos(NamedTuple):
    """The QoS fields of a token (``reliability`` 1 reliable / 2 best effort; ``history``
    1 keep last / 2 keep all; durability 1 transient local / 2 volatile)."""

    reliability: int = 1
    durability: int = 2
    history: int = 1
    depth: int = 42


_DEFAULT_QOS = Qos()  # rmw_zenoh's defaults (qos.cpp): reliable, volatile, keep last 42


def qos_chunk(qos: Qos) -> str:
    """The token's QoS chunk: each field left empty when it equals rmw_zenoh's default, and
    deadline, lifespan and liveliness at their defaults (infinite, automatic)."""
    d = _DEFAULT_QOS

    def field(value: int, default: int) -> str:
        return "" if value == default else str(value)

    return (
        f"{field(qos.reliability, d.reliability)}:{field(qos.durability, d.durability)}:"
        f"{field(qos.history, d.history)},{field(qos.depth, d.depth)}:,:,:,,"
    )


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    """The liveliness token of a node (kind ``NN``; the enclave is unset: ``%``)."""
    ns = mangle(namespace or "/")
    return f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{ns}/{node}"


def publisher_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    namespace: str,
    node: str,
    fq_topic: str,
    type_name: str,
    distro: Distro,
    qos: Qos,
) -> str:
    """The liveliness token of a publisher (kind ``MP``)."""
    ns = mangle(namespace or "/")
    return (
        f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/%/{ns}/{node}/{mangle(fq_topic)}/"
        f"{dds_type_name(type_name)}/{type_hash_chunk(type_name, distro)}/{qos_chunk(qos)}"
    )


def subscription_selector(domain_id: int, fq_topic: str, type_name: str, distro: Distro) -> str:
    """Every subscription token (kind ``MS``) on a topic and type, whatever its node or QoS."""
    return (
        f"{ADMIN_SPACE}/{domain_id}/*/*/*/MS/*/*/*/{mangle(fq_topic)}/"
        f"{dds_type_name(type_name)}/{type_hash_chunk(type_name, distro)}/*"
    )


def gid_of(token: str) -> bytes:
    """A 16-byte GID for the entity of a token (see the module docstring)."""
    return hashlib.sha256(token.encode()).digest()[:16]


# -- the attachment ----------------------------------------------------------------------------
_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_BYTES = _ATTACHMENT.size  # 33


class Attachment(NamedTuple):
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment rmw_zenoh puts on every sample (Zenoh's serializer layout)."""
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, len(gid), gid)


def decode_attachment(data: bytes) -> Attachment | None:
    """The attachment's fields, or None when it is not rmw_zenoh's 33-byte layout."""
    if len(data) != ATTACHMENT_BYTES or data[16] != 16:
        return None
    seq, stamp, _, gid = _ATTACHMENT.unpack(data)
    return Attachment(seq, stamp, gid)


# -- profile options (the ``ros2:`` sections) ---------------------------------------------------
class _Ros2Common(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    distro: Distro = "jazzy"
    domain_id: int = Field(0, ge=0, le=232)


class ZenohRos2LinkOptions(_Ros2Common):
    """Commands to a ROS 2 robot on rmw_zenoh (``ros2:`` of a Zenoh link).

    distro: ``jazzy`` (type hashes in keys) or ``humble`` (``TypeHashNotSupported``);
    domain_id: the robot's ``ROS_DOMAIN_ID``; namespace: the robot's namespace (the link's
    node lives there too; default ``/<robot>``, so one ``default_link`` serves a formation;
    ``/`` for a robot at the root); topic: the command topic, relative to the namespace unless
    it starts with '/'; message: ``TwistStamped`` (default on Jazzy, where ``cmd_vel`` is
    stamped) or ``Twist`` (default on Humble); frame_id: the header's frame (TwistStamped);
    node: the link's node name (default ``labctl_<robot>``).
    """

    namespace: str | None = None
    topic: str = "cmd_vel"
    message: Literal["Twist", "TwistStamped"] | None = None
    frame_id: str = "base_link"
    node: str | None = None

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str | None) -> str | None:
        return None if value is None else "/" + check_name(value, "namespace").strip("/")

    @field_validator("topic")
    @classmethod
    def _topic(cls, value: str) -> str:
        checked = check_name(value, "topic")
        if not checked.strip("/"):
            raise ValueError("topic is empty")
        return checked

    @field_validator("node")
    @classmethod
    def _node(cls, value: str | None) -> str | None:
        if value is not None and not _NAME.match(value):
            raise ValueError(f"node {value!r} is not a ROS 2 node name (letters, digits, '_')")
        return value

    @model_validator(mode="after")
    def _default_message(self) -> ZenohRos2LinkOptions:
        if self.message is None:
            object.__setattr__(self, "message", "Twist" if self.distro == "humble" else "TwistStamped")
        return self

    @property
    def type_name(self) -> str:
        return TWIST if self.message == "Twist" else TWIST_STAMPED

    def node_name(self, robot: str) -> str:
        return self.node or "labctl_" + _ros_token(robot)

    def namespace_of(self, robot: str) -> str:
        """The namespace for ``robot``: the option, else ``/<robot>`` (characters a ROS name
        cannot hold become '_')."""
        return self.namespace if self.namespace is not None else "/" + _ros_token(robot)


def _ros_token(name: str) -> str:
    token = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return token if not token[:1].isdigit() else "_" + token


class ZenohRos2PoseOptions(_Ros2Common):
    """Poses from ROS 2 topics on rmw_zenoh (``ros2:`` of the Zenoh pose source).

    topics: body → fully qualified topic (``R1: /R1/odom``); message: ``Odometry``
    (``nav_msgs/msg/Odometry``) or ``PoseStamped`` (``geometry_msgs/msg/PoseStamped``). The
    heading is the yaw of the orientation quaternion; z, roll and pitch are ignored.
    """

    topics: dict[str, str]
    message: Literal["Odometry", "PoseStamped"] = "Odometry"

    @field_validator("topics")
    @classmethod
    def _topics(cls, value: dict[str, str]) -> dict[str, str]:
        if not value:
            raise ValueError("topics is empty: name at least one body and its topic")
        out = {}
        for body, topic in value.items():
            checked = check_name(topic, f"topic of {body}")
            if not checked.startswith("/") or not checked.strip("/"):
                raise ValueError(f"topic of {body} {topic!r}: give the fully qualified name, e.g. /{body}/odom")
            out[body] = checked
        return out

    @property
    def type_name(self) -> str:
        return ODOMETRY if self.message == "Odometry" else POSE_STAMPED

    def keys(self) -> dict[str, str]:
        """Data key → body."""
        return {topic_key(self.domain_id, t, self.type_name, self.distro): b for b, t in self.topics.items()}
