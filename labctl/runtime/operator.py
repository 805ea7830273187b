"""What the operator sees and presses while a run ticks: the status line and the keys.

Both run on the daemon's loop between ticks and never touch the tick's state directly: keys
become requests (e-stop, clear, stop) that the next tick applies.
"""

from __future__ import annotations

import asyncio
import math
import os
import sys
from dataclasses import dataclass
from typing import Callable, Collection, Mapping

from labctl.runtime.safety import SafetyEvent
from labctl.runtime.tick_engine import TickStatsSnapshot


@dataclass(frozen=True)
class StatusLine:
    """What the live status line shows (see :func:`format_status`): run time [s] (tick × h),
    ticks so far, tick statistics, per-robot errors (leader e_x, e_y [m]; follower e_d [m],
    e_α [rad]), robots stopped (name → reasons), the e-stop reason, tick rate [Hz] and the
    pose source's own status text."""

    control_time_s: float
    ticks: int
    stats: TickStatsSnapshot
    errors: Mapping[str, tuple[float, float]]
    stopped: Mapping[str, frozenset[str]]
    estop: str | None
    tick_rate_hz: float
    source: str = ""


SEPARATOR = " | "


def _safety_texts(s: StatusLine) -> list[str]:
    """The safety state, from the most to the least detailed wording (longest first)."""
    if s.estop:
        return [f"E-STOP ({s.estop})", "E-STOP"]
    if s.stopped:
        names = list(s.stopped)
        by_reasons: dict[str, list[str]] = {}
        for name, reasons in s.stopped.items():
            by_reasons.setdefault("+".join(sorted(reasons)), []).append(name)
        return [
            "STOPPED " + "; ".join(f"{', '.join(group)} ({why})" for why, group in by_reasons.items()),
            "STOPPED " + ", ".join(names),
            f"STOPPED {len(names)} robot{'s' if len(names) != 1 else ''}",
            f"STOP {len(names)}",
        ]
    return ["safety ok", "ok"]


def _number(v: float, scale: float, unit: str) -> str:
    return f"{v * scale:+.1f} {unit}" if math.isfinite(v) else f" n/a {unit}"


def _error_text(name: str, e: tuple[float, float], follower: bool) -> str:
    """``R3 ex+1.2 mm ey-0.4 mm`` (leader) or ``R2 ed+1.2 mm eα-3.4 mrad`` (follower)."""
    if follower:
        return f"{name} ed{_number(e[0], 1e3, 'mm')} eα{_number(e[1], 1e3, 'mrad')}"
    return f"{name} ex{_number(e[0], 1e3, 'mm')} ey{_number(e[1], 1e3, 'mm')}"


def _fits(parts: list[str], width: int | None) -> bool:
    return width is None or len(SEPARATOR.join(parts)) <= width


def format_status(s: StatusLine, width: int | None = None, followers: Collection[str] = ()) -> str:
    """One line of at most ``width`` columns (None: no limit), every number with its unit.

    Shown in this order: run time, safety state, tick lateness p99, missed ticks, tick rate,
    per-robot errors (``followers`` get e_d/e_α, the others e_x/e_y), the pose source's status.
    Detail is dropped in a fixed priority order when the width is short: the source status
    first, then the tick rate, then robots' errors from the end of the formation (``+N robots``
    says how many are hidden, when there is room for it), missed ticks, lateness, the run
    time. The safety state (e-stop, stopped robots or ok) is never dropped, only worded
    shorter: if even its shortest wording is wider than ``width`` it is returned all the same.
    """
    time_text = f"t={s.control_time_s:.2f} s"
    safety = _safety_texts(s)
    chosen = next((txt for txt in safety if _fits([time_text, txt], width)), None)
    if chosen is None:
        return next((txt for txt in safety if _fits([txt], width)), safety[-1])
    parts = [time_text, chosen]
    for text in (f"late p99 {s.stats.lateness_p99_s * 1e3:.3f} ms", f"missed {s.stats.missed}"):
        if not _fits(parts + [text], width):
            return SEPARATOR.join(parts)
        parts.append(text)
    rate = f"{s.tick_rate_hz:.1f} Hz"
    errors = [_error_text(n, e, n in followers) for n, e in s.errors.items()]
    shown = 0
    while shown < len(errors) and _fits(parts + errors[: shown + 1], width):
        shown += 1
    n_hidden = len(errors) - shown
    hidden = [f"+{n_hidden} robot{'s' if n_hidden > 1 else ''}"] if n_hidden else []
    if hidden and not _fits(parts + errors[:shown] + hidden, width):
        hidden = []
    every = shown == len(errors)
    if every and _fits(parts + [rate] + errors, width):
        parts.append(rate)
    parts += errors[:shown] + hidden
    if s.source and every and _fits(parts + [s.source], width):
        parts.append(s.source)
    return SEPARATOR.join(parts)


def format_event(e: SafetyEvent, tick_s: float) -> str:
    """``[estop] t=2.660 s (tick 532) all: keyboard``: run time tick × h [s], not the clock's."""
    return f"[{e.kind}] t={e.tick * tick_s:.3f} s (tick {e.tick}) {e.robot or 'all'}: {e.reason}"


async def keyboard_loop(estop: Callable[[str], None], clear: Callable[[str], None], stop: Callable[[str, int], None]) -> None:
    """'e' or space: e-stop; 'c': clear; 'q': stop the run (exit 0). Only on a terminal; the
    terminal's mode is restored however the loop ends."""
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()
    keys: asyncio.Queue[str] = asyncio.Queue(maxsize=64)

    def on_key() -> None:
        key = os.read(fd, 1).decode(errors="replace")
        if not keys.full():
            keys.put_nowait(key)

    tty.setcbreak(fd)
    loop.add_reader(fd, on_key)
    try:
        while True:
            key = await keys.get()
            if key in ("e", " "):
                estop("keyboard")
            elif key == "c":
                clear("keyboard")
            elif key == "q":
                stop("keyboard quit", 0)
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
