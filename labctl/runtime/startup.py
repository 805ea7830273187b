"""Before the first tick: open the drivers, then wait (bounded) until every robot can start,
each phase raced against a stop request so that a driver stuck in ``open`` or a body never
tracked cannot hold the process past a SIGINT/SIGTERM.

A phase returns None when it succeeded, else one line saying what is wrong (the daemon exits 3
with it).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Awaitable, Callable, Collection, Iterable, Mapping

from labctl.runtime.ports import LinkHealth, PoseSource, RobotLink

POLL_S = 0.05
"""Pre-flight looks at the bodies and links this often [s]."""
CANCEL_WAIT_S = 0.2
"""A phase cancelled by a stop request gets this long [s] to unwind before it is left behind."""


async def open_drivers(
    source: PoseSource, links: Iterable[RobotLink], then: Callable[[], Awaitable[None]] | None = None
) -> str | None:
    """Start the pose source, open every link in turn, then ``then()`` (more resources); what failed, or None."""
    try:
        await source.start()
        for link in links:
            await link.open()
        if then is not None:
            await then()
    except Exception as exc:  # any driver failure at open is a pre-flight failure, reported by name
        return f"could not open drivers: {exc}"
    return None


async def unless_stopped(phase: Awaitable[str | None], stop: asyncio.Event, reason: Callable[[], str]) -> str | None:
    """Run an opening phase unless ``stop`` is set first: then the phase is cancelled at once and
    ``reason()`` (the stop's) is returned."""
    work = asyncio.ensure_future(phase)
    stopped = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({work, stopped}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopped.cancel()
    if work.done():
        return work.result()
    work.cancel()
    with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError, Exception):
        await asyncio.wait_for(work, CANCEL_WAIT_S)
    return reason()


def needed_bodies(names: Iterable[str], leader_of: Mapping[str, str | None]) -> list[str]:
    """The robots that must be tracked: ``names`` and each one's leader that is not among them."""
    names = list(names)
    outside = [leader for n in names if (leader := leader_of[n]) is not None and leader not in names]
    return names + outside


def start_problems(
    needed: Iterable[str],
    tracked: Collection[str],
    health: Mapping[str, LinkHealth],
    others: Iterable[str],
    body_of: Callable[[str], str],
) -> list[str]:
    """What keeps the run from starting: robots in ``needed`` not ``tracked`` (named with their
    mocap body), links whose ``health`` is down, and the ``others`` found by extra checks."""
    problems = []
    missing = [n for n in needed if n not in tracked]
    if missing:
        problems.append("not tracked: " + ", ".join(f"{n} (body {body_of(n)!r})" for n in missing))
    down = {n: h for n, h in health.items() if not h.up}
    if down:
        problems.append("links down: " + ", ".join(f"{n} ({h.detail})" for n, h in down.items()))
    problems.extend(others)
    return problems


async def preflight(
    needed: list[str],
    tracked: Callable[[], Collection[str]],
    links: Mapping[str, RobotLink],
    checks: Iterable[Callable[[], str | None]],
    body_of: Callable[[str], str],
    timeout_s: float,
) -> str | None:
    """Wait until nothing in :func:`start_problems` is left (None), or ``timeout_s`` [s] passes
    (what is still missing)."""
    checks = list(checks)
    deadline = time.monotonic() + timeout_s
    while True:
        health = {n: link.health() for n, link in links.items()}
        others = [problem for check in checks if (problem := check()) is not None]
        problems = start_problems(needed, tracked(), health, others, body_of)
        if not problems:
            return None
        if time.monotonic() >= deadline:
            return f"pre-flight failed after {timeout_s:g} s: " + "; ".join(problems)
        await asyncio.sleep(POLL_S)
