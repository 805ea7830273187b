"""What the operator sees and presses while a run ticks: the status line and the keys.

Both run on the daemon's loop between ticks and never touch the tick's state directly: keys
become requests (e-stop, clear, stop) that the next tick applies.
"""

from __future__ import annotations

import asyncio
import os
import sys
from dataclasses import dataclass
from typing import Callable, Mapping

from labctl.runtime.tick_engine import TickStatsSnapshot


@dataclass(frozen=True)
class StatusLine:
    """What the live status line shows (see :func:`format_status`)."""

    control_time_s: float
    ticks: int
    stats: TickStatsSnapshot
    errors: Mapping[str, tuple[float, float]]
    stopped: Mapping[str, frozenset[str]]
    estop: str | None
    tick_rate_hz: float
    source: str = ""


def format_status(s: StatusLine) -> str:
    """One line: time, tick rate, lateness p99, missed, per-robot error, safety state."""
    parts = [
        f"t={s.control_time_s:7.2f}s",
        f"{s.tick_rate_hz:6.1f} Hz",
        f"late p99 {s.stats.lateness_p99_s * 1e3:5.2f} ms",
        f"missed {s.stats.missed}",
    ]
    for name, (a, b) in s.errors.items():
        parts.append(f"{name} {a * 1e3:+6.1f}/{b * 1e3:+6.1f}")
    if s.source:
        parts.append(s.source)
    if s.estop:
        parts.append(f"E-STOP ({s.estop})")
    elif s.stopped:
        parts.append("stopped " + ", ".join(f"{n}({'+'.join(sorted(r))})" for n, r in s.stopped.items()))
    else:
        parts.append("safety ok")
    return " | ".join(parts)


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
