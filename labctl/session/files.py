"""The files of a session folder, read without trusting them.

Every JSON file is read with a size bound, decoded as strict UTF-8 and parsed with bounded
depth; ``session.json`` is type-checked field by field; the log is measured by its record
framing (:func:`labctl.session.mcap_scan.scan_extent`). Each failure is a
:class:`SessionDamaged` (a session whose files are damaged: the tools exit 1) or a plain
:class:`SessionError` (not a session, or one from a newer labctl: exit 2), naming the file,
the field and what was expected.
"""

from __future__ import annotations

import io
import json
import math
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labctl.session.format import FORMAT, FORMAT_VERSION, TOPIC_TICK, SessionError
from labctl.session.mcap_scan import ChunkedLog, LogExtent, scan_extent

if TYPE_CHECKING:
    from labctl.profile import Profile

META_FILE, PROFILE_FILE, LOG_FILE = "session.json", "profile.json", "log.mcap"
JSON_LIMIT_BYTES = 4 << 20
"""session.json and profile.json are a few kB; anything over 4 MiB is not one of ours."""


class SessionDamaged(SessionError):
    """A session folder whose files are missing, unreadable or inconsistent; says what is readable."""


def _read_regular(path: Path, limit: int | None) -> bytes:
    """Up to ``limit`` bytes (all if None) of a regular file — never a FIFO or device, which
    could block or never end; SessionDamaged naming the file and why it cannot be read."""
    require_regular(path)
    try:
        with open(path, "rb") as f:
            return f.read() if limit is None else f.read(limit)
    except OSError as exc:
        raise SessionDamaged(f"{path.name} cannot be read ({exc.strerror or exc})") from None


def require_regular(path: Path) -> None:
    """SessionDamaged unless ``path`` is a regular file (naming what it is instead)."""
    name = path.name
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise SessionDamaged(f"{name} is missing") from None
    except OSError as exc:
        raise SessionDamaged(f"{name} cannot be read ({exc.strerror or exc})") from None
    if stat.S_ISDIR(mode):
        raise SessionDamaged(f"{name} is a folder, not a file")
    if not stat.S_ISREG(mode):
        raise SessionDamaged(f"{name} is not a regular file (a device, pipe or socket)")


def read_json_file(path: Path, limit: int = JSON_LIMIT_BYTES) -> Any:
    """The JSON value in ``path``; SessionDamaged naming the file and why it cannot be read."""
    name = path.name
    raw = _read_regular(path, limit + 1)
    if len(raw) > limit:
        raise SessionDamaged(f"{name} is larger than {limit >> 20} MiB: not a labctl file")
    if not raw:
        raise SessionDamaged(f"{name} is empty (0 bytes)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionDamaged(f"{name} is not UTF-8 text (binary data at byte {exc.start})") from None
    try:
        return json.loads(text)
    except RecursionError:
        raise SessionDamaged(f"{name} is nested too deeply to be a labctl file") from None
    except ValueError as exc:
        raise SessionDamaged(f"{name} is not valid JSON ({exc})") from None


def _is_int(v: object) -> bool:
    return type(v) is int


def _is_number(v: object) -> bool:
    return type(v) in (int, float) and math.isfinite(v)


def _is_names(v: object) -> bool:
    return type(v) is list and all(type(x) is str for x in v)


def _is_counts(v: object) -> bool:
    return type(v) is dict and all(type(k) is str and type(n) is int and n >= 0 for k, n in v.items())


_TEXT = ("kind", "profile", "controller", "status", "reason", "created_utc", "finalized_utc", "mode",
         "leader_chain", "robot", "recorder_error")
_NAMES = ("robots", "controlled", "agents")
_COUNTS = ("ticks", "frames", "first_tick", "last_tick", "recorder_drops", "recorder_lost_ticks")
_NUMBERS = ("planned_duration_s", "recorded_duration_s")
_OBJECTS = ("versions", "metrics", "ticks_stats", "rejections", "telemetry_drops", "bus_drops")
_EXPECTED = {"text": "text", "names": "a list of names", "count": "a whole number ≥ 0",
             "number": "a finite number", "object": "an object", "faults": "an object of cause: count ≥ 0"}


def _field_problem(meta: dict[str, Any]) -> str:
    """The first field of a session.json mapping with the wrong type, described; '' if none."""
    checks: list[tuple[str, str, bool]] = []
    for key in _TEXT:
        checks.append((key, "text", type(meta.get(key)) is str))
    for key in _NAMES:
        checks.append((key, "names", _is_names(meta.get(key))))
    for key in _COUNTS:
        checks.append((key, "count", _is_int(meta.get(key)) and meta[key] >= 0))
    for key in _NUMBERS:
        checks.append((key, "number", _is_number(meta.get(key))))
    for key in _OBJECTS:
        checks.append((key, "object", type(meta.get(key)) is dict))
    checks.append(("faults", "faults", _is_counts(meta.get("faults"))))
    for key, kind, ok in checks:
        if key in meta and meta[key] is not None and not ok:
            return f"field {key!r} is {_short(meta[key])}, expected {_EXPECTED[kind]}"
    if "exit_code" in meta and not _is_int(meta["exit_code"]):
        return f"field 'exit_code' is {_short(meta['exit_code'])}, expected a whole number"
    tick_s = meta.get("tick_s")
    if tick_s is not None and not (_is_number(tick_s) and tick_s > 0):
        return f"field 'tick_s' is {_short(tick_s)}, expected a period > 0 [s]"
    return ""


def _short(v: object) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def read_meta(folder: Path) -> dict[str, Any]:
    """session.json of ``folder``, type-checked. SessionError if it is not a labctl session (or a
    newer one), SessionDamaged if it is missing, unreadable or has a field of the wrong type."""
    meta = read_json_file(folder / META_FILE)
    if type(meta) is not dict:
        raise SessionDamaged(f"{META_FILE} holds {type(meta).__name__ if meta is not None else 'null'}, expected an object of fields")
    if meta.get("format") != FORMAT:
        raise SessionError(f"{folder / META_FILE}: not a labctl session (format is {_short(meta.get('format'))})")
    version = meta.get("format_version")
    if not _is_int(version):
        raise SessionDamaged(f"{META_FILE}: field 'format_version' is {_short(version)}, expected a whole number")
    if version > FORMAT_VERSION:
        labctl = meta.get("versions", {}).get("labctl", "?") if type(meta.get("versions")) is dict else "?"
        raise SessionError(
            f"{folder}: session format version {version} was written by a newer labctl ({_short(labctl)}); "
            f"this labctl reads format versions up to {FORMAT_VERSION} — upgrade labctl"
        )
    problem = _field_problem(meta)
    if problem:
        raise SessionDamaged(f"{META_FILE}: {problem}")
    return meta


def read_profile(folder: Path) -> Profile:
    """The recorded (resolved) profile; SessionDamaged if it is missing or invalid."""
    from labctl.profile import parse_profile  # here: reading a log (a replay's reader child) needs no profile models

    data = read_json_file(folder / PROFILE_FILE)
    try:
        return parse_profile(data, PROFILE_FILE)
    except (ValueError, RecursionError) as exc:
        raise SessionDamaged(f"the recorded profile cannot be used ({exc})") from None


def read_log_bytes(folder: Path) -> bytes:
    """The whole of log.mcap (a regular file); SessionDamaged if missing or unreadable."""
    return _read_regular(folder / LOG_FILE, None)


def log_extent(folder: Path, tail=None) -> LogExtent:
    """How much log.mcap holds (ticks, their first/last log time, where damage starts);
    SessionDamaged if the file is missing or cannot be read at all. ``tail``: as for
    :func:`~labctl.session.mcap_scan.scan_extent` (left empty for a chunked log)."""
    buf = read_log_bytes(folder)
    if not buf:
        return LogExtent(0, 0, 0, None, None, "log is empty (0 bytes)")
    try:
        return scan_extent(buf, TOPIC_TICK, tail)
    except ChunkedLog:
        if tail is not None:
            tail.clear()
        return _chunked_extent(buf)


def _chunked_extent(buf: bytes) -> LogExtent:
    """The extent of a chunked log (another writer), through the generic reader."""
    from mcap.records import Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    messages = ticks = 0
    first = last = None
    damage = "log ends without its data end record (the recording was cut)"
    try:
        for record in StreamReader(io.BytesIO(buf)).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                messages += 1
                if topics.get(record.channel_id) == TOPIC_TICK:
                    ticks += 1
                    first = record.log_time if first is None else first
                    last = record.log_time
            elif isinstance(record, DataEnd):
                damage = ""
                break
    except Exception as exc:  # the generic reader raises many kinds on damage; the prefix stands
        damage = f"{type(exc).__name__}: {exc}"
    return LogExtent(len(buf), messages, ticks, first, last, damage)
