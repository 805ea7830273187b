"""The ROS 2 side of a ``ZenohLink`` with ``ros2:``: a publisher a stock rmw_zenoh robot
subscribes to (keys, tokens and attachment from :mod:`ros2`).

At open it declares, on the link's Zenoh session, a node token and a publisher token in
rmw_zenoh's format (so ``ros2 node list`` / ``ros2 topic info -v`` on the robot show the
link) and a Zenoh publisher on the topic's data key (DROP, REAL_TIME, express: a put never
waits). Each :meth:`put` sends ``Twist`` or ``TwistStamped`` (header stamp = wall clock,
``frame_id`` from the options) with the 33-byte attachment (sequence number from 1, the same
wall-clock stamp in ns, the publisher's GID). The token QoS says what the put does: best
effort, keep last 1, volatile.
"""

from __future__ import annotations

import itertools
import time

import zenoh

from . import codec, ros2
from .ros2_msgs import encode_twist_stamped

QOS = ros2.Qos(reliability=2, durability=2, history=1, depth=1)
IDS_KEY = "ros2_entity_ids"
"""DriverContext.shared key of the run's node/entity id counter (ids unique per session, as
rmw_zenoh's context counter makes them)."""


class Ros2CommandPublisher:
    """Commands of one link as a ROS 2 topic; see the module docstring."""

    def __init__(self, robot: str, options: ros2.ZenohRos2LinkOptions, shared: dict) -> None:
        self.options = options
        self._shared = shared
        self.node = options.node_name(robot)
        self.namespace = options.namespace_of(robot)
        self.topic = ros2.qualified_name(self.namespace, options.topic)
        self.type_name = options.type_name
        self.key = ros2.topic_key(options.domain_id, self.topic, self.type_name, options.distro)
        self.subscribers = ros2.subscription_selector(options.domain_id, self.topic, self.type_name, options.distro)
        self.node_token = self.publisher_token = ""
        self.gid = b""
        self._seq = 0
        self._entities: list = []
        self._publisher = None

    def declare(self, session: zenoh.Session) -> None:
        """Declare the tokens and the publisher (raises zenoh.ZError; the caller undeclares :meth:`entities`)."""
        o = self.options
        zid = str(session.info.zid())
        ids = self._shared.setdefault(IDS_KEY, itertools.count())
        node_id, entity_id = next(ids), next(ids)
        self.node_token = ros2.node_token(o.domain_id, zid, node_id, self.namespace, self.node)
        self.publisher_token = ros2.publisher_token(
            o.domain_id, zid, node_id, entity_id, self.namespace, self.node, self.topic, self.type_name, o.distro, QOS
        )
        self.gid = ros2.gid_of(self.publisher_token)
        self._publisher = session.declare_publisher(
            self.key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._entities.append(self._publisher)
        liveliness = session.liveliness()
        self._entities.append(liveliness.declare_token(self.node_token))
        self._entities.append(liveliness.declare_token(self.publisher_token))

    def entities(self) -> list:
        """Everything declared, publisher first (for the link to undeclare)."""
        entities, self._entities, self._publisher = self._entities, [], None
        return entities

    def message(self, v: float, omega: float) -> tuple[bytes, bytes]:
        """(payload, attachment) of the next command: v [m/s] along x, omega [rad/s] about z."""
        self._seq += 1
        now_ns = time.time_ns()
        linear, angular = (v, 0.0, 0.0), (0.0, 0.0, omega)
        if self.type_name == ros2.TWIST:
            payload = codec.encode_twist(linear, angular)
        else:
            payload = encode_twist_stamped(now_ns, self.options.frame_id, linear, angular)
        return payload, ros2.encode_attachment(self._seq, now_ns, self.gid)

    def put(self, v: float, omega: float) -> None:
        """One command through the declared publisher (never waits; raises zenoh.ZError)."""
        publisher = self._publisher
        if publisher is not None:
            payload, attachment = self.message(v, omega)
            publisher.put(payload, attachment=attachment)

    def final_stop(self, session: zenoh.Session) -> None:
        """A zero command, reliably (BLOCK; for the link's bounded close thread)."""
        payload, attachment = self.message(0.0, 0.0)
        session.put(
            self.key,
            payload,
            attachment=attachment,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
