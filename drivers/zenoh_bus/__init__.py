"""Zenoh drivers: a robot link, a pose source and the e-stop key (keys and payloads: KEYS.md).

Importing this package does not import zenoh; the adapters' modules (``link``,
``pose_source``, ``session``, ``estop``) do, and are imported when a profile picks a Zenoh
driver (``create``). A profile that picks one on an install without eclipse-zenoh fails at load
with the ``pip install`` line.

* ``ROBOT_LINK`` → :class:`link.ZenohLink` (options :class:`options.ZenohLinkOptions`)
* ``POSE_SOURCE`` → :class:`pose_source.ZenohPoseSource` (options :class:`options.ZenohPoseSourceOptions`)
* :func:`estop_watchers` → the run's :class:`estop.EstopWatcher` objects, for the daemon to poll
* ``python -m labctl.drivers.zenoh_bus.robot`` → a robot process (emulator) on the bus
* ``python -m labctl.drivers.zenoh_bus.estop on|off`` → set or clear the lab's e-stop
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from labctl.runtime.registry import DriverContext, DriverPlugin, Requirement

from .options import SESSION_POOL_KEY, ZenohLinkOptions, ZenohPoseSourceOptions, ZenohSessionOptions

if TYPE_CHECKING:
    from .estop import EstopWatcher
    from .link import ZenohLink
    from .pose_source import ZenohPoseSource

__all__ = [
    "POSE_SOURCE",
    "ROBOT_LINK",
    "ZenohLinkOptions",
    "ZenohPoseSourceOptions",
    "ZenohSessionOptions",
    "estop_watchers",
]

def _profile_bodies(profile) -> set[str] | None:
    """The motion-capture body names the profile expects (None when it cannot say)."""
    robots = getattr(profile, "robots", None)
    body_of = getattr(profile, "body_of", None)
    if robots is None or body_of is None:
        return None
    return {body_of(robot.name) for robot in robots}


def _create_source(options: ZenohPoseSourceOptions, context: DriverContext, robot=None) -> "ZenohPoseSource":
    from .pose_source import ZenohPoseSource

    expected = None if options.accept_unknown_bodies else _profile_bodies(context.profile)
    return ZenohPoseSource(options, context.clock, context.shared, expected)


def _create_link(options: ZenohLinkOptions, context: DriverContext, robot: str) -> "ZenohLink":
    from .link import ZenohLink

    return ZenohLink(robot, options, context.shared)


def estop_watchers(context: DriverContext) -> list["EstopWatcher"]:
    """The e-stop watchers of the run's open Zenoh sessions (one per session and lab).

    Call after the drivers opened; each has a non-blocking ``poll() -> list[EstopState]``.
    Empty when no Zenoh driver is open.
    """
    pool = context.shared.get(SESSION_POOL_KEY)
    return [] if pool is None else pool.estop_watchers()


ZENOH = Requirement("zenoh", install="eclipse-zenoh>=1.0,<2")

POSE_SOURCE = DriverPlugin(
    ZenohPoseSourceOptions,
    _create_source,
    "poses from Zenoh keys labctl/<lab>/pose/<body> (JSON)",
    requires=(ZENOH,),
)
ROBOT_LINK = DriverPlugin(
    ZenohLinkOptions,
    _create_link,
    "robot commands/status on Zenoh keys labctl/<lab>/robot/<robot>/..., liveliness, optional ROS 2 cmd_vel",
    requires=(ZENOH,),
)
