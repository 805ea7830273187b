"""Finalising a streamed session log into a chunked, indexed MCAP (MCAP spec, "Chunk", "Summary").

The recorder streams unchunked (crash safe: a SIGKILL loses at most the last ~20 ms batch); at a
clean close :func:`rewrite_chunked` copies every message, unchanged and in order, into
zstd-compressed chunks of ``chunk_bytes`` (uncompressed), each followed by its message indexes,
then writes the summary (schemas, channels, statistics, chunk indexes, summary offsets) and the
footer — the layout Foxglove and the ``mcap`` tools seek in. Message records are copied as
bytes (only the channel id is renumbered), which is several times faster than re-encoding them
through ``mcap.writer.Writer``.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import sys
import zlib
from array import array
from collections.abc import Mapping
from pathlib import Path

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Schema,
    Statistics,
    SummaryOffset,
)

from labctl import __version__
from labctl.session.mcap_scan import MAGIC, McapDamage, channel_of, scan_records

CHUNK_BYTES = 64 << 10
"""Uncompressed size [bytes] of a chunk of the finalised log: a cut finalised log loses at most
its last chunk (~0.2 s of a 200 Hz run); 1 MiB chunks are only ~1 % smaller."""
ZSTD_LEVEL = 3

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries length [bytes]


class _Out:
    """Records written to a file, tracking the offset [bytes]."""

    def __init__(self, f) -> None:
        self.f = f
        self.offset = 0
        self.builder = RecordBuilder()

    def record(self, rec) -> tuple[int, int]:
        """Write one mcap record; (offset, length) of it in the file."""
        rec.write(self.builder)
        data = self.builder.end()
        start = self.offset
        self.f.write(data)
        self.offset += len(data)
        return start, len(data)

    def raw(self, data: bytes) -> None:
        self.f.write(data)
        self.offset += len(data)


class ChunkWriter:
    """Writes labctl's log as a chunked (zstd), indexed MCAP onto an open binary file ``f``.

    At once: magic, header, then a schema and a channel record per topic of ``schemas`` (channel
    id = the topic's position, see ``channels``). ``add`` appends a message to the open chunk,
    which ends (compressed, followed by its message indexes) once it holds ``chunk_bytes``
    [bytes, uncompressed] or at ``end_chunk``; ``finish`` ends the last chunk and writes data
    end, summary (schemas, channels, statistics, chunk indexes, summary offsets) and footer.
    The file is not flushed here: the caller flushes where a crash may cut it.
    """

    def __init__(self, f, schemas: Mapping[str, dict], chunk_bytes: int = CHUNK_BYTES) -> None:
        topics = list(schemas)
        self.channels = {t: i for i, t in enumerate(topics)}
        """Topic → channel id."""
        self._schemas = [Schema(id=i + 1, name=schemas[t]["title"], encoding="jsonschema",
                                data=json.dumps(schemas[t]).encode()) for i, t in enumerate(topics)]
        self._channel_records = [Channel(id=i, topic=t, message_encoding="json", schema_id=i + 1, metadata={})
                                 for i, t in enumerate(topics)]
        self.chunk_bytes = chunk_bytes
        self.messages = 0
        self._out = _Out(f)
        self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}
        self._span: list = [None, None]  # first, last log time [ns]
        self._chunk = bytearray()
        self._index: dict[int, array] = {}
        """Channel id → its message index in the open chunk: log time [ns], offset [bytes], ..."""
        self._times = [0, 0]
        self._out.raw(MAGIC)
        self._out.record(Header(profile="labctl", library=f"labctl {__version__}"))
        for rec in (*self._schemas, *self._channel_records):
            self._out.record(rec)

    def add(self, channel: int, sequence: int, log_time: int, publish_time: int, data) -> None:
        """One message (channel id, sequence, log and publish time [ns], its bytes)."""
        chunk, times = self._chunk, self._times
        if not chunk:
            times[0] = times[1] = log_time
        entries = self._index.get(channel)
        if entries is None:
            entries = self._index[channel] = array("Q")
        entries.append(log_time)
        entries.append(len(chunk))
        chunk += _RECORD.pack(Opcode.MESSAGE, _MESSAGE.size + len(data))
        chunk += _MESSAGE.pack(channel, sequence, log_time, publish_time)
        chunk += data
        if log_time < times[0]:
            times[0] = log_time
        elif log_time > times[1]:
            times[1] = log_time
        self._counts[channel] = self._counts.get(channel, 0) + 1
        self.messages += 1
        if len(chunk) >= self.chunk_bytes:
            self.end_chunk()

    def end_chunk(self) -> None:
        """Write the open chunk (if any) and its message indexes."""
        chunk, times, out = self._chunk, self._times, self._out
        if not chunk:
            return
        data = bytes(chunk)
        rec = Chunk(message_start_time=times[0], message_end_time=times[1], uncompressed_size=len(data),
                    uncompressed_crc=zlib.crc32(data), compression="zstd", data=self._compressor.compress(data))
        start, length = out.record(rec)
        offsets, index_length = {}, 0
        for cid, entries in self._index.items():
            if sys.byteorder != "little":
                entries.byteswap()
            body = entries.tobytes()
            offsets[cid] = out.offset
            out.raw(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body)
            index_length += _INDEX_HEAD.size + len(body)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=times[0], message_end_time=times[1], chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=index_length,
            compression="zstd", compressed_size=len(rec.data), uncompressed_size=len(data)))
        span = self._span
        span[0] = times[0] if span[0] is None else min(span[0], times[0])
        span[1] = times[1] if span[1] is None else max(span[1], times[1])
        chunk.clear()
        self._index.clear()

    def finish(self) -> int:
        """End the last chunk, write data end, summary and footer; returns the messages written."""
        self.end_chunk()
        out, span = self._out, self._span
        out.record(DataEnd(data_section_crc=0))
        summary_start = out.offset
        summary = bytearray()
        groups = []
        for opcode, group in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channel_records),
                              (Opcode.STATISTICS, [Statistics(
                                  message_count=self.messages, schema_count=len(self._schemas),
                                  channel_count=len(self._channel_records), attachment_count=0, metadata_count=0,
                                  chunk_count=len(self._chunk_indexes), message_start_time=span[0] or 0,
                                  message_end_time=span[1] or 0, channel_message_counts=self._counts)]),
                              (Opcode.CHUNK_INDEX, self._chunk_indexes)):
            start = summary_start + len(summary)
            for rec in group:
                rec.write(out.builder)
                summary += out.builder.end()
            groups.append(SummaryOffset(group_opcode=opcode, group_start=start,
                                        group_length=summary_start + len(summary) - start))
        summary_offset_start = summary_start + len(summary)
        for rec in groups:
            rec.write(out.builder)
            summary += out.builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        out.raw(bytes(summary))
        out.record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        out.raw(MAGIC)
        return self.messages


def rewrite_chunked(src: Path, dst: Path, schemas: Mapping[str, dict], chunk_bytes: int = CHUNK_BYTES) -> int:
    """Copy labctl's log ``src`` (either layout) into ``dst`` as a chunked (zstd), indexed MCAP
    with a summary section, every message unchanged and in order, and fsync ``dst``.

    ``schemas``: topic → JSON Schema of every channel (the recorder's). Returns the messages
    copied; McapDamage if ``src`` is not whole or names a topic not in ``schemas``.
    """
    with open(src, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        buf = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) if size else b""
    try:
        with open(dst, "wb") as fd:
            count = _copy(ChunkWriter(fd, schemas, chunk_bytes), buf)
            fd.flush()
            os.fsync(fd.fileno())
    finally:
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:
                pass  # a view into it is still held by a traceback; the collector unmaps it
    return count


def _copy(writer: ChunkWriter, buf) -> int:
    """Every message of ``buf`` into ``writer`` (channels renumbered by topic), then finish it."""
    by_old: dict[int, int] = {}
    new_id = writer.channels
    add = writer.add
    records = scan_records(buf)
    for channel, sequence, log_time, publish_time, data, pos in records:
        if channel < 0:
            cid, topic = channel_of(data, pos)
            if topic not in new_id:
                raise McapDamage(f"channel record at byte {pos} names topic {topic!r}, not one of labctl's", pos)
            by_old[cid] = new_id[topic]
            continue
        cid = by_old.get(channel)
        if cid is None:
            raise McapDamage(f"message at byte {pos} names channel {channel}, which was never declared", pos)
        add(cid, sequence, log_time, publish_time, data)
    data = None
    records.close()
    return writer.finish()
