"""A fast, strict scanner for the MCAP logs labctl writes (MCAP spec, "Records"), in both layouts.

Reading a 30 s session with the generic ``mcap`` stream reader costs more than replaying it;
this scanner walks the record framing (opcode u8, length u64 little-endian, content) over
one ``bytes`` buffer and yields the messages as memoryviews, with no per-record objects.

It accepts exactly what :class:`labctl.session.recorder.SessionRecorder` writes:

* while recording (and after a crash): header, schemas, channels, messages, unchunked;
* after a clean close: header, then chunks (uncompressed, zstd or lz4; each holding schemas,
  channels and messages) each followed by its message indexes, then data end, summary, footer.

A record it does not expect in these layouts, one that runs past the end of the file, or a
file that ends before its data end record (a recording that was cut: killed, still running,
or truncated) ends the readable part with :class:`McapDamage` saying where — the caller keeps
what came before. A chunk in a compression it cannot read raises :class:`ChunkedLog` so the
caller can fall back to the generic reader. :func:`scan_extent` says how much a log holds.
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from labctl.errors import LabctlError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_DATA_END = 0x07, 0x0F
_DATA_SECTION = frozenset({OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_MESSAGE_INDEX})
_IN_CHUNK = frozenset({OP_SCHEMA, OP_CHANNEL, OP_MESSAGE})

_RECORD = struct.Struct("<BQ")  # opcode, content length [bytes]
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time [ns], publish time [ns]
_CHANNEL = struct.Struct("<HHI")  # channel id, schema id, topic length
_CHUNK = struct.Struct("<QQQII")  # start, end time [ns], uncompressed size, crc, compression length
_CHUNK_LIMIT = 256 << 20
"""Largest uncompressed chunk [bytes] read (labctl writes 64 KiB): a larger claim is damage."""


class McapDamage(LabctlError):
    """The log cannot be read past ``offset`` [bytes]."""

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset


class ChunkedLog(LabctlError):
    """The log has chunks in a compression this scanner does not read."""


def _decompress(compression: str, data: memoryview, size: int, pos: int) -> bytes | memoryview:
    """A chunk's records; McapDamage if they do not decompress to ``size`` bytes."""
    if size > _CHUNK_LIMIT:
        raise McapDamage(f"chunk at byte {pos} claims {size} bytes, more than a labctl chunk holds", pos)
    if compression == "":
        out: bytes | memoryview = data
    elif compression == "zstd":
        import zstandard

        try:
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise McapDamage(f"chunk at byte {pos} does not decompress: {exc}", pos) from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.decompress(bytes(data))
        except RuntimeError as exc:
            raise McapDamage(f"chunk at byte {pos} does not decompress: {exc}", pos) from None
    else:
        raise ChunkedLog(f"chunk at byte {pos} is compressed with {compression!r}")
    if len(out) != size:
        raise McapDamage(f"chunk at byte {pos} holds {len(out)} bytes, its header says {size}", pos)
    return out


def scan_records(buf: bytes) -> Iterator[tuple[int, int, int, int, memoryview, int]]:
    """(channel id, sequence, log time [ns], publish time [ns], data, offset [bytes]) of every
    message and channel record, in file order; a channel record comes as ``(-1, 0, 0, 0,
    content, offset)`` (see :func:`channel_of`). ``offset`` is the record's (or its chunk's)
    position in the file. Stops at the data end record; raises McapDamage as described above.
    """
    if buf[: len(MAGIC)] != MAGIC:
        raise McapDamage("not an MCAP file (bad magic bytes)", 0)
    view = memoryview(buf)
    size = len(buf)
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
            channel, sequence, log_time, publish_time = message_at(buf, start)
            yield channel, sequence, log_time, publish_time, view[start + _MESSAGE.size : end], pos
        elif opcode == OP_CHANNEL:
            yield -1, 0, 0, 0, view[start:end], pos
        elif opcode == OP_CHUNK:
            yield from _chunk_records(view[start:end], pos)
        elif opcode in (OP_DATA_END, OP_FOOTER):
            return
        elif opcode not in _DATA_SECTION:
            raise McapDamage(f"unexpected record (opcode 0x{opcode:02x}) at byte {pos}", pos)
        pos = end
    raise McapDamage(f"log ends at byte {size} without its data end record (the recording was cut)", size)


def _chunk_records(content: memoryview, pos: int) -> Iterator[tuple[int, int, int, int, memoryview, int]]:
    """The message and channel records of one chunk whose record starts at byte ``pos``."""
    if len(content) < _CHUNK.size:
        raise McapDamage(f"chunk record at byte {pos} is too short", pos)
    _, _, size, _, n = _CHUNK.unpack_from(content, 0)
    at = _CHUNK.size
    if at + n + 8 > len(content):
        raise McapDamage(f"chunk record at byte {pos} is malformed", pos)
    compression = bytes(content[at : at + n]).decode("ascii", "replace")
    (length,) = struct.unpack_from("<Q", content, at + n)
    at += n + 8
    if at + length != len(content):
        raise McapDamage(f"chunk record at byte {pos} is malformed", pos)
    records = _decompress(compression, content[at:], size, pos)
    view = memoryview(records)
    record_at, message_at = _RECORD.unpack_from, _MESSAGE.unpack_from
    inner = 0
    while inner < size:
        if inner + 9 > size:
            raise McapDamage(f"chunk at byte {pos} ends inside a record header", pos)
        opcode, length = record_at(records, inner)
        start = inner + 9
        end = start + length
        if end > size:
            raise McapDamage(f"chunk at byte {pos} holds a record that runs past its end", pos)
        if opcode == OP_MESSAGE:
            if length < _MESSAGE.size:
                raise McapDamage(f"chunk at byte {pos} holds a message record that is too short", pos)
            channel, sequence, log_time, publish_time = message_at(records, start)
            yield channel, sequence, log_time, publish_time, view[start + _MESSAGE.size : end], pos
        elif opcode == OP_CHANNEL:
            yield -1, 0, 0, 0, view[start:end], pos
        elif opcode not in _IN_CHUNK:
            raise McapDamage(f"chunk at byte {pos} holds an unexpected record (opcode 0x{opcode:02x})", pos)
        inner = end


def channel_of(record: memoryview, pos: int = 0) -> tuple[int, str]:
    """(channel id, topic) of a channel record's content; McapDamage if malformed."""
    if len(record) < _CHANNEL.size:
        raise McapDamage(f"channel record near byte {pos} is too short ({len(record)} bytes)", pos)
    channel, _, n = _CHANNEL.unpack_from(record, 0)
    if _CHANNEL.size + n > len(record):
        raise McapDamage(f"channel record near byte {pos} is malformed", pos)
    return channel, bytes(record[_CHANNEL.size : _CHANNEL.size + n]).decode("utf-8", "replace")


def scan_messages(buf: bytes) -> Iterator[tuple[str, int, memoryview]]:
    """(topic, log time [ns], message data) of every message of a labctl MCAP log, in order.

    Stops at the data end record; raises McapDamage at the first record that does not fit, or
    at the end of a buffer that ends before its data end record.
    """
    topics: dict[int, str] = {}
    for channel, _, log_time, _, data, pos in scan_records(buf):
        if channel < 0:
            cid, topic = channel_of(data, pos)
            topics[cid] = topic
            continue
        topic = topics.get(channel)
        if topic is None:
            raise McapDamage(f"message at byte {pos} names channel {channel}, which was never declared", pos)
        yield topic, log_time, data


@dataclass(frozen=True)
class LogExtent:
    """How much a log holds, by its record framing alone (chunks are decompressed, not decoded).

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


def scan_extent(buf: bytes, tick_topic: str, tail: collections.deque | None = None) -> LogExtent:
    """Messages, ticks on ``tick_topic`` and their first/last log time; raises ChunkedLog for
    chunks it cannot decompress. Never raises McapDamage: damage is reported in the result.
    ``tail``: (topic, data) of every message is appended to it (a bounded deque keeps the last)."""
    messages = ticks = 0
    first = last = None
    damage = ""
    try:
        for topic, log_time, data in scan_messages(buf):
            if tail is not None:
                tail.append((topic, data))
            messages += 1
            if topic == tick_topic:
                ticks += 1
                if first is None:
                    first = log_time
                last = log_time
    except McapDamage as exc:
        damage = str(exc)
    return LogExtent(len(buf), messages, ticks, first, last, damage)
