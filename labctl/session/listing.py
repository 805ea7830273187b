"""What a sessions folder holds, folder by folder, damaged ones included.

Each folder is inspected without decoding its messages: session.json (bounded, type-checked),
profile.json (validated) and the log's extent by its record framing, so a listing of many
long sessions stays fast. Durations come from the log — first to last tick actually recorded —
never from the profile or from what session.json claims.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labctl.session.files import LOG_FILE, META_FILE, PROFILE_FILE, SessionDamaged, log_extent, read_meta, read_profile
from labctl.session.format import STATUS_RECORDING, SessionError
from labctl.session.mcap_scan import LogExtent
from labctl.session.reader import faults_of, session_state

STATE_DAMAGED = "damaged"
STATE_NOT_A_SESSION = "not a session"
STATE_FOREIGN = "not readable here"
"""session.json of another format, or of a newer labctl (the detail says which)."""


@dataclass
class SessionListing:
    """One folder of a sessions folder: its checked metadata (None if unreadable), how its run
    ended (``state``), what is wrong with its files (``problems``) and its log's extent."""

    folder: Path
    meta: dict[str, Any] | None
    state: str
    problems: list[str] = field(default_factory=list)
    extent: LogExtent | None = None
    tick_s: float | None = None

    @property
    def duration_s(self) -> float | None:
        """Control time [s] of the readable log, first to last tick (None if the log is unreadable)."""
        return None if self.extent is None else self.extent.duration_s(self.tick_s)

    @property
    def faults(self) -> dict[str, int]:
        return {} if self.meta is None else faults_of(self.meta)

    @property
    def damaged(self) -> bool:
        return self.state == STATE_DAMAGED


def inspect_session(folder: Path) -> SessionListing:
    """Inspect one session folder; never raises for what its files hold."""
    names = (META_FILE, PROFILE_FILE, LOG_FILE)
    if not any((folder / n).exists() or (folder / n).is_symlink() for n in names):
        return SessionListing(folder, None, STATE_NOT_A_SESSION, [f"no {', '.join(names)}"])
    problems: list[str] = []
    meta = None
    foreign = False
    try:
        meta = read_meta(folder)
    except SessionDamaged as exc:
        problems.append(str(exc))
    except SessionError as exc:  # another format, or a newer labctl's
        problems.append(str(exc))
        foreign = True
    tick_s = meta.get("tick_s") if meta is not None else None
    try:
        profile = read_profile(folder)
        tick_s = profile.tick_s
    except SessionDamaged as exc:
        problems.append(str(exc))
    extent = None
    try:
        extent = log_extent(folder)
    except SessionDamaged as exc:
        problems.append(str(exc))
    finalized = meta is not None and meta.get("status") != STATUS_RECORDING
    if meta is not None and meta.get("recorder_error"):
        lost = meta.get("recorder_lost_ticks")
        problems.append(f"recording stopped: {meta['recorder_error']}" + (f" ({lost} ticks not written)" if lost else ""))
    if extent is not None:
        if extent.damage and (finalized or extent.damage.startswith("not an MCAP file")):
            problems.append(f"{LOG_FILE}: {extent.damage}")
        recorded = meta.get("ticks") if finalized else None
        if type(recorded) is int and recorded > extent.ticks:
            problems.append(f"{LOG_FILE} holds {extent.ticks} of the {recorded} ticks session.json says were recorded")
    if problems:
        state = STATE_FOREIGN if foreign and len(problems) == 1 else STATE_DAMAGED
        return SessionListing(folder, meta, state, problems, extent, tick_s)
    return SessionListing(folder, meta, session_state(meta), [], extent, tick_s)


def list_sessions(root: str | Path) -> list[SessionListing]:
    """Every folder in ``root`` (sorted by name: oldest first), inspected; SessionError if
    ``root`` is not a readable folder."""
    root = Path(root)
    if not root.exists():
        raise SessionError(f"{root}: no such sessions folder")
    if not root.is_dir():
        raise SessionError(f"{root}: not a folder")
    try:
        folders = sorted(p for p in root.iterdir() if p.is_dir())
    except OSError as exc:
        raise SessionError(f"{root}: cannot be listed ({exc.strerror or exc})") from None
    return [inspect_session(f) for f in folders]
