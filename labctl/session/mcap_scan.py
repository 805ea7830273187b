"""A fast, strict scanner for the unchunked MCAP logs labctl writes (MCAP spec, "Records").

Reading a 30 s session with the generic ``mcap`` stream reader costs more than replaying it;
this scanner walks the record framing (opcode u8, length u64 little-endian, content) over
one ``bytes`` buffer and yields the messages as memoryviews, with no per-record objects.

It accepts exactly what :class:`labctl.session.recorder.SessionRecorder` writes: header,
schemas, channels, messages, then data end and the summary section. A record it does not
expect in that layout, or one that runs past the end of the file, ends the readable part
with :class:`McapDamage` saying where — the caller keeps what came before. A chunked file
(another writer) raises :class:`ChunkedLog` so the caller can fall back to the generic reader.
"""

from __future__ import annotations

import struct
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

    Stops at the data end record; raises McapDamage at the first record that does not fit.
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
