"""Assemble a run's drivers from a profile through the registry (before anything moves)."""

from __future__ import annotations

from labctl.profile import Profile
from labctl.runtime.ports import PoseSource, RobotLink
from labctl.runtime.registry import POSE_SOURCES, ROBOT_LINKS, DriverContext, validate_options


def build_drivers(
    profile: Profile, clock, robots: list[str] | None = None
) -> tuple[PoseSource, dict[str, RobotLink], DriverContext]:
    """The pose source and one link per robot (or per robot of ``robots``); ProfileError naming
    the section on bad options."""
    context = DriverContext(profile, clock)
    raw = profile.drivers.pose_source.model_dump()
    plugin, options = validate_options(POSE_SOURCES, "drivers.pose_source", raw)
    source = plugin.create(options, context, None)
    links: dict[str, RobotLink] = {}
    for name in profile.graph().order:
        if robots is not None and name not in robots:
            continue
        section = profile.link_section(name)
        where = next(
            (f"drivers.links[{i}]" for i, l in enumerate(profile.drivers.links) if l.robot == name),
            "drivers.default_link",
        )
        data = section.model_dump()
        data.pop("robot", None)
        plugin, options = validate_options(ROBOT_LINKS, where, data)
        links[name] = plugin.create(options, context, name)
    return source, links, context


def check_drivers(profile: Profile) -> None:
    """Validate every driver section without creating anything."""
    validate_options(POSE_SOURCES, "drivers.pose_source", profile.drivers.pose_source.model_dump())
    for i, link in enumerate(profile.drivers.links):
        data = link.model_dump()
        data.pop("robot", None)
        validate_options(ROBOT_LINKS, f"drivers.links[{i}]", data)
    validate_options(ROBOT_LINKS, "drivers.default_link", profile.drivers.default_link.model_dump())


def estop_watchers(context: DriverContext) -> list:
    """E-stop watchers the run's drivers opened (Zenoh's ``labctl/<lab>/estop`` key); call after open.

    Each has a non-blocking ``poll() -> list[state]`` with ``state.active`` and ``state.reason``.
    """
    watchers: list = []
    if any(key.startswith("zenoh") for key in context.shared):
        from labctl.drivers.zenoh_bus import estop_watchers as zenoh_watchers

        watchers.extend(zenoh_watchers(context))
    return watchers
