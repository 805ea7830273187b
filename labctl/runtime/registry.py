"""Driver registry: pose sources and robot links found through entry points.

A driver is a :class:`DriverPlugin` object named by an entry point in the group
``labctl.pose_sources`` or ``labctl.robot_links`` (moteus-style
``entry_points().select(group=...)``); a lab adds its own from another package. A plugin is
imported only when a profile picks it, and a plugin that fails to import is reported by
name without breaking the others. A plugin may name the packages it needs beyond labctl's hard
dependencies (``requires``); a profile that picks it on an install without them fails with the
``pip install`` line that adds them (``MissingDependencyError``, a ProfileError: exit 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable

from pydantic import BaseModel, ValidationError

from labctl.errors import ProfileError
from labctl.extras import MissingDependencyError, Requirement, require

__all__ = ["DriverContext", "DriverPlugin", "MissingDependencyError", "Requirement", "available", "load", "validate_options"]

POSE_SOURCES = "labctl.pose_sources"
ROBOT_LINKS = "labctl.robot_links"


@dataclass
class DriverContext:
    """What a driver factory may use: the profile, the clock, and objects shared between drivers
    of one run (``shared``, e.g. the simulated world that sim sources and links both talk to)."""

    profile: Any
    clock: Any
    shared: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DriverPlugin:
    """``options``: the pydantic model of the driver's profile section (with a ``driver`` field);
    ``create(options, context, robot)``: the adapter (robot is None for a pose source);
    ``requires``: modules it needs that a lean install may lack (found, not imported, at load)."""

    options: type[BaseModel]
    create: Callable[..., Any]
    summary: str = ""
    requires: tuple[Requirement, ...] = ()


def available(group: str) -> dict[str, str]:
    """Driver names in ``group`` → the object path of their entry point (not imported)."""
    return {ep.name: ep.value for ep in entry_points().select(group=group)}


def load(group: str, name: str) -> DriverPlugin:
    """Import the driver ``name`` of ``group``; ProfileError if unknown or broken."""
    matches = [ep for ep in entry_points().select(group=group) if ep.name == name]
    kind = "pose source" if group == POSE_SOURCES else "robot link"
    if not matches:
        known = ", ".join(sorted(available(group))) or "none installed"
        raise ProfileError(f"unknown {kind} driver {name!r}; installed: {known}")
    try:
        plugin = matches[0].load()
    except Exception as exc:  # a broken plugin must not take the daemon down with a traceback
        raise ProfileError(f"{kind} driver {name!r} ({matches[0].value}) failed to import: {exc}") from None
    if not isinstance(plugin, DriverPlugin):
        raise ProfileError(f"{kind} driver {name!r} ({matches[0].value}) is not a labctl DriverPlugin")
    require(f"{kind} driver {name!r}", *plugin.requires)
    return plugin


def validate_options(group: str, where: str, raw: dict) -> tuple[DriverPlugin, BaseModel]:
    """Validate one driver section of a profile; errors name ``where`` and the field."""
    plugin = load(group, str(raw.get("driver")))
    try:
        return plugin, plugin.options.model_validate(raw)
    except ValidationError as exc:
        lines = []
        for e in exc.errors():
            loc = ".".join([where, *(str(p) for p in e["loc"])])
            shown = repr(e.get("input"))
            lines.append(f"{loc} = {shown if len(shown) <= 80 else shown[:77] + '...'}: {e['msg']}")
        raise ProfileError("invalid driver options\n  " + "\n  ".join(lines)) from None
