"""What a session is on disk, for whoever writes or reads one: the format's name and version,
the log's topics and their message models, how a run's end reads as a status, the session
error type, and the session folder itself (a fresh folder per run, its fsync, the versions that
shaped its numbers).

Kept apart from the recorder and the writer so that reading a session (``labctl replay``,
``ls``, reports) imports neither the MCAP writer nor the Foxglove views.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
from pathlib import Path

from labctl import __version__
from labctl.errors import LabctlError
from labctl.session.schemas import PoseFrame, SafetyEvent, SimTruth, Tick

FORMAT = "labctl-session"
FORMAT_VERSION = 1

TOPIC_FRAME = "/labctl/frame"
TOPIC_TICK = "/labctl/tick"
TOPIC_TRUTH = "/labctl/truth"
TOPIC_EVENT = "/labctl/event"

MODELS: dict[str, type] = {TOPIC_FRAME: PoseFrame, TOPIC_TICK: Tick, TOPIC_TRUTH: SimTruth, TOPIC_EVENT: SafetyEvent}
"""Topic → the message model (TypedDict) its messages are built with and read back by."""

LAYOUT_CHUNKED = "chunked (zstd), indexed"
LAYOUT_STREAMED = "unchunked (streamed)"
LAYOUT_CHUNKED_CUT = "chunked (zstd), cut by a write error (no index)"


class SessionError(LabctlError, ValueError):
    """A session folder cannot be written or read; the message says what and how much was readable."""


STATUS_BY_EXIT = {0: "completed", 1: "diverged", 2: "bad input", 3: "preflight failed", 4: "fault",
                  130: "interrupted", 143: "interrupted"}
STATUS_RECORDING = "recording"


def status_of(exit_code: object) -> str:
    """How a run ended, by its exit code: ``completed``, ``interrupted``, ``fault``, ..."""
    if type(exit_code) is not int:
        return "ended"
    return STATUS_BY_EXIT.get(exit_code, f"ended (exit {exit_code})")


def versions() -> dict[str, str]:
    """Versions of what shaped a run's numbers."""
    import numpy

    return {
        "labctl": __version__,
        "python": sys.version.split()[0],
        "numpy": numpy.__version__,
        "platform": platform_name(),
    }


def platform_name() -> str:
    """``platform.platform()`` without the ``uname -p`` process it starts on Linux (4–9 ms of a
    session's start, far more on a loaded machine): the same string wherever that processor
    name is the machine's or unknown, as Linux reports it."""
    u = os.uname()
    if u.sysname != "Linux":
        return platform.platform()
    libc, version = platform.libc_ver()
    return "-".join(part for part in (u.sysname, u.release, u.machine, "with", libc + version) if part)


def new_session_dir(root: Path, profile_name: str) -> Path:
    """A fresh folder ``root/<UTC time>-<profile>`` (suffixed if it exists), always directly in ``root``.

    SessionError for a name that is not one safe path component (``/``, NUL, ``..``) or whose
    folder would resolve outside ``root`` (a symlink); OSError if ``root`` cannot be created.
    """
    root = Path(root)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    leaf = f"{stamp}-{profile_name}"
    if not profile_name or "/" in profile_name or "\x00" in profile_name or profile_name in (".", ".."):
        raise SessionError(f"session name {profile_name!r}: not a safe folder name (no '/', NUL, '.' or '..')")
    root.mkdir(parents=True, exist_ok=True)
    inside = root.resolve()
    n = 1
    while True:
        path = root / (leaf if n == 1 else f"{leaf}-{n}")
        if path.resolve().parent != inside:
            raise SessionError(f"session name {profile_name!r}: its folder {path} would leave {root}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            n += 1


def fsync_dir(folder: Path) -> None:
    """Make a folder's new entries durable (after an atomic rename into it)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
