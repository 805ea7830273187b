"""The session log's writer process: MCAP encoding off the tick and off the simulation's path.

:class:`labctl.session.recorder.SessionRecorder` runs on the daemon's loop (or in the
simulation's loop); all it does there is turn each tick into plain dicts and tuples, pack a
block of them with :mod:`marshal` and hand the block to this process through a pipe. This
process (``python -m labctl.session.writer FOLDER``, its parameters as one JSON line on
stdin) runs SCHED_OTHER (with ``niced``, a real-time run's, also niced as the Rerun writer:
:mod:`labctl.runtime.placement`), decodes each block, writes its messages into ``log.mcap``
(JSON, orjson), adds the Foxglove views and flushes the file after every block, so a
SIGKILLed run loses at most the blocks still in the pipe. The log is streamed (unchunked), or with ``chunked`` (simulation:
blocks of 200 ticks) written chunked (zstd) as it goes, each block ending its last chunk before
the flush — the same crash safety, and no rewrite when the run ends. On end of input (the
recorder closed, or its process died) it ends the MCAP file (summary, footer) and prints its
counts as one JSON line on stdout.

Pipe framing: each block is a 4-byte little-endian length, then ``marshal.dumps(list)`` of
segments: tick rows and truth rows (:mod:`labctl.session.packing`) or plain records
``(topic, tick, t, payload)`` (t = control time [s]; payload a plain dict).

Result channel: stdout carries exactly one line, the counts, after end of input. The recorder
trusts none of it (:func:`read_result`, :func:`parse_counts`): it keeps at most
``RESULT_LIMIT`` bytes, gives a writer that sends more ``GARBAGE_GRACE_S`` more (one that never ends
``timeout_s``), then kills it, and takes only counts that are whole, typed and consistent with what it
handed over.

A write error (disk full, file gone) stops the writing: what is on disk stays, the error is
said once on stderr and recorded in session.json, the remaining ticks are counted as lost.
"""

from __future__ import annotations

import json
import marshal
import os
import select
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Mapping

import orjson

from labctl import __version__
from labctl.session import foxglove
from labctl.session.format import MODELS, TOPIC_FRAME, TOPIC_TICK
from labctl.session.schemas import json_schema

if TYPE_CHECKING:  # imported where a streamed log is written: not in a process that hands its log over
    from mcap.writer import Writer


SCHEMAS: dict[str, dict] = {
    **{topic: json_schema(model) for topic, model in MODELS.items()},
    **foxglove.SCHEMAS,
}
"""Topic → JSON Schema of its messages (labctl's own, then Foxglove's well-known ones)."""

WRITE_ERRORS = (OSError, ValueError, TypeError, OverflowError, struct.error)
"""What writing a record can raise: the file (OSError; ValueError once closed), orjson
(JSONEncodeError is a TypeError) and the MCAP framing (struct.error, OverflowError)."""

HEADER = struct.Struct("<I")
"""Length prefix of a block in the pipe."""


def register(writer: Writer) -> dict[str, int]:
    """Register every topic's schema and channel (JSON messages, JSON Schema); topic → channel id."""
    channels = {}
    for topic, schema in SCHEMAS.items():
        sid = writer.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    return channels


def write_json_atomically(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


class LogWriter:
    """Writes records into a streamed (unchunked) MCAP file, flushing after every block.

    ``view``: the Foxglove view parameters (``names``, ``leader_of``, ``body_of``,
    ``front_point_l`` [m], ``every`` [ticks]); ``origin_ns``: Unix-epoch ns of control time 0.
    ``chunked``: write chunked (zstd), indexed (:class:`labctl.session.finalise.ChunkWriter`),
    every block ending its chunk; ``close`` then ends the file with its summary and fsyncs it.
    """

    def __init__(self, folder: Path, origin_ns: int, view: Mapping[str, Any], chunked: bool = False) -> None:
        self.folder = Path(folder)
        self.origin_ns = origin_ns
        self._view = foxglove.FormationView(view["names"], view["leader_of"], view["body_of"], view["front_point_l"])
        self._view_every = int(view["every"])
        self._views = 0
        self._next_view = 0
        self.ticks = 0
        self.frames = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.lost = 0
        self.write_error = ""
        self._file: BinaryIO | None = None
        self._chunks = None
        try:
            self._file = open(self.folder / "log.mcap", "wb")
            if chunked:
                from labctl.session.finalise import ChunkWriter

                self._chunks = ChunkWriter(self._file, SCHEMAS)
                self._channels = self._chunks.channels
                self._add = self._chunks.add
            else:
                from mcap.writer import CompressionType, Writer

                self._writer = Writer(self._file, compression=CompressionType.NONE, use_chunking=False)
                self._writer.start(profile="labctl", library=f"labctl {__version__}")
                self._channels = register(self._writer)
                self._add = self._add_streamed
            self._file.flush()
        except WRITE_ERRORS as exc:
            self._failed(exc)

    def _add_streamed(self, channel: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> None:
        self._writer.add_message(channel, log_time=log_time, publish_time=publish_time, sequence=sequence, data=data)

    def _put(self, topic: str, tick: int, t: float, payload: Mapping[str, Any]) -> None:
        ns = self.origin_ns + int(round(t * 1e9))
        self._add(self._channels[topic], tick & 0xFFFFFFFF, ns, ns, orjson.dumps(payload))

    def _put_view(self, tick: int, t: float, payload: Mapping[str, Any]) -> None:
        """The formation in Foxglove's schemas, once every ``every`` ticks (at the first tick
        recorded in each period, so missed ticks never leave a period without a view)."""
        if tick < self._next_view:
            return
        self._next_view = (tick // self._view_every + 1) * self._view_every
        ns = self.origin_ns + int(round(t * 1e9))
        refs = {name: r["ref"] for name, r in payload["robots"].items()}
        for topic, message in self._view.messages(ns, refs).items():
            self._add(self._channels[topic], self._views & 0xFFFFFFFF, ns, ns, orjson.dumps(message))
        self._views += 1

    def write_block(self, records: list) -> None:
        """Write one block of records and flush; after a write error only count lost ticks."""
        if self.write_error:
            self.lost += sum(1 for r in records if r[0] == TOPIC_TICK)
            return
        before = (self.ticks, self.frames, self.first_tick, self.last_tick)
        try:
            for topic, tick, t, payload in records:
                if topic == TOPIC_FRAME:
                    self._view.see(payload["poses"])
                    self.frames += 1
                self._put(topic, tick, t, payload)
                if topic == TOPIC_TICK:
                    self._put_view(tick, t, payload)
                    self.ticks += 1
                    if self.first_tick is None:
                        self.first_tick = tick
                    self.last_tick = tick
            if self._chunks is not None:
                self._chunks.end_chunk()
            self._file.flush()  # type: ignore[union-attr]  # set whenever write_error is not
        except WRITE_ERRORS as exc:  # the block did not reach the disk: count it lost, not written
            self.ticks, self.frames, self.first_tick, self.last_tick = before
            self.lost += sum(1 for r in records if r[0] == TOPIC_TICK)
            self._failed(exc)

    def _failed(self, exc: BaseException) -> None:
        """Stop writing after the first write error; keep what is on disk; say so once."""
        if self.write_error:
            return
        self.write_error = f"{type(exc).__name__}: {exc}"
        sys.stderr.write(f"session: recording stopped, {self.folder / 'log.mcap'}: {self.write_error}\n")
        sys.stderr.flush()
        try:
            meta = json.loads((self.folder / "session.json").read_text())
            meta["recorder_error"] = self.write_error
            write_json_atomically(self.folder / "session.json", meta)
        except (OSError, ValueError):
            pass  # the same disk; the recorder's finalize tries again and reports it

    def close(self) -> None:
        """End the MCAP file (summary and footer) and close it; never raises."""
        try:
            if not self.write_error and self._file is not None:
                if self._chunks is None:
                    self._writer.finish()
                else:
                    self._chunks.finish()
                    self._file.flush()
                    os.fsync(self._file.fileno())
        except WRITE_ERRORS as exc:
            self._failed(exc)
        finally:
            try:
                if self._file is not None:
                    self._file.close()
            except OSError as exc:
                self._failed(exc)

    def counts(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "frames": self.frames, "first_tick": self.first_tick,
                "last_tick": self.last_tick, "lost": self.lost, "write_error": self.write_error}


def records_of(segments: list) -> list:
    """The records of a block's segments: tick rows, truth rows (:mod:`labctl.session.packing`)
    or plain records, in order."""
    from labctl.session import packing

    records: list = []
    for seg in segments:
        if seg[0] == "t":
            records += packing.unpack_ticks(seg[2], packing.Layout(*seg[1]))
        elif seg[0] == "x":
            records += packing.unpack_truths(seg[2], seg[1])
        else:
            records += seg[1]
    return records


def read_blocks(stream: BinaryIO):
    """Yield the record lists of the blocks on ``stream`` until end of input (or a cut-off block)."""
    while True:
        head = stream.read(HEADER.size)
        if len(head) < HEADER.size:
            return
        (n,) = HEADER.unpack(head)
        body = stream.read(n)
        if len(body) < n:
            return
        yield marshal.loads(body)


RESULT_LIMIT = 64 * 1024
"""Bytes of the writer's reply the recorder keeps [bytes]; its counts are one line of ~100."""
GARBAGE_GRACE_S = 10.0
"""How long [s] a writer that sent more than ``RESULT_LIMIT`` gets to end before it is killed
(its log may be whole yet: a loaded machine can take seconds to end a writer's file)."""
COUNT_KEYS = frozenset(("ticks", "frames", "first_tick", "last_tick", "lost", "write_error"))


def read_result(proc: subprocess.Popen, timeout_s: float, limit: int = RESULT_LIMIT,
                grace_s: float | None = None, stop: Callable[[], bool] | None = None,
                stop_wait_s: float = 0.0) -> tuple[bytes, int]:
    """Read the writer's stdout until it ends (its input already closed): the first ``limit``
    bytes and how many came in all. Waits up to ``timeout_s`` [s] for the writer to end, only
    ``grace_s`` (default ``GARBAGE_GRACE_S``) once it sent more than ``limit``, only
    ``stop_wait_s`` more once ``stop()`` (asked every ≤ 0.1 s; e.g. a second Ctrl-C) is true;
    then kills it. Never raises; reaps the writer."""
    grace_s = GARBAGE_GRACE_S if grace_s is None else grace_s
    fd = proc.stdout.fileno()  # type: ignore[union-attr]
    os.set_blocking(fd, False)
    kept = bytearray()
    total = 0
    deadline = time.monotonic() + timeout_s
    poller = select.poll()  # not select(): no limit on the fd's number
    poller.register(fd, select.POLLIN)
    try:
        while True:
            if stop is not None and stop():
                deadline = min(deadline, time.monotonic() + stop_wait_s)
                stop = None
            left = deadline - time.monotonic()
            if left <= 0:
                proc.kill()
                break
            if not poller.poll(min(left, 0.1) * 1e3):
                if proc.poll() is not None:  # ended, yet its stdout is held open (a child of it)
                    break
                continue
            try:
                data = os.read(fd, 1 << 16)
            except BlockingIOError:
                continue
            if not data:
                break
            if total <= limit < total + len(data):
                deadline = min(deadline, time.monotonic() + grace_s)
            total += len(data)
            kept += data[: max(limit - len(kept), 0)]
    except OSError:
        proc.kill()
    finally:
        proc.stdout.close()  # type: ignore[union-attr]
        try:
            proc.wait(timeout=max(grace_s, 1.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return bytes(kept), total


def _count(value: Any) -> bool:
    return type(value) is int and value >= 0


def parse_counts(reply: bytes, handed: int) -> dict[str, Any] | None:
    """The writer's counts from its whole ``reply`` (one JSON line of :meth:`LogWriter.counts`),
    None unless every key is there with its type and the numbers fit the ``handed`` ticks:
    without a write error the writer wrote them all, with one at most them."""
    try:
        counts = json.loads(reply.decode())
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(counts, dict) or set(counts) != COUNT_KEYS or b"\n" in reply.strip():
        return None
    ticks, first, last, error = counts["ticks"], counts["first_tick"], counts["last_tick"], counts["write_error"]
    if not (_count(ticks) and _count(counts["frames"]) and _count(counts["lost"]) and isinstance(error, str)):
        return None
    if (ticks != handed) if not error else (ticks > handed):
        return None
    if ticks == 0:
        return counts if first is None and last is None else None
    return counts if _count(first) and _count(last) and first <= last else None


def main(argv: list[str]) -> int:
    """The writer process: parameters as the first line of stdin, then blocks until end of input."""
    import signal

    from labctl.runtime.placement import WRITER_NICE, yield_cpu

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the recorder's process decides when the log ends
    stdin = sys.stdin.buffer
    params = json.loads(stdin.readline())
    yield_cpu(WRITER_NICE if params.get("niced") else 0)  # never compete with the tick (no thread made yet)
    writer = LogWriter(Path(argv[0]), int(params["origin_ns"]), params["view"], bool(params.get("chunked")))
    try:
        for segments in read_blocks(stdin):
            writer.write_block(records_of(segments))
    except (EOFError, ValueError, TypeError, KeyError, IndexError) as exc:  # a block marshal cannot read, or not
        writer._failed(exc)                                                  # of the records' shape: end the log here
    writer.close()
    try:
        sys.stdout.write(json.dumps(writer.counts()) + "\n")
        sys.stdout.flush()
    except OSError:  # the recorder's process is gone (Ctrl-C of a sim): the log on disk is what counts
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no BrokenPipeError at exit either
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
