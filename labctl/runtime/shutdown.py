"""After the last tick: a stop command to every robot, then links, pose source and extras
closed concurrently under one deadline (:data:`SHUTDOWN_BUDGET_S`); what did not close in time
is abandoned and named."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Awaitable, Callable, Iterable, Mapping

from labctl.runtime.ports import RobotCommand, RobotLink

SHUTDOWN_BUDGET_S = 1.5
"""Closing every link, the pose source and the run's extra resources together takes at most
this long [s]; whatever has not closed by then is abandoned and named in the outcome (the
robots already got their stop command). It leaves room inside the 2 s a stopped run has to
exit in for the session to be finalised."""
ABANDON_WAIT_S = 0.1
"""Abandoned closers get this long [s] to unwind after their cancellation."""


def stop_every_link(links: Iterable[RobotLink], k: int, h: float) -> None:
    """A stop command for tick ``k`` (period ``h`` [s]) on every link; a link that raises is skipped."""
    command = RobotCommand(k, k * h, 0.0, 0.0, 0.0, 0.0, stop=True)
    for link in links:
        with contextlib.suppress(Exception):
            link.stop(command)


async def close_within(
    closers: Mapping[str, Callable[[], Awaitable[object]]],
    interrupted: asyncio.Event,
    budget_s: float | None = None,
) -> list[str]:
    """Run every closer (what → ``close``) concurrently until all are done, ``budget_s`` [s]
    (default :data:`SHUTDOWN_BUDGET_S`) passes or ``interrupted`` is set (a second stop request);
    the problems, one line each."""
    budget_s = SHUTDOWN_BUDGET_S if budget_s is None else budget_s
    tasks: dict[asyncio.Future, str] = {}
    problems = []
    for what, close in closers.items():
        try:
            tasks[asyncio.ensure_future(close())] = what
        except Exception as exc:  # closing must go on for the others whatever one does
            problems.append(f"{what}: {exc!r}")
    if not tasks:
        return problems
    waiting = asyncio.ensure_future(interrupted.wait())
    try:
        closing = set(tasks)
        deadline = time.monotonic() + budget_s
        while closing and not waiting.done() and (left := deadline - time.monotonic()) > 0:
            _, closing = await asyncio.wait(closing | {waiting}, timeout=left, return_when=asyncio.FIRST_COMPLETED)
            closing.discard(waiting)
    finally:
        waiting.cancel()
    done = {t for t in tasks if t.done()}
    pending = set(tasks) - done
    why = "a second stop request" if interrupted.is_set() else f"{budget_s:g} s"
    for task in pending:
        task.cancel()
        problems.append(f"{tasks[task]}: did not close before {why} (abandoned)")
    for task in done:
        if not task.cancelled() and task.exception() is not None:
            problems.append(f"{tasks[task]}: {task.exception()!r}")
    if pending:
        await asyncio.wait(pending, timeout=ABANDON_WAIT_S)
    return problems
