"""The CLI's conventions, apart from any one command: help texts shown as written (units in square
brackets kept, no ``<bool>`` on flags), usage errors as one line, ``--log-level``/``-v``/``-q``
wired to :mod:`logging`, and ``--json`` documents on stdout.

Imports nothing heavy: ``labctl --help`` loads this, typer and rich only.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape
from typer.core import TyperCommand, TyperGroup


def _tidy(command: Any) -> None:
    """Help of ``command`` and its parameters as plain text (rich markup off: ``[s]`` stays), flags
    without a type placeholder."""
    for attr in ("help", "short_help", "epilog"):
        text = getattr(command, attr, None)
        if text:
            setattr(command, attr, escape(text))
    for param in command.params:
        if getattr(param, "help", None):
            param.help = escape(param.help)
        _no_flag_placeholder(param)


def _no_flag_placeholder(param: Any) -> None:
    if (getattr(param, "is_bool_flag", False) or getattr(param, "count", False)) and param.metavar is None:
        param.metavar = ""


class _Plain:
    """Mixin for typer's command classes: see :func:`_tidy`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _tidy(self)

    def get_params(self, ctx: Any) -> list:
        params = super().get_params(ctx)  # type: ignore[misc]
        for param in params:  # --help and the completion options are added after __init__
            _no_flag_placeholder(param)
        return params


class LabctlCommand(_Plain, TyperCommand):
    """A labctl command (see :class:`_Plain`)."""


class LabctlGroup(_Plain, TyperGroup):
    """A labctl command group (see :class:`_Plain`)."""


class LabctlTyper(typer.Typer):
    """``typer.Typer`` whose groups and commands follow the conventions above."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("cls", LabctlGroup)
        kwargs.setdefault("rich_markup_mode", "rich")
        super().__init__(*args, **kwargs)

    def command(self, *args: Any, cls: Any = None, **kwargs: Any) -> Any:
        return super().command(*args, cls=cls or LabctlCommand, **kwargs)


class LogLevel(str, enum.Enum):
    debug = "debug"
    info = "info"
    warning = "warning"
    error = "error"


def log_level(level: LogLevel, verbose: int, quiet: bool) -> int:
    """The :mod:`logging` level: ``level``, lowered one step per ``-v``, raised to ERROR by ``-q``."""
    n = getattr(logging, level.value.upper())
    if verbose:
        n = max(logging.DEBUG, n - 10 * verbose)
    if quiet:
        n = max(n, logging.ERROR)
    return n


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (it may be replaced, e.g. in tests)."""

    @property  # type: ignore[override]
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def configure_logging(level: int) -> None:
    """Records of the ``labctl`` loggers (drivers included) at ``level`` and above, one line each on stderr."""
    logger = logging.getLogger("labctl")
    logger.setLevel(level)
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False


def errors_only() -> bool:
    """True when labctl logs errors only (``-q``, ``--log-level error``): progress bars stay off too."""
    return logging.getLogger("labctl").getEffectiveLevel() >= logging.ERROR


def plain(value: Any) -> Any:
    """``value`` as strict JSON data: NaN and ±inf → null, paths and enums → strings, tuples → lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return plain(value.item())
    return value


def emit_json(document: dict) -> None:
    """The command's one JSON document on stdout (strict JSON: no NaN)."""
    sys.stdout.write(json.dumps(plain(document), indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()



def examples(*commands: str, json_keys: str | None = None) -> str:
    """A command's help epilog: example command lines, then the keys of its ``--json`` document."""
    text = ("Example:" if len(commands) == 1 else "Examples:") + "".join(f"\n$ {c}" for c in commands)
    return text + (f"\n\n--json keys: {json_keys}" if json_keys else "")
