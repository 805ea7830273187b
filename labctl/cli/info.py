"""``labctl check``, ``labctl drivers``, ``labctl profile schema|list``, ``labctl version``."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape
from rich.table import Table

from labctl.cli.common import (
    JsonFlag,
    app,
    bundled_profiles,
    console,
    fail_with,
    human,
    known_profiles,
    profile_app,
    resolve_profile,
)
from labctl.cli.conventions import emit_json, examples
from labctl.errors import LabctlError

if TYPE_CHECKING:
    from labctl.stability import ProfileCertificate

CHECK_KEYS = ("profile", "formation", "pose_source", "links", "certificate", "security")
DRIVERS_KEYS = ("pose_sources", "robot_links")


@app.command(epilog=examples("labctl check paper-exp2-pi", "labctl check my-lab.yaml --json > resolved.json",
                                     json_keys=f"{', '.join(CHECK_KEYS)} (formation: leader, tracks, children, order; "
                                               "certificate: passed, limits, loops; security: per process role "
                                               "(run, and agent when agents.robots is set) its listeners, "
                                               "unauthenticated_beyond_loopback and refusal)."))
def check(
    profile: Annotated[str, typer.Argument(help="Profile file or profile name (labctl profile list).")],
    as_json: JsonFlag = False,
) -> None:
    """Validate a profile; print it resolved (with defaults), its formation graph and its loop certificate.

    The certificate (labctl.stability): per robot and channel, the closed-loop
    spectral radius and the gain, phase and delay margins of controller +
    observer + the profile's plant model (tick, motor lag, command delay),
    judged against the profile's certificate limits. Gain [dB]: how much more
    loop gain the loop takes; gain ↓ [dB]: how much less (loops with m ≥ 2
    extended states are conditionally stable), both judged against
    min_gain_margin_db. Exit 2 when a loop fails: sim, run and agent refuse
    such a profile unless --allow-uncertified.

    Security (labctl.security): exit 2 with run's (and agent's) refusal when a
    Zenoh listener would reach beyond loopback without authentication, so a
    profile that passes check is one that run and agent start.
    """
    from labctl.runtime.assembly import check_drivers
    from labctl.stability import UncertifiedLoopError, certify_profile

    try:
        p = resolve_profile(profile)
        check_drivers(p)
    except LabctlError as exc:
        raise fail_with(exc) from None
    cert = certify_profile(p)
    exposures = security_reviews(p)
    graph = p.graph()
    links = {name: p.link_section(name).driver for name in graph.order}
    if as_json:
        emit_json({
            "profile": json.loads(p.model_dump_json()),
            "formation": {"leader": graph.root, "tracks": p.robot(graph.root).trajectory.kind,
                          "children": {name: list(graph.children[name]) for name in graph.order}, "order": list(graph.order)},
            "pose_source": p.drivers.pose_source.driver,
            "links": links,
            "certificate": certificate_json(cert),
            "security": {role: {**e.record(), "refusal": e.refusal()} for role, e in exposures.items()},
        })
    out = human(as_json)
    if not as_json:
        out.print_json(p.model_dump_json())
    out.print(f"[bold]formation[/] (leader {graph.root}, tracks {p.robot(graph.root).trajectory.kind}):")
    stack = [(graph.root, 1)]  # depth first, without recursion: a formation may be a 500-robot chain
    while stack:
        name, depth = stack.pop()
        out.print("  " * min(depth, 40) + ("└─ " if depth else "") + name, markup=False)
        stack.extend((child, depth + 1) for child in reversed(graph.children[name]))
    out.print(f"[bold]pose source[/]: {p.drivers.pose_source.driver}")
    for name in graph.order:
        out.print(f"[bold]link[/] {name}: {links[name]} (body {escape(repr(p.body_of(name)))})")
    out.print(certificate_table(cert))
    for role, exposure in exposures.items():
        listeners = exposure.listeners
        beyond = sum(1 for l in listeners if l.beyond is not None)
        out.print(f"[bold]security[/] ({role}): {len(listeners)} listener(s), {beyond} beyond loopback")
    _security_outcome(exposures, as_json)
    refusal = cert.refusal()
    if refusal is not None:
        raise fail_with(UncertifiedLoopError(refusal))


def security_reviews(p) -> dict:
    """role → :class:`labctl.security.SecurityReview` of each process the profile starts:
    ``run``, and ``agent`` when ``agents.robots`` names robots for ``labctl agent``."""
    from labctl.security import review

    roles = ("run", "agent") if p.agents.robots else ("run",)
    return {role: review(p, role) for role in roles}


def _security_outcome(exposures: dict, as_json: bool) -> None:
    """Exit 2 with the refusal that ``labctl run`` / ``labctl agent`` would print (the same
    line), else the warnings they print at every start."""
    from labctl.cli.run import warn_insecure
    from labctl.security import InsecureSetupError

    refusals = [(role, e.refusal()) for role, e in exposures.items() if e.refusal() is not None]
    for _, refusal in refusals[:-1]:
        fail_with(InsecureSetupError(refusal))
    if refusals:
        raise fail_with(InsecureSetupError(refusals[-1][1]))
    if not as_json:
        for exposure in exposures.values():
            warn_insecure(exposure)


def certificate_json(cert: ProfileCertificate) -> dict:
    """The certificate as JSON data: verdict, limits, and per loop its gains, radius, margins and reasons."""
    loops = []
    for loop in cert.loops:
        row = {k: v for k, v in asdict(loop).items() if k != "gains"}
        row["gains"] = None if loop.gains is None else asdict(loop.gains)
        loops.append(row)
    return {"passed": cert.passed, "limits": cert.limits, "loops": loops}


def _margin(value: float, fmt: str) -> str:
    return "∞" if math.isinf(value) else format(value, fmt)


def _names(robots: list[str], shown: int = 6) -> str:
    return ", ".join(robots[:shown]) + (f", … ({len(robots) - shown} more)" if len(robots) > shown else "")


def certificate_table(cert: ProfileCertificate) -> Table:
    """One row per channel and gains (robots with the same loop share a row): radius, margins, verdict."""
    lim = cert.limits
    title = (f"Loop certificate (limits: ρ ≤ {lim['max_spectral_radius']:g}, gain ≥ {lim['min_gain_margin_db']:g} dB, "
             f"phase ≥ {lim['min_phase_margin_deg']:g}°, delay ≥ {lim['min_delay_margin_ticks']:g} ticks)")
    caption = ("gain: how much more loop gain (W̄², wheel-speed scale) before instability; gain ↓: how much less "
               "(loops with m ≥ 2 extended states are conditionally stable; ∞: none); delay: extra command delay tolerated")
    table = Table(title=escape(title), caption=escape(caption), header_style="bold")
    for col, right in (("robots", False), ("channel", False), ("gains", False), ("ρ", True), ("gain [dB]", True),
                       ("gain ↓ [dB]", True), ("phase [°]", True), ("delay [ms]", True), ("delay [ticks]", True),
                       ("crossover [Hz]", True), ("verdict", False)):
        table.add_column(escape(col), justify="right" if right else "left")
    rows: dict[tuple, list] = {}
    for loop in cert.loops:
        rows.setdefault((loop.channel, loop.gains), [loop, []])[1].append(loop.robot)
    for loop, robots in rows.values():
        table.add_row(
            escape(_names(robots)), loop.channel, escape(loop.gains.describe() if loop.gains else ""),
            f"{loop.spectral_radius:.4f}", _margin(loop.gain_margin_db, ".1f"), _margin(loop.gain_reduction_margin_db, ".1f"),
            _margin(loop.phase_margin_deg, ".1f"), _margin(loop.delay_margin_s * 1e3, ".1f"),
            _margin(loop.delay_margin_ticks, ".2f"), _margin(loop.crossover_hz, ".2f"),
            "[green]pass[/]" if loop.passed else f"[red]FAIL[/] {escape('; '.join(loop.reasons))}",
        )
    return table


@profile_app.command("schema", epilog=examples("labctl profile schema > profile.schema.json"))
def profile_schema() -> None:
    """Print the JSON Schema of profiles (for editor completion and validation)."""
    from labctl.profile import Profile

    console.print_json(json.dumps(Profile.model_json_schema()))


@app.command(epilog=examples("labctl drivers --json", json_keys=f"{', '.join(DRIVERS_KEYS)} (name → entry point)."))
def drivers(as_json: JsonFlag = False) -> None:
    """List the installed pose-source and robot-link drivers (entry points)."""
    from labctl.runtime.registry import POSE_SOURCES, ROBOT_LINKS, available

    groups = {"pose_sources": (POSE_SOURCES, "pose sources"), "robot_links": (ROBOT_LINKS, "robot links")}
    found = {key: dict(sorted(available(group).items())) for key, (group, _) in groups.items()}
    if as_json:
        emit_json(found)
    out = human(as_json)
    for key, (group, label) in groups.items():
        out.print(f"[bold]{label}[/] ({group}):")
        for name, target in found[key].items():
            out.print(f"  {name:12s} [dim]{target}[/]")


@profile_app.command("list", epilog=examples("LABCTL_PROFILE_PATH=~/lab/profiles labctl profile list"))
def profile_list() -> None:
    """List the profiles by name: LABCTL_PROFILE_PATH's folders first, then the built-in ones."""
    builtin = bundled_profiles()
    for name, path in sorted(known_profiles().items()):
        tag = "" if builtin.get(name) == path else " (LABCTL_PROFILE_PATH)"
        console.print(f"{name}  [dim]{escape(str(path))}{tag}[/]")


@app.command(epilog=examples("labctl version", "labctl --version"))
def version() -> None:
    """Print the labctl version."""
    from labctl import __version__

    console.print(__version__)
