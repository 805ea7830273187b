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
import zlib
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
    MessageIndex,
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


def rewrite_chunked(src: Path, dst: Path, schemas: Mapping[str, dict], chunk_bytes: int = CHUNK_BYTES) -> int:
    """Copy labctl's log ``src`` (either layout) into ``dst`` as a chunked (zstd), indexed MCAP
    with a summary section, every message unchanged and in order, and fsync ``dst``.

    ``schemas``: topic → JSON Schema of every channel (the recorder's). Returns the messages
    copied; McapDamage if ``src`` is not whole or names a topic not in ``schemas``.
    """
    topics = list(schemas)
    schema_records = [Schema(id=i + 1, name=schemas[t]["title"], encoding="jsonschema",
                             data=json.dumps(schemas[t]).encode()) for i, t in enumerate(topics)]
    channel_records = [Channel(id=i, topic=t, message_encoding="json", schema_id=i + 1, metadata={})
                       for i, t in enumerate(topics)]
    new_id = {t: i for i, t in enumerate(topics)}
    with open(src, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        buf = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) if size else b""
    try:
        with open(dst, "wb") as fd:
            count = _write(_Out(fd), buf, schema_records, channel_records, new_id, chunk_bytes)
            fd.flush()
            os.fsync(fd.fileno())
    finally:
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:
                pass  # a view into it is still held by a traceback; the collector unmaps it
    return count


def _write(out: _Out, buf, schema_records, channel_records, new_id: dict[str, int], chunk_bytes: int) -> int:
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    out.raw(MAGIC)
    out.record(Header(profile="labctl", library=f"labctl {__version__}"))
    for rec in (*schema_records, *channel_records):
        out.record(rec)
    chunk_indexes: list[ChunkIndex] = []
    counts: dict[int, int] = {}
    span = [None, None]  # first, last log time [ns]
    chunk = bytearray()
    index: dict[int, list[tuple[int, int]]] = {}
    times = [0, 0]

    def end_chunk() -> None:
        data = bytes(chunk)
        rec = Chunk(message_start_time=times[0], message_end_time=times[1], uncompressed_size=len(data),
                    uncompressed_crc=zlib.crc32(data), compression="zstd", data=compressor.compress(data))
        start, length = out.record(rec)
        offsets, index_length = {}, 0
        for cid, entries in index.items():
            offsets[cid], n = out.record(MessageIndex(channel_id=cid, records=entries))
            index_length += n
        chunk_indexes.append(ChunkIndex(
            message_start_time=times[0], message_end_time=times[1], chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=index_length,
            compression="zstd", compressed_size=len(rec.data), uncompressed_size=len(data)))
        chunk.clear()
        index.clear()

    by_old: dict[int, int] = {}
    total = 0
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
        if not chunk:
            times[0] = times[1] = log_time
        index.setdefault(cid, []).append((log_time, len(chunk)))
        chunk += _RECORD.pack(Opcode.MESSAGE, _MESSAGE.size + len(data))
        chunk += _MESSAGE.pack(cid, sequence, log_time, publish_time)
        chunk += data
        times[0], times[1] = min(times[0], log_time), max(times[1], log_time)
        counts[cid] = counts.get(cid, 0) + 1
        span[0] = log_time if span[0] is None else min(span[0], log_time)
        span[1] = log_time if span[1] is None else max(span[1], log_time)
        total += 1
        if len(chunk) >= chunk_bytes:
            end_chunk()
    data = None
    records.close()
    if chunk:
        end_chunk()
    out.record(DataEnd(data_section_crc=0))
    summary_start = out.offset
    summary = bytearray()
    groups = []
    for opcode, group in ((Opcode.SCHEMA, schema_records), (Opcode.CHANNEL, channel_records),
                          (Opcode.STATISTICS, [Statistics(
                              message_count=total, schema_count=len(schema_records), channel_count=len(channel_records),
                              attachment_count=0, metadata_count=0, chunk_count=len(chunk_indexes),
                              message_start_time=span[0] or 0, message_end_time=span[1] or 0,
                              channel_message_counts=counts)]),
                          (Opcode.CHUNK_INDEX, chunk_indexes)):
        start = summary_start + len(summary)
        for rec in group:
            rec.write(out.builder)
            summary += out.builder.end()
        groups.append(SummaryOffset(group_opcode=opcode, group_start=start, group_length=summary_start + len(summary) - start))
    summary_offset_start = summary_start + len(summary)
    for rec in groups:
        rec.write(out.builder)
        summary += out.builder.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
    out.raw(bytes(summary))
    out.record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
    out.raw(MAGIC)
    return total
