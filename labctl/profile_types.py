"""Bounded field types of profiles: every number finite and in a stated range, every name safe.

The ranges are sanity bounds, wide enough for any lab experiment and narrow enough that no
value can overflow, hang or exhaust memory downstream (the simulator, the observers' design,
the run log). Units: SI — metres, seconds, radians, rad/s.
"""

from __future__ import annotations

import math
import re
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

MAX_ROBOTS = 5000  # formations up to thousands (the array tick; benchmarks/bench_tick_scale.py runs 3000)
MAX_DURATION_S = 86400.0  # 24 h: the run log spills to disk and metrics go block by block (bounded memory)
MIN_TICK_S = 1e-4
MAX_TICK_S = 0.1
MAX_ROBOT_TICKS = 100_000_000  # robots x ticks of one run (its spilled run log: 176 bytes each on disk, ~17.6 GB)
MAX_SEED = 2**32 - 1
MAX_COORDINATE_M = 1000.0
MAX_ANGLE_RAD = 4 * math.pi
MAX_PERIOD_S = 1e5
MAX_NAME_CHARS = 64
MAX_DESCRIPTION_CHARS = 2000


def bounded(low: float, high: float, *, low_open: bool = False) -> object:
    """A finite float in [low, high] (or (low, high] with ``low_open``)."""
    if low_open:
        return Annotated[float, Field(gt=low, le=high, allow_inf_nan=False)]
    return Annotated[float, Field(ge=low, le=high, allow_inf_nan=False)]


def positive(high: float) -> object:
    """A finite float in (0, high]."""
    return bounded(0.0, high, low_open=True)


Coordinate = bounded(-MAX_COORDINATE_M, MAX_COORDINATE_M)
Angle = bounded(-MAX_ANGLE_RAD, MAX_ANGLE_RAD)
Period = bounded(0.1, MAX_PERIOD_S)
Point = tuple[Coordinate, Coordinate]
Seed = Annotated[int, Field(ge=0, le=MAX_SEED)]
Gain = positive(100.0)
Bandwidth = positive(1e4)
Fraction = bounded(0.0, 1.0)

_PROFILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_ROBOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_BODY_NAME = re.compile(r"[^\x00-\x1f\x7f/\\]{1,64}")
_TEXT_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")


def _shown(value: str) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _safe_name(pattern: re.Pattern, what: str, allowed: str, why: str = "") -> AfterValidator:
    """A validator refusing names that do not fully match ``pattern``."""

    def check(value: str) -> str:
        if not pattern.fullmatch(value):
            raise ValueError(
                f"{what} {_shown(value)}: expected 1-{MAX_NAME_CHARS} {allowed}, starting with a letter or digit{why}"
            )
        return value

    return AfterValidator(check)


def _body_name(value: str) -> str:
    if not _BODY_NAME.fullmatch(value) or value in (".", ".."):
        raise ValueError(
            f"body name {_shown(value)}: expected 1-{MAX_NAME_CHARS} printable characters without '/', '\\' "
            "or control characters, not '.' or '..'"
        )
    return value


def _text(value: str) -> str:
    bad = _TEXT_CONTROL.search(value)
    if bad:
        raise ValueError(f"text {_shown(value)} contains the control character U+{ord(bad.group()):04X}; "
                         "expected printable text (tabs and new lines allowed)")
    return value


ProfileName = Annotated[str, _safe_name(_PROFILE_NAME, "name", "letters, digits, '.', '_' or '-'",
                                         " (a safe file name: it names the session folder)")]
RobotName = Annotated[str, _safe_name(_ROBOT_NAME, "robot name", "letters, digits, '_' or '-'")]
DriverName = Annotated[str, _safe_name(_PROFILE_NAME, "driver name", "letters, digits, '.', '_' or '-'")]
BodyName = Annotated[str, AfterValidator(_body_name)]
Text = Annotated[str, Field(max_length=MAX_DESCRIPTION_CHARS), AfterValidator(_text)]


class StrictModel(BaseModel):
    """Frozen, and every unknown field is an error."""

    model_config = ConfigDict(extra="forbid", frozen=True)
