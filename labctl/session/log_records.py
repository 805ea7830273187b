"""The records of a session log, decoded and checked: the log half of reading a session.

Apart from :mod:`labctl.session.reader` (which adds session.json, the profile and the Session
object) so that reading a log imports only the MCAP scanner, the record checks and msgspec —
no numpy, no profile models: a replay reads its log in a child process while the parent
imports the tick (:mod:`labctl.session.replay_inputs`).
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labctl.gcpause import collector_paused
from labctl.session.files import LOG_FILE, read_log_bytes
from labctl.session.format import TOPIC_EVENT, TOPIC_FRAME, TOPIC_TICK, TOPIC_TRUTH
from labctl.session.mcap_scan import ChunkedLog, scan_messages
from labctl.session.record_checks import RecordError, decoder, verify_decoder

OWN_TOPICS = frozenset({TOPIC_TICK, TOPIC_FRAME, TOPIC_TRUTH, TOPIC_EVENT})
"""The topics read back; the Foxglove view of the formation is derived, not read."""


@dataclass
class LogRecords:
    """The readable records of a log, in log order (frames and truth by tick), and whether the
    readable part ended before the log did (``problem`` says where and why)."""

    ticks: list[dict[str, Any]] = field(default_factory=list)
    frames: dict[int, dict[str, Any]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    truth: dict[int, dict[str, Any]] = field(default_factory=dict)
    truncated: bool = False
    problem: str = ""


class Malformed(ValueError):
    """A decoded record does not have the fields and types the tools use."""


def log_messages(path: Path) -> Iterator[tuple[str, bytes | memoryview]]:
    """(topic, data) of every message: the fast scanner for labctl's logs (streamed or
    finalised), the generic ``mcap`` reader for chunks it cannot decompress."""
    buf = read_log_bytes(path.parent) if path.name == LOG_FILE else path.read_bytes()
    scanned = 0
    try:
        for topic, _, data in scan_messages(buf):
            scanned += 1
            yield topic, data
        return
    except ChunkedLog:
        if scanned:
            raise
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    for record in StreamReader(io.BytesIO(buf)).records:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            yield channels.get(record.channel_id, "?"), record.data


def read_log_records(log_path: Path, inputs_only: bool = False, lean: bool = False) -> LogRecords:
    """Every message of ``log_path`` decoded and checked (:mod:`labctl.session.record_checks`);
    the first that does not decode or check, or damage in the file, ends the readable part.

    With ``inputs_only`` the ticks' controller state (``robots``) and the simulation's truth are
    decoded and checked but not kept. ``lean`` (a verify's first look, see
    :mod:`labctl.session.replay_inputs`) decodes only what a verify keeps, leaving the rest
    unchecked: the same records as ``inputs_only`` for a log that reads whole, and no more than
    a first look for one that does not. SessionDamaged if the file is missing or unreadable.
    """
    out = LogRecords()
    ticks, frames, events, truth = out.ticks, out.frames, out.events, out.truth
    if lean:
        decoders = {topic: d.decode for topic in OWN_TOPICS if (d := verify_decoder(topic)) is not None}
    else:
        decoders = {topic: decoder(topic).decode for topic in OWN_TOPICS}
    with collector_paused():
        try:
            for topic, data in log_messages(log_path):
                decode = decoders.get(topic)
                if decode is None:
                    continue
                try:
                    record = decode(data)
                except RecordError as exc:
                    where = f"after tick {ticks[-1]['tick']}" if ticks else "before the first tick"
                    raise Malformed(f"{topic} record {where}: malformed: {exc}") from None
                if topic == TOPIC_TICK:
                    if inputs_only and not lean:
                        del record["robots"]
                    ticks.append(record)
                elif topic == TOPIC_FRAME:
                    frames[record["tick"]] = record
                elif topic == TOPIC_TRUTH:
                    if not inputs_only:
                        truth[record["tick"]] = record
                elif topic == TOPIC_EVENT:
                    events.append(record)
        except Exception as exc:  # any decoding failure ends the readable part; keep what came before
            out.truncated = True
            if isinstance(exc, Malformed):
                out.problem = str(exc)
            else:
                out.problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return out
