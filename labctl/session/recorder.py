"""Session recording: a folder per run with the resolved profile and an MCAP log written as it happens.

Layout of a session folder::

    session.json          format, versions, what ran, and (at the end) how it ended
    profile.json          the resolved profile (every default filled in)
    log.mcap              every input frame, every tick (inputs, commands, controller state,
                          timing) and every safety event, as JSON messages with JSON Schemas
                          (Foxglove and the mcap CLI open it)

Topics of ``log.mcap`` (log_time = publish_time = Unix-epoch ns of the wall clock: the wall
clock when the recorder started, ``log_time_origin_ns`` in session.json, plus the control time
k·h; the control time itself stays in each message). Every message is built by a typed model of
:mod:`labctl.session.schemas`, and its channel's JSON Schema is generated from that model
(``required`` keys, no others; a value that may be non-finite is ``number`` or ``null``, null
standing for NaN/±inf):

* ``/labctl/frame`` — the raw pose frame a tick read: tick, frame_number, receive_time [s],
  capture_time [s or null], poses {body: [x m, y m, θ rad]} (after body→robot renaming),
  optionally stamps {body: [counter, capture s or null, receive s]} and capture_on_daemon_clock;
* ``/labctl/tick`` — tick, t [s], now [s, daemon clock], lateness and compute [s], link_up,
  e-stop requests applied, applied commands {robot: [v m/s, ω rad/s]} and per robot the
  controller's raw command u, error e, estimate z_hat, measurement, reference, status and
  saturation;
* ``/labctl/truth`` (simulation only) — true poses and disturbances;
* ``/labctl/event`` — safety events;
* ``/tf``, ``/formation/poses``, ``/formation/references``, ``/formation/scene`` — the
  formation in Foxglove's well-known schemas (:mod:`labctl.session.foxglove`), at most every
  ``VIEW_PERIOD_S`` of control time, so Foxglove's 3D panel shows it.

Floats are written by orjson (shortest round-trip repr; NaN and ±inf become null, read back
as NaN). Off the tick: the recorder only packs each tick into a row of doubles and hands the
batch the telemetry hub gives it (every ~20 ms in `labctl run`) to its writer process
(:mod:`labctl.session.writer`, its own session, so a Ctrl-C reaches only the run), which
encodes and writes it; agents write on their own loop (``in_process``). Crash safety: messages
are written unchunked and the file is flushed after every block, so a SIGKILL of the run loses
only the samples not yet handed over (≤ one batch, ~20 ms): the writer sees its input close,
writes what it was given and ends the file; were the writer killed too, at most what was in the
pipe (≤ 1 MiB, ~1300 ticks of 3 robots; normally nothing, the writer keeps up) is lost.
``close`` (on the daemon's loop) ends the writer's input and waits for it; ``finalize`` (after
the run, off the loop) of a run that ended by itself rewrites it into a chunked (zstd, 64 KiB
chunks), indexed copy with a summary section, fsynced, and atomically put in place of the
streamed one (which stays if finalising fails, or when the run was interrupted; session.json
``log_layout`` says which one is there). With ``chunked`` (``labctl sim``: blocks of 200 ticks)
the writer writes that chunked layout as it goes instead — each block ends its last chunk and is
flushed, so a SIGKILL loses no more than when streaming, the writer ends the file with its
summary and fsyncs it on any end of its input, and ``finalize`` has nothing to rewrite. JSON
floats round-trip exactly, so a replay can reproduce commands bit for bit.

Failure safety: a write error (disk full, file gone) never reaches the tick — the recorder
stops writing, keeps what is on disk, says so once on stderr, counts the ticks it could not
write and records the error in session.json. ``finalize`` works after any run (one that
faulted, failed pre-flight or recorded nothing) and records how it ended: ``status`` is
``completed`` (exit 0), ``diverged`` (1), ``preflight failed`` (3), ``fault`` (4) or
``interrupted`` (SIGINT 130, SIGTERM 143); a session never finalised stays ``recording``.
"""

from __future__ import annotations

import collections
import datetime as _dt
import json
import marshal
import math
import os
import select
import subprocess
import sys
import time
from array import array
from pathlib import Path
from typing import Any, Mapping

from labctl.errors import LabctlError
from labctl.profile import Profile
from labctl.session import packing
from labctl.session.format import (
    FORMAT,
    FORMAT_VERSION,
    LAYOUT_CHUNKED,
    LAYOUT_CHUNKED_CUT,
    LAYOUT_STREAMED,
    TOPIC_TRUTH,
    SessionError,
    fsync_dir,
    status_of,
    versions,
)
from labctl.session.schemas import SimTruth
from labctl.session.writer import (
    HEADER,
    SCHEMAS,
    LogWriter,
    parse_counts,
    read_result,
    records_of,
)
from labctl.session.writer import WRITE_ERRORS as _WRITE_ERRORS
from labctl.session.writer import write_json_atomically as _write_json_atomically
from labctl.telemetry import TelemetrySample

VIEW_PERIOD_S = 0.1
"""Control time [s] between two Foxglove views of the formation (10 Hz: smooth enough for robots
at a few tenths of a m/s; the view then adds ~7 µs a tick to the recorder's ~15 µs)."""
REALTIME_KINDS = ("run", "agent")
"""Session kinds whose recorder never waits for its writer (it drops and counts instead)."""
LOSSLESS_STALL_S = 30.0
"""A lossless recorder (simulation, replay) waits for its writer process to take the next block,
but not for ever: a writer that takes nothing for this long [s] (stopped, wedged) ends the
recording with an error, the run goes on, and what is on disk stays readable."""
ABANDONED_WAIT_S = 5.0
"""After :meth:`SessionRecorder.abandon`, how long [s] the writer process gets to write what is in
its pipe (≤ ``PIPE_BYTES``) and end the file before it is killed (the log then ends at its last
whole block)."""
IN_PROCESS_KINDS = ("agent",)
"""Session kinds written on the caller's loop by default (no writer process: agents run many
to a host, and each writer process would cost ~30 MB and its start-up)."""
CHUNK_AFTER_EXIT_CODES = (0, 1)
"""Runs that ended by themselves (completed, diverged) get the chunked rewrite at
:meth:`SessionRecorder.finalize` (11–27 s per hour of log); an interrupted, faulted or
pre-flight-failed run keeps its streamed log (complete and readable) so it exits at once."""


def rewrite_chunked(src: Path, dst: Path) -> int:
    """:func:`labctl.session.finalise.rewrite_chunked` with the recorder's schemas (imported here:
    a process that hands its log to a writer process never needs zstd or the mcap records)."""
    from labctl.session import finalise

    return finalise.rewrite_chunked(src, dst, SCHEMAS, finalise.CHUNK_BYTES)


PIPE_BYTES = 1 << 20
"""Capacity asked for the pipe to the writer process [bytes] (~1300 ticks of 3 robots)."""


def _start_writer(folder: Path, params: Mapping[str, Any]) -> subprocess.Popen:
    """Start the writer process of ``folder`` (its own session: a Ctrl-C reaches only the run,
    which then ends the log), give it its parameters and make its input pipe non-blocking."""
    import labctl

    env = dict(os.environ)
    root = str(Path(labctl.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen([sys.executable, "-m", "labctl.session.writer", str(folder)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, env=env, start_new_session=True, close_fds=True)
    pipe = proc.stdin.fileno()  # type: ignore[union-attr]
    try:
        import fcntl

        fcntl.fcntl(pipe, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (ImportError, OSError, AttributeError):
        pass  # the default 64 KiB pipe; the backlog holds the rest
    os.write(pipe, (json.dumps(params) + "\n").encode())
    os.set_blocking(pipe, False)
    return proc


class SessionRecorder:
    """A TelemetryConsumer that hands the session log to its writer process (:mod:`labctl.session.writer`).

    On the caller's loop, ``consume`` only turns each tick into plain dicts (a few µs a tick),
    packs them into one block and writes the block to the writer's pipe without blocking.
    Blocks the pipe cannot take yet wait in memory, at most ``queue_length`` ticks (default
    60 s at 200 Hz); beyond that a real-time recorder (``lossless=False``) drops the new block
    and counts its ticks (``writer_drops``), a lossless one (the default; simulation, replay)
    waits for the writer instead, up to ``LOSSLESS_STALL_S`` without progress. ``in_process`` (the default for agents, which run many to a
    host) writes each block on the caller's loop instead of in a writer process. ``chunked``:
    the log is written chunked (zstd) and indexed as it goes (for large blocks, as in
    simulation; a real-time run's 20 ms blocks would make chunks of a few ticks).
    """

    name = "recorder"

    def __init__(self, folder: Path, profile: Profile, kind: str, extra: Mapping[str, Any] | None = None,
                 queue_length: int = 12000, lossless: bool | None = None, in_process: bool | None = None,
                 chunked: bool = False) -> None:
        self.folder = Path(folder)
        self.profile = profile
        self.queue_length = queue_length
        self.lossless = kind not in REALTIME_KINDS if lossless is None else lossless
        self.dropped = 0
        self.writer_drops = 0
        self.writer_garbage = 0
        self.ticks = 0
        self.frames = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.write_error = ""
        self.lost = 0
        self.finalize_error = ""
        self.origin_ns = time.time_ns()
        self._records: list[tuple] = []
        self._rows = array("d")
        self._segments: list[tuple] = []
        self._open = ""
        self._layout: packing.Layout | None = None
        self._truth_keys: tuple[str, ...] = ()
        self._backlog: collections.deque[tuple[bytes, int]] = collections.deque()
        self._backlog_ticks = 0
        self._sent = 0
        self._given_up = 0  # ticks packed but never handed to the writer (it stalled, or waiting was abandoned)
        self._abandoned = False
        self._closed = False
        graph = profile.graph()
        view = {"names": list(graph.order), "leader_of": dict(graph.leader_of),
                "body_of": {n: profile.body_of(n) for n in graph.order},
                "front_point_l": profile.geometry.front_point_l,
                "every": max(1, round(VIEW_PERIOD_S / profile.tick_s))}
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            (self.folder / "profile.json").write_text(profile.model_dump_json(indent=2))
            self.meta: dict[str, Any] = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "versions": versions(),
                "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "kind": kind,
                "profile": profile.name,
                "controller": profile.controller,
                "robots": list(profile.graph().order),
                "tick_s": profile.tick_s,
                "planned_duration_s": profile.duration_s,
                "status": "recording",
                "log_time_origin_ns": self.origin_ns,
                "log_layout": LAYOUT_CHUNKED if chunked else LAYOUT_STREAMED,
                **dict(extra or {}),
            }
            _write_json_atomically(self.folder / "session.json", self.meta)
            inline = kind in IN_PROCESS_KINDS if in_process is None else in_process
            self._inline = LogWriter(self.folder, self.origin_ns, view, chunked) if inline else None
            self._proc = None if inline else _start_writer(self.folder, {"origin_ns": self.origin_ns, "view": view,
                                                                         "chunked": chunked,
                                                                         "niced": kind in REALTIME_KINDS})
        except OSError as exc:
            raise SessionError(f"cannot write session folder {self.folder}: {exc.strerror or exc}") from None
        self._pipe = -1 if self._proc is None else self._proc.stdin.fileno()  # type: ignore[union-attr]

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid (``labctl run`` moves it off the tick's CPU), None when written in process."""
        return None if self._proc is None else self._proc.pid

    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        """Pack a batch (frames, ticks, events) into one block for the writer; never blocks a
        real-time recorder, never raises (see ``write_error``)."""
        self.dropped += dropped
        if self.write_error or self._closed:
            self.lost += len(samples)
            return
        counts = (self.ticks, self.frames, self.first_tick, self.last_tick)
        for s in samples:
            self._pack(s)
        self._hand_over(len(samples), counts)

    def _pack(self, s: TelemetrySample) -> None:
        """One sample as a row of doubles (:mod:`labctl.session.packing`) or, if it holds
        what a row cannot, as plain records."""
        if s.frame is not None:
            self.frames += 1
        self.ticks += 1
        if self.first_tick is None:
            self.first_tick = s.tick
        self.last_tick = s.tick
        start = len(self._rows)
        try:
            if self._open == "t" and self._layout is not None and packing.pack_tick(self._rows, s, self._layout):
                return
            layout = packing.layout_of(s, self._layout)
            self._cut()
            self._layout, self._open = layout, "t"
            start = 0
            if packing.pack_tick(self._rows, s, layout):
                return
        except (packing.Irregular, TypeError, KeyError, IndexError, AttributeError):  # plain records instead
            del self._rows[start:]
        self._cut()
        self._open = "r"
        packing.sample_records(self._records, s)

    def write_truth(self, tick: int, t: float, poses: Mapping[str, Any], disturbances: Mapping[str, Any]) -> None:
        """Simulation ground truth for a tick (not available in the lab), sent with the next block."""
        if self.write_error or self._closed:
            return
        keys = tuple(poses)
        if self._open != "x" or keys != self._truth_keys:
            self._cut()
            self._truth_keys, self._open = keys, "x"
        start = len(self._rows)
        try:
            packing.pack_truth(self._rows, tick, t, keys, poses, disturbances)
        except (TypeError, KeyError, IndexError):
            del self._rows[start:]
            self._put(TOPIC_TRUTH, tick, t, SimTruth(
                tick=tick,
                poses={n: (p[0], p[1], p[2]) for n, p in poses.items()},
                disturbances={n: (d[0], d[1]) for n, d in disturbances.items()},
            ))

    def consume_rows(self, layout: packing.Layout, tick_rows: bytes, truth_keys: tuple[str, ...], truth_rows: bytes,
                     first_tick: int, last_tick: int, n_ticks: int) -> None:
        """A block of ``n_ticks`` ticks (each with a frame) already packed in bulk (simulation):
        the block that ``write_truth`` and then ``consume`` of the same ticks would hand over."""
        if self.write_error or self._closed:
            self.lost += n_ticks
            return
        counts = (self.ticks, self.frames, self.first_tick, self.last_tick)
        self._cut()
        self._segments += [("x", truth_keys, truth_rows), ("t", tuple(layout), tick_rows)]
        self._truth_keys, self._layout = truth_keys, layout
        self.ticks += n_ticks
        self.frames += n_ticks
        if self.first_tick is None:
            self.first_tick = first_tick
        self.last_tick = last_tick
        self._hand_over(n_ticks, counts)

    def _put(self, topic: str, tick: int, t: float, payload: Mapping[str, Any]) -> None:
        """Queue one raw record (topic, tick, control time [s], plain dict) for the next block."""
        if self._open != "r":
            self._cut()
            self._open = "r"
        self._records.append((topic, tick, t, dict(payload)))

    def _cut(self) -> None:
        """End the open segment of the next block (tick rows, truth rows or plain records)."""
        if self._open == "t" and self._rows:
            self._segments.append(("t", tuple(self._layout), self._rows.tobytes()))
        elif self._open == "x" and self._rows:
            self._segments.append(("x", self._truth_keys, self._rows.tobytes()))
        elif self._open == "r" and self._records:
            self._segments.append(("r", self._records))
        self._rows = array("d")
        self._records = []
        self._open = ""

    def _hand_over(self, n_ticks: int, counts: tuple = ()) -> None:
        """Queue the packed segments as one block behind the backlog; write what the pipe takes now."""
        self._cut()
        segments, self._segments = self._segments, []
        if not segments:
            return
        if self._inline is not None:
            self._inline.write_block(records_of(segments))
            if self._inline.write_error and not self.write_error:  # said on stderr by the writer
                self.write_error = self._inline.write_error
                self.meta["recorder_error"] = self.write_error
            return
        if self._backlog_ticks + n_ticks > self.queue_length and self._backlog:
            if not self.lossless:
                self.writer_drops += n_ticks  # the writer is behind by a whole queue: drop, never wait
                if counts:
                    self.ticks, self.frames, self.first_tick, self.last_tick = counts
                self._pump()
                return
            self._pump(block=True, stall_s=LOSSLESS_STALL_S)
            if self._given_up and not self._abandoned:
                if counts:  # the block never reached the writer: counted lost, not recorded
                    self.ticks, self.frames, self.first_tick, self.last_tick = counts
                self._failed(RuntimeError(f"the writer process took nothing for {LOSSLESS_STALL_S:g} s"), n_ticks)
                return
        if self._abandoned:  # nothing more goes to the writer (its pipe may end inside a block): counted
            self.writer_drops += n_ticks
            if counts:
                self.ticks, self.frames, self.first_tick, self.last_tick = counts
            return
        try:
            body = marshal.dumps(segments)
        except ValueError as exc:  # a value marshal cannot pack: count the block lost
            if counts:
                self.ticks, self.frames, self.first_tick, self.last_tick = counts
            self._failed(exc, n_ticks)
            return
        self._backlog.append((HEADER.pack(len(body)) + body, n_ticks))
        self._backlog_ticks += n_ticks
        self._pump()

    def _pump(self, block: bool = False, stall_s: float = math.inf) -> None:
        """Write backlog blocks into the pipe until it is full (or empty with ``block``; a writer
        that takes nothing for ``stall_s`` [s], or after :meth:`abandon`, is given up on: the rest
        counted in ``writer_drops``)."""
        progress = time.monotonic()
        while self._backlog:
            data, n = self._backlog[0]
            if block and self._abandoned:
                self._give_up()
                return
            if block:
                select.select([], [self._pipe], [], 0.1)
            try:
                self._sent += os.write(self._pipe, memoryview(data)[self._sent:])
                progress = time.monotonic()
            except BlockingIOError:
                if not block:
                    return
                if time.monotonic() - progress > stall_s:
                    self._give_up()
                    return
                continue
            except OSError as exc:  # the writer process is gone
                self._failed(exc, self._backlog_ticks)
                self._backlog.clear()
                self._backlog_ticks = 0
                return
            if self._sent == len(data):
                self._backlog.popleft()
                self._backlog_ticks -= n
                self._sent = 0

    def _give_up(self) -> None:
        """Drop the backlog (counted in ``writer_drops``): the writer is not waited for any longer."""
        self.writer_drops += self._backlog_ticks
        self._given_up += self._backlog_ticks
        self._backlog.clear()
        self._backlog_ticks = 0
        self._sent = 0

    @property
    def backlog_ticks(self) -> int:
        """Ticks handed over but not yet in the writer process's pipe."""
        return self._backlog_ticks

    def abandon(self) -> None:
        """Wait for the writer no longer (safe in a signal handler: it only sets a flag): a wait
        for it ends within ~0.1 s, what is not in its pipe yet is dropped and counted in
        ``writer_drops``, and :meth:`close` gives it ``ABANDONED_WAIT_S`` to end the file."""
        self._abandoned = True

    def _failed(self, exc: BaseException, lost: int) -> None:
        """Stop recording after the first error; keep what is on disk; say so once."""
        self.lost += lost
        if self.write_error:
            return
        self.write_error = f"{type(exc).__name__}: {exc}"
        sys.stderr.write(f"session: recording stopped, {self.folder / 'log.mcap'}: {self.write_error}\n")
        sys.stderr.flush()
        self.meta["recorder_error"] = self.write_error

    def fault_counts(self) -> dict[str, int]:
        """Recorder faults by cause: telemetry samples dropped before the recorder, ticks
        dropped because the writer process was a whole queue behind, ticks not written after a
        write error, write errors (0 or 1: writing stops at the first)."""
        return {"recorder.dropped": self.dropped, "recorder.writer_drops": self.writer_drops,
                "recorder.writer_garbage": self.writer_garbage,
                "recorder.lost": self.lost, "recorder.write_error": int(bool(self.write_error))}

    def close(self, timeout_s: float = 60.0, stall_s: float = 10.0) -> None:
        """Hand over the backlog, end the input of the writer process and wait for it to end the
        MCAP file (idempotent; never raises — a write failure is kept in ``write_error``). A writer
        that takes nothing for ``stall_s`` [s] or does not end within ``timeout_s`` is given up on;
        one already given up on, or after :meth:`abandon` (even during the wait), gets only
        ``ABANDONED_WAIT_S`` to end the file. The chunked rewrite happens in :meth:`finalize`."""
        if self._closed:
            return
        self._closed = True
        if not self.write_error:
            self._hand_over(0)
        if self._inline is not None:
            self._inline.close()
            self._adopt(json.dumps(self._inline.counts()).encode())
            return
        self._pump(block=True, stall_s=stall_s)
        try:
            self._proc.stdin.close()  # type: ignore[union-attr]
        except OSError:
            pass  # the writer is gone; its counts say what it wrote
        wedged = self._abandoned or self._given_up
        out, sent = read_result(self._proc, min(timeout_s, ABANDONED_WAIT_S) if wedged else timeout_s,
                                stop=lambda: self._abandoned, stop_wait_s=ABANDONED_WAIT_S)
        self._adopt(out, sent)

    def _adopt(self, out: bytes, sent: int | None = None) -> None:
        """Take the writer's own counts (what reached the file) over the handed-over ones. A reply
        that is not exactly its counts (``sent`` bytes in all) is counted in ``writer_garbage``;
        then the handed-over counts stand if the writer ended well and was handed every tick, else
        the counts are those of the log on disk (:meth:`_on_disk`) and the rest of what the writer
        was handed is counted lost."""
        handed = self.ticks - self._given_up
        counts = parse_counts(out, handed) if sent is None or sent == len(out) else None
        if counts is None and (out.strip() or sent):
            self.writer_garbage += 1
        code = None if self._proc is None else self._proc.returncode
        if counts is None and not (self.writer_garbage and code == 0 and not self._given_up):
            said = ", garbage on its result channel" if self.writer_garbage else ""
            self.ticks, self.frames, self.first_tick, self.last_tick = self._on_disk()
            self._failed(RuntimeError(f"the writer process ended without its counts (exit {code}{said})"),
                         max(handed - self.ticks, 0))
            return
        if counts is None:
            return
        self.ticks, self.frames = int(counts["ticks"]), int(counts["frames"])
        self.first_tick, self.last_tick = counts["first_tick"], counts["last_tick"]
        if counts["write_error"]:
            self.lost += max(int(counts["lost"]), handed - self.ticks)
            if not self.write_error:  # the writer said it on stderr already
                self.write_error = str(counts["write_error"])
                self.meta["recorder_error"] = self.write_error

    def _on_disk(self) -> tuple[int, int, int | None, int | None]:
        """Ticks, frames, first and last tick of the readable part of the log on disk (read back
        when its writer ended without saying: killed, wedged); nothing if it cannot be read."""
        from labctl.session.files import read_log_bytes
        from labctl.session.format import TOPIC_FRAME, TOPIC_TICK
        from labctl.session.mcap_scan import scan_messages

        ticks = frames = 0
        first = last = None
        try:
            for topic, _, data in scan_messages(read_log_bytes(self.folder)):
                if topic == TOPIC_FRAME:
                    frames += 1
                elif topic == TOPIC_TICK:
                    ticks += 1
                    first = data if first is None else first
                    last = data
        except LabctlError:  # the readable part ends here (a cut file), or there is none
            pass
        if first is None or last is None:
            return 0, frames, None, None
        try:
            return ticks, frames, int(json.loads(bytes(first))["tick"]), int(json.loads(bytes(last))["tick"])
        except (ValueError, KeyError, TypeError):  # a record the reader would reject: its ticks are not readable
            return 0, 0, None, None

    def _finalise_chunked(self) -> None:
        """Rewrite the streamed log into a chunked, indexed copy and atomically replace it;
        on any failure keep the streamed log and say so in session.json (``log_layout``)."""
        log = self.folder / "log.mcap"
        tmp = self.folder / "log.mcap.chunking"
        started = time.perf_counter()
        try:
            streamed = log.stat().st_size
            rewrite_chunked(log, tmp)
            os.replace(tmp, log)
            fsync_dir(self.folder)
        except (*_WRITE_ERRORS, LabctlError) as exc:
            self.meta["log_layout"] = f"{LAYOUT_STREAMED}; finalising failed: {type(exc).__name__}: {exc}"
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass  # a leftover .chunking file is never read
            return
        self.meta["log_layout"] = LAYOUT_CHUNKED
        self.meta["finalise_s"] = round(time.perf_counter() - started, 4)
        self.meta["log_bytes_streamed"] = streamed

    def finalize(self, *, faults: Mapping[str, int] | None = None, **result: Any) -> None:
        """Close the log and record in session.json how the run ended (exit code, reason, metrics).

        ``faults``: fault counts by cause (flat keys such as ``link.R1.dropped_backpressure``),
        stored with the recorder's own non-zero counts under ``faults``. Safe after any run and
        more than once; never raises: if session.json cannot be written, the error is kept in
        ``finalize_error`` and said on stderr (the log stays readable, the session lists as
        unfinished).
        """
        started = time.perf_counter()
        self.close()
        if self.meta["log_layout"] == LAYOUT_CHUNKED and "finalise_s" not in self.meta:  # written chunked
            self.meta["finalise_s"] = round(time.perf_counter() - started, 4)
        if not self.write_error and result.get("exit_code") in CHUNK_AFTER_EXIT_CODES and self.meta["log_layout"] == LAYOUT_STREAMED:
            self._finalise_chunked()
        counts = {str(k): int(v) for k, v in (faults or {}).items()}
        counts.update({k: v for k, v in self.fault_counts().items() if v})
        tick_s = self.profile.tick_s
        self.meta.update(
            status=status_of(result.get("exit_code")),
            ticks=self.ticks,
            frames=self.frames,
            first_tick=self.first_tick,
            last_tick=self.last_tick,
            recorded_duration_s=None if self.last_tick is None else (self.last_tick - self.first_tick + 1) * tick_s,
            recorder_drops=self.dropped,
            faults=dict(sorted(counts.items())),
            finalized_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            **result,
        )
        if self.write_error:
            self.meta.update(recorder_error=self.write_error, recorder_lost_ticks=self.lost)
            if self.meta["log_layout"] == LAYOUT_CHUNKED:
                self.meta["log_layout"] = LAYOUT_CHUNKED_CUT
        try:
            _write_json_atomically(self.folder / "session.json", self.meta)
        except (OSError, TypeError, ValueError) as exc:
            self.finalize_error = f"{type(exc).__name__}: {exc}"
            sys.stderr.write(f"session: could not finalise {self.folder / 'session.json'}: {self.finalize_error}\n")
            sys.stderr.flush()
