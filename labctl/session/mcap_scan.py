"""A fast, strict scanner for the unchunked MCAP logs labctl writes (MCAP spec, "Records").

Reading a 30 s session with the generic ``mcap`` stream reader costs more than replaying it;
this scanner walks the record framing (opcode u8, length u64 little-endian, content) over
one ``bytes`` buffer and yields the messages as memoryviews, with no per-record objects.

It accepts exactly what :class:`labctl.session.recorder.SessionRecorder` writes: header,
schemas, channels, messages, then data end and the summary section. A record it does not
expect in that layout, one that runs past the end of the file, or a file that ends before
its data end record (a recording that was cut: killed, still running, or truncated) ends the
readable part with :class:`McapDamage` saying where — the caller keeps what came before. A
chunked file (another writer) raises :class:`ChunkedLog` so the caller can fall back to the
generic reader. :func:`scan_extent` says how much a log holds without decoding a message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

from labctl.errors import LabctlError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_DATA_SECTION = frozenset({OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE})

_RECORD = struct.Struct("<BQ")  # opcode, content length [bytes]
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time [ns], publish time [ns]
_CHANNEL = struct.Struct("<HHI")  # channel id, schema id, topic length


class McapDamage(LabctlError):
    """The log cannot be read past ``offset`` [bytes]."""

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset


class ChunkedLog(LabctlError):
    """The log uses chunk records, which this scanner does not read."""


def scan_messages(buf: bytes) -> Iterator[tuple[str, int, memoryview]]:
    """(topic, log time [ns], message data) of every message of an unchunked MCAP log, in order.

    Stops at the data end record; raises McapDamage at the first record that does not fit, or
    at the end of a buffer that ends before its data end record.
    """
    if buf[: len(MAGIC)] != MAGIC:
        raise McapDamage("not an MCAP file (bad magic bytes)", 0)
    view = memoryview(buf)
    size = len(buf)
    topics: dict[int, str] = {}
    record_at, message_at = _RECORD.unpack_from, _MESSAGE.unpack_from
    pos = len(MAGIC)
    while pos < size:
        if pos + 9 > size:
            raise McapDamage(f"log ends inside a record header at byte {pos}", pos)
        opcode, length = record_at(buf, pos)
        start = pos + 9
        end = start + length
        if end > size:
            raise McapDamage(f"record at byte {pos} (opcode 0x{opcode:02x}, {length} bytes) runs past the end of the log", pos)
        if opcode == OP_MESSAGE:
            if length < _MESSAGE.size:
                raise McapDamage(f"message record at byte {pos} is too short ({length} bytes)", pos)
            channel, _, log_time, _ = message_at(buf, start)
            topic = topics.get(channel)
            if topic is None:
                raise McapDamage(f"message at byte {pos} names channel {channel}, which was never declared", pos)
            yield topic, log_time, view[start + _MESSAGE.size : end]
        elif opcode == OP_CHANNEL:
            if length < _CHANNEL.size:
                raise McapDamage(f"channel record at byte {pos} is too short ({length} bytes)", pos)
            channel, _, n = _CHANNEL.unpack_from(buf, start)
            if _CHANNEL.size + n > length:
                raise McapDamage(f"channel record at byte {pos} is malformed", pos)
            topics[channel] = bytes(view[start + _CHANNEL.size : start + _CHANNEL.size + n]).decode("utf-8", "replace")
        elif opcode in (OP_DATA_END, OP_FOOTER):
            return
        elif opcode == OP_CHUNK:
            raise ChunkedLog("chunked MCAP log")
        elif opcode not in _DATA_SECTION:
            raise McapDamage(f"unexpected record (opcode 0x{opcode:02x}) at byte {pos}", pos)
        pos = end
    raise McapDamage(f"log ends at byte {size} without its data end record (the recording was cut)", size)


@dataclass(frozen=True)
class LogExtent:
    """How much an unchunked log holds, by its record framing alone.

    ``ticks`` counts messages on the tick topic, ``first_ns``/``last_ns`` are the log times [ns]
    of the first and last of them (None without ticks); ``damage`` is empty when the log is
    whole (it reaches its data end record), else says where the readable part ends.
    """

    size: int
    messages: int
    ticks: int
    first_ns: int | None
    last_ns: int | None
    damage: str

    def duration_s(self, tick_s: float | None) -> float:
        """Control time [s] the recorded ticks span, first to last plus one tick of ``tick_s`` [s]
        (estimated from the spacing of the ticks when not known); 0 without ticks."""
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        span = max(self.last_ns - self.first_ns, 0) / 1e9
        if tick_s is None:
            tick_s = span / (self.ticks - 1) if self.ticks > 1 else 0.0
        return span + tick_s


def scan_extent(buf: bytes, tick_topic: str) -> LogExtent:
    """Messages, ticks on ``tick_topic`` and their first/last log time of an unchunked log;
    raises ChunkedLog for a chunked one. Never raises McapDamage: damage is reported in the result."""
    messages = ticks = 0
    first = last = None
    damage = ""
    try:
        for topic, log_time, _ in scan_messages(buf):
            messages += 1
            if topic == tick_topic:
                ticks += 1
                if first is None:
                    first = log_time
                last = log_time
    except McapDamage as exc:
        damage = str(exc)
    return LogExtent(len(buf), messages, ticks, first, last, damage)
