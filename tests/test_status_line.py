"""The terminal status line: units on every number, fitted to the width, the safety state always
shown; event lines in run time (tick × h), not the monotonic clock."""

from __future__ import annotations

import math
import re

import pytest

from labctl.runtime.operator import StatusLine, format_event, format_status
from labctl.runtime.safety import SafetyEvent
from labctl.runtime.tick_engine import TickStatsSnapshot

WIDTHS = (40, 80, 120, 200)
NUMBER = re.compile(r"[+-]\d+(?:\.\d+)?|(?<![\w.])\d+(?:\.\d+)?")  # not R12, p99
UNIT_AFTER = re.compile(r"^ (s|Hz|ms|mm|mrad)\b")


def stats(missed: int = 3) -> TickStatsSnapshot:
    return TickStatsSnapshot(
        ticks=532, missed=missed, late_over_threshold=1, late_threshold_s=1e-3, window=1000,
        lateness_median_s=40e-6, lateness_p99_s=0.21e-3, lateness_max_s=1.5e-3,
        compute_median_s=80e-6, compute_p99_s=0.3e-3, compute_max_s=0.9e-3,
    )


def formation(n: int) -> tuple[dict[str, tuple[float, float]], frozenset[str]]:
    """Errors of R1 (leader, e_x/e_y [m]) and R2..Rn (followers, e_d [m], e_α [rad])."""
    errors = {f"R{i + 1}": (0.0012 * (i + 1), -0.0345 if i else -0.0004) for i in range(n)}
    errors["R2"] = (math.nan, math.nan)  # out of view: no error to show
    return errors, frozenset(f"R{i + 1}" for i in range(1, n))


def line(n: int, safety: str) -> tuple[StatusLine, frozenset[str]]:
    errors, followers = formation(n)
    stopped: dict[str, frozenset[str]] = {}
    estop = None
    if safety == "estop":
        estop = "keyboard"
        stopped = {name: frozenset({"estop"}) for name in errors}
    elif safety == "stops":
        stopped = {f"R{i}": frozenset({"geofence", "stale_pose"}) for i in range(2, n + 1, 2)}
    s = StatusLine(2.66, 532, stats(), errors, stopped, estop, 199.7, "agents alive: R2 of R2, R3")
    return s, followers


def safety_shown(text: str, s: StatusLine) -> bool:
    if s.estop:
        return "E-STOP" in text
    if s.stopped:
        return "STOP" in text and (str(len(s.stopped)) in text or all(n in text for n in s.stopped))
    return "ok" in text


def assert_units(text: str) -> None:
    """Every number but the count of missed ticks, robot names and "+N robots" is followed by its unit."""
    for m in NUMBER.finditer(text):
        before = text[: m.start()]
        if before.endswith(("missed ", "STOP ", "STOPPED ")) or text[m.end():].startswith(" robot"):
            continue
        assert UNIT_AFTER.match(text[m.end():]), f"{m.group()!r} without a unit in {text!r}"


@pytest.mark.parametrize("safety", ["ok", "stops", "estop"])
@pytest.mark.parametrize("n", [3, 12])
@pytest.mark.parametrize("width", WIDTHS)
def test_fits_keeps_safety_and_units(width, n, safety):
    s, followers = line(n, safety)
    text = format_status(s, width, followers)
    assert len(text) <= width, (width, text)
    assert safety_shown(text, s), text
    assert text.startswith("t=2.66 s"), text
    assert_units(text)


def test_unlimited_width_shows_everything_with_units():
    s, followers = line(3, "stops")
    text = format_status(s, None, followers)
    for part in ("t=2.66 s", "late p99 0.210 ms", "missed 3", "199.7 Hz", "agents alive: R2 of R2, R3",
                 "R1 ex+1.2 mm ey-0.4 mm", "R2 ed n/a mm eα n/a mrad", "R3 ed+3.6 mm eα-34.5 mrad",
                 "STOPPED R2 (geofence+stale_pose)"):
        assert part in text, (part, text)
    assert_units(text)


def test_detail_dropped_in_priority_order():
    """Widening the line only ever adds detail: the source first to go, then the tick rate,
    then errors from the end of the formation, missed ticks, lateness."""
    s, followers = line(12, "ok")
    previous: list[str] = []
    order = ["late p99", "missed", "R1 ", "R2 ", "R5 ", "R12 ", " Hz", "agents alive"]
    seen_at = {}
    for width in range(20, 600):
        text = format_status(s, width, followers)
        assert len(text) <= width
        assert "safety ok" in text or text.endswith("| ok") or text == "ok" or " ok" in text
        for key in order:
            if key in text and key not in seen_at:
                seen_at[key] = width
        parts = text.split(" | ")
        assert all(p in parts for p in previous if not p.startswith("+") and p != "ok"), (previous, parts)
        previous = parts
    widths = [seen_at[k] for k in order]
    assert widths == sorted(widths), seen_at


def test_hidden_robots_are_counted():
    s, followers = line(12, "ok")
    text = format_status(s, 120, followers)
    shown = len(re.findall(r"\bR\d+ e", text))
    assert 0 < shown < 12
    assert f"+{12 - shown} robots" in text


def test_estop_survives_a_tiny_terminal():
    s, followers = line(12, "estop")
    assert "E-STOP" in format_status(s, 6, followers)
    assert "E-STOP" in format_status(s, 2, followers)  # wider than asked, never hidden


def test_event_in_run_time_not_monotonic_clock():
    e = SafetyEvent(532, 303.478, "estop", None, "keyboard")
    text = format_event(e, 0.005)
    assert text == "[estop] t=2.660 s (tick 532) all: keyboard"
    assert "303" not in text
