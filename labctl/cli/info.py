"""``labctl check``, ``labctl drivers``, ``labctl profile schema|list``, ``labctl version``."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.markup import escape

from labctl import __version__
from labctl.errors import LabctlError
from labctl.profile import Profile
from labctl.cli.common import (
    app,
    bundled_profiles,
    console,
    fail_with,
    profile_app,
    resolve_profile,
)

@app.command()
def check(profile: Annotated[str, typer.Argument(help="Profile file or built-in name.")]) -> None:
    """Validate a profile; print it resolved (with defaults) and its formation graph."""
    from labctl.runtime.assembly import check_drivers

    try:
        p = resolve_profile(profile)
        check_drivers(p)
    except LabctlError as exc:
        raise fail_with(exc) from None
    console.print_json(p.model_dump_json())
    graph = p.graph()
    console.print(f"[bold]formation[/] (leader {graph.root}, tracks {p.robot(graph.root).trajectory.kind}):")
    stack = [(graph.root, 1)]  # depth first, without recursion: a formation may be a 500-robot chain
    while stack:
        name, depth = stack.pop()
        console.print("  " * min(depth, 40) + ("└─ " if depth else "") + name, markup=False)
        stack.extend((child, depth + 1) for child in reversed(graph.children[name]))
    console.print(f"[bold]pose source[/]: {p.drivers.pose_source.driver}")
    for name in graph.order:
        console.print(f"[bold]link[/] {name}: {p.link_section(name).driver} (body {escape(repr(p.body_of(name)))})")


@profile_app.command("schema")
def profile_schema() -> None:
    """Print the JSON Schema of profiles (for editor completion and validation)."""
    console.print_json(json.dumps(Profile.model_json_schema()))


@app.command()
def drivers() -> None:
    """List the installed pose-source and robot-link drivers (entry points)."""
    from labctl.runtime.registry import POSE_SOURCES, ROBOT_LINKS, available

    for group, label in ((POSE_SOURCES, "pose sources"), (ROBOT_LINKS, "robot links")):
        console.print(f"[bold]{label}[/] ({group}):")
        for name, target in sorted(available(group).items()):
            console.print(f"  {name:12s} [dim]{target}[/]")


@profile_app.command("list")
def profile_list() -> None:
    """List the built-in profiles."""
    for name, path in sorted(bundled_profiles().items()):
        console.print(f"{name}  [dim]{path}[/]")


@app.command()
def version() -> None:
    """Print the labctl version."""
    console.print(__version__)
