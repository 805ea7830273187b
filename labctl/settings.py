"""``LABCTL_*`` environment settings: defaults for command-line options, read where the option is
parsed (typer's ``envvar=``) or, for the profile search path, where profiles are resolved.

A command-line option always wins over its variable; an empty variable counts as unset.
Standard library only: imported by ``labctl --help``.
"""

from __future__ import annotations

import os
from pathlib import Path

SESSIONS = "LABCTL_SESSIONS"
"""Default sessions folder (``--out`` of sim/run/agent, the folder ``labctl sessions`` lists)."""

PROFILE_PATH = "LABCTL_PROFILE_PATH"
"""Extra folders searched for profiles by name (``os.pathsep``-separated), before the built-in ones."""

LOG_LEVEL = "LABCTL_LOG_LEVEL"
"""Default ``--log-level`` (debug, info, warning, error)."""

KEEP_CPU_AWAKE = "LABCTL_KEEP_CPU_AWAKE"
"""Default ``--keep-cpu-awake`` of run/agent (auto, on, off)."""

DOCUMENTED: dict[str, str] = {
    SESSIONS: "sessions folder (default: sessions)",
    PROFILE_PATH: f"extra profile folders, '{os.pathsep}'-separated, searched by name before the built-in ones",
    LOG_LEVEL: "log level: debug, info, warning or error (default: warning)",
    KEEP_CPU_AWAKE: "--keep-cpu-awake of run/agent: auto, on or off",
}
"""Every variable with a one-line description, for ``labctl --help``."""

DEFAULT_SESSIONS = Path("sessions")


def profile_folders(environ: dict[str, str] | None = None) -> list[Path]:
    """The folders of ``LABCTL_PROFILE_PATH`` in order (empty entries skipped)."""
    raw = (os.environ if environ is None else environ).get(PROFILE_PATH, "")
    return [Path(part).expanduser() for part in raw.split(os.pathsep) if part.strip()]
