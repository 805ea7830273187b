"""What a sessions folder holds, folder by folder, damaged ones included.

Each folder is inspected without decoding most of its messages: session.json (bounded,
type-checked), profile.json (validated), the log's extent by its record framing, and the
reader's record checks (:mod:`labctl.session.record_checks`) on the log's *end records* only:
every record up to the first tick (if one is malformed the reader finds nothing readable) and the
last ``TAIL_RECORDS`` messages. So a listing of many long sessions stays fast (the framing pass
is ~1/4 of a full decode), and a log the reader would refuse or cut short at either end is
listed damaged, with the reader's reason. A malformed record in the middle is found only by
``check=True``, which decodes the whole log as ``labctl replay`` does. Durations come from the
log — first to last tick actually recorded — never from the profile or from what session.json
claims.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from labctl.session.files import LOG_FILE, META_FILE, PROFILE_FILE, SessionDamaged, log_extent, read_meta, read_profile
from labctl.session.format import STATUS_RECORDING, TOPIC_TICK, SessionError
from labctl.session.mcap_scan import LogExtent
from labctl.session.reader import faults_of, session_state

HEAD_RECORDS = 4096
"""At most this many messages before the first tick are checked (a simulation writes a block's truth first)."""
TAIL_RECORDS = 32
"""The last messages of the log checked by default (a few ticks with their frames and events)."""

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


class _EndRecords:
    """Collects (topic, data) of a log's messages during the extent's pass: all up to the first
    tick (at most ``HEAD_RECORDS``) in ``head``, the last ``TAIL_RECORDS`` of the rest in ``tail``."""

    def __init__(self) -> None:
        self.head: list[tuple[str, memoryview]] = []
        self.tail: collections.deque = collections.deque(maxlen=TAIL_RECORDS)
        self.append = self._head_append

    def _head_append(self, item: tuple[str, memoryview]) -> None:
        self.head.append(item)
        if item[0] == TOPIC_TICK or len(self.head) >= HEAD_RECORDS:
            self.append = self.tail.append  # the rest of the pass appends in C

    def clear(self) -> None:
        self.head.clear()
        self.tail.clear()
        self.append = self._head_append


def _first_malformed(records) -> str:
    """The reader's verdict on the first of ``records`` that its checks refuse ('' if none)."""
    from labctl.session.log_records import OWN_TOPICS
    from labctl.session.record_checks import RecordError, decoder

    for topic, data in records:
        if topic in OWN_TOPICS:
            try:
                decoder(topic).decode(data)
            except RecordError as exc:
                return f"{topic} record malformed: {exc}"
    return ""


def _read_verdict(folder: Path) -> tuple[str, int | None]:
    """The whole log read as ``labctl replay`` reads it: (its problem with the records, '' if
    none; the ticks it reads, None when every tick is readable)."""
    from labctl.session.log_records import Malformed, read_log_records

    try:
        records = read_log_records(folder / LOG_FILE, inputs_only=True)
    except (SessionDamaged, Malformed) as exc:
        return str(exc), None
    if not records.problem.startswith("/"):  # framing damage (or none): the extent reports it
        return "", None
    if not records.ticks:
        return f"{LOG_FILE}: corrupted log, nothing readable ({records.problem})", 0
    return f"{LOG_FILE}: readable part ends after {len(records.ticks)} ticks ({records.problem})", len(records.ticks)


def _record_problem(folder: Path, ends: _EndRecords, check: bool) -> tuple[str, int | None]:
    """What the reader would say about the log's records ('' if nothing) and how many ticks it
    reads (None: all): every record with ``check``; else the end records, and every record of a
    log whose last records are malformed (to say exactly where its readable part ends)."""
    if check:
        return _read_verdict(folder)
    problem = _first_malformed(ends.head)
    if problem:
        return f"{LOG_FILE}: corrupted log, nothing readable ({problem}, before the first tick)", 0
    if _first_malformed(ends.tail):
        return _read_verdict(folder)
    return "", None


def _readable_extent(extent: LogExtent, ticks: int) -> LogExtent:
    """``extent`` cut to its first ``ticks`` ticks (the last one's log time interpolated on the
    ticks' mean spacing: exact for a log written tick by tick)."""
    if ticks <= 0:
        return replace(extent, ticks=0, first_ns=None, last_ns=None)
    assert extent.first_ns is not None and extent.last_ns is not None  # extent.ticks > ticks > 0
    spacing = (extent.last_ns - extent.first_ns) / max(extent.ticks - 1, 1)
    return replace(extent, ticks=ticks, last_ns=extent.first_ns + round(spacing * (ticks - 1)))


def inspect_session(folder: Path, check: bool = False) -> SessionListing:
    """Inspect one session folder; never raises for what its files hold. ``check``: decode and
    check every record of the log as the reader does (slower), not only its end records."""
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
    ends = _EndRecords()
    try:
        extent = log_extent(folder, ends)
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
        problem, readable = _record_problem(folder, ends, check) if extent.ticks else ("", None)
        if problem:
            problems.append(problem)
        if readable is not None:
            extent = _readable_extent(extent, readable)
    if problems:
        state = STATE_FOREIGN if foreign and len(problems) == 1 else STATE_DAMAGED
        return SessionListing(folder, meta, state, problems, extent, tick_s)
    return SessionListing(folder, meta, session_state(meta), [], extent, tick_s)


def list_sessions(root: str | Path, check: bool = False) -> list[SessionListing]:
    """Every folder in ``root`` (sorted by name: oldest first), inspected (``check``: every
    record of each log, see :func:`inspect_session`); SessionError if ``root`` is not a readable folder."""
    root = Path(root)
    if not root.exists():
        raise SessionError(f"{root}: no such sessions folder")
    if not root.is_dir():
        raise SessionError(f"{root}: not a folder")
    try:
        folders = sorted(p for p in root.iterdir() if p.is_dir())
    except OSError as exc:
        raise SessionError(f"{root}: cannot be listed ({exc.strerror or exc})") from None
    return [inspect_session(f, check) for f in folders]
