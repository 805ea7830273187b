"""The Rerun writer process: ``python -c "...child import writer_process_main..." FD``.

It reads the daemon's messages (:mod:`.wire`) from its end of the socket pair, coalesces
them for ``flush_s``, writes them with :class:`RerunWriter` into a ``rr.RecordingStream``
whose sinks (:func:`make_sinks`) are attached in a thread (spawn / connect can block for
seconds), and at close or EOF flushes and disconnects, each bounded, under a watchdog.
It runs in its own session: a Ctrl-C at the terminal must not cut its final flush, and it
outlives a SIGKILLed daemon long enough to finish a saved ``.rrd``.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from labctl.runtime.placement import WRITER_NICE, writer_cpus  # noqa: F401  (the writer's placement, shared)
from labctl.telemetry.rerun import wire
from labctl.telemetry.rerun.blueprint import make_blueprint
from labctl.telemetry.rerun.target import RerunTarget
from labctl.telemetry.rerun.viewer import SPAWN_WAIT_S, ViewerError, spawn_viewer
from labctl.telemetry.rerun.writer import RerunWriter

ENTRY = ("import sys\n"
         "from labctl.runtime.placement import yield_cpu\n"
         "try:\n    cpus = {int(c) for c in sys.argv[2].split(',')}\nexcept (IndexError, ValueError):\n    cpus = None\n"
         "yield_cpu(cpus=cpus)\n"
         "from labctl.telemetry.rerun.child import writer_process_main; writer_process_main(sys.argv[1:2])")
"""The ``python -c`` code that runs the writer process (``FD [CPUS]``), placed before any import
starts a thread (Linux scheduling and nice are per thread; threads inherit them when they are made;
:func:`labctl.runtime.placement.yield_cpu`): back to SCHED_OTHER — a writer started by a SCHED_FIFO
tick thread (``labctl run`` takes SCHED_FIFO before it starts Rerun) inherits SCHED_FIFO at the
tick's priority, where nice counts for nothing and a flush holds the tick's CPU until it blocks —
then ``WRITER_NICE``, then onto the CPUs ``CPUS`` (comma list; :func:`writer_cpus`) when given."""


def make_sinks(target: RerunTarget) -> tuple[list, Optional[str], Optional[str]]:
    """The SDK sinks for a target, the gRPC server's uri (serve mode; else None) and what went
    wrong with the viewer while the rest still works (a spawn that failed beside a file; else None).

    spawn: the viewer is started and waited for (bounded, :func:`.viewer.spawn_viewer`) before
    its gRPC sink is made, so a viewer that is not there never gets a sink that retries."""
    import rerun as rr

    sinks: list = []
    uri = problem = None
    if target.mode == "spawn":
        try:
            spawn_viewer(target.port, server_memory_limit=target.server_memory_limit)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{target.port}/proxy"))
        except ViewerError as exc:
            if target.path is None:
                raise
            problem = str(exc)
    elif target.mode == "connect":
        sinks.append(rr.GrpcSink(target.url))
    elif target.mode == "serve":
        server = rr.GrpcServerSink(target.host, target.port, server_memory_limit=target.server_memory_limit)
        uri = server.uri
        sinks.append(server)
    if target.path is not None:
        Path(target.path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(target.path)))
    return sinks, uri, problem


ATTACH_WAIT_S = 1.0
"""At shutdown the writer waits this long [s] for its sinks to attach (a file sink takes
milliseconds; a viewer that does not answer is given up on); a spawned viewer gets up to
``SPAWN_WAIT_S`` to start listening."""


class _Writer:
    """The writer process's state: its socket, one stream per kind of sink, their RerunWriters.

    Live sinks (a viewer, a gRPC server) get a block of every ``live_every``-th tick every
    ``flush_s``, so a viewer stays close
    behind the run; the ``.rrd`` file gets its own stream of the same recording, written in
    blocks of ``file_block_s`` of ticks (and at the end), so a saved recording holds a few large
    chunks per entity instead of one per flush.
    """

    def __init__(self, sock: socket.socket, config: wire.WriterConfig) -> None:
        import rerun as rr

        self.sock = sock
        self.config = config
        self.send_lock = threading.Lock()
        target = config.target
        self.blueprint = make_blueprint(config.layout)
        self.live: Optional[tuple[Any, RerunWriter]] = None
        self.file: Optional[tuple[Any, RerunWriter]] = None
        if target.mode != "save":
            self.live = self._stream(rr, config, config.live_every)
        if target.path is not None:
            self.file = self._stream(rr, config)
        self.file_block_ticks = max(int(round(config.file_block_s / config.layout.tick_s)), 1)
        self._file_rows: list[np.ndarray] = []
        self._file_events: list[tuple] = []
        self._file_faults: list[tuple] = []
        self._file_ticks = 0

    @staticmethod
    def _stream(rr: Any, config: wire.WriterConfig, every: int = 1) -> tuple[Any, RerunWriter]:
        stream = rr.RecordingStream(config.application_id, recording_id=config.recording_id)
        if config.recording_name:
            stream.send_recording_name(config.recording_name)
        return stream, RerunWriter(stream, config.layout, every=every)

    @property
    def streams(self) -> list[Any]:
        return [pair[0] for pair in (self.live, self.file) if pair is not None]

    def report(self, text: str, uri: Optional[str] = None) -> None:
        try:
            with self.send_lock:
                self.sock.sendall(wire.encode_status(text, uri), socket.MSG_NOSIGNAL)
        except OSError:
            pass

    def attach_file(self) -> bool:
        """Attach the file sink (milliseconds); False (reported) when it cannot be made."""
        import rerun as rr

        if self.file is None:
            return True
        path = Path(self.config.target.path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.file[0].set_sinks(rr.FileSink(str(path)), default_blueprint=self.blueprint)
        except Exception as exc:  # any SDK or OS failure: report it, keep draining the socket
            self.report(f"failed: {path}: {type(exc).__name__}: {exc}")
            self.file = None
            return False
        return True

    def attach(self) -> None:
        """Attach the live sinks (may block for seconds: spawn, connect); the stream buffers meanwhile."""
        target = self.config.target
        if self.live is None:
            self.report(f"streaming to {target.describe()}")
            return
        try:
            sinks, uri, _ = make_sinks(target.model_copy(update={"path": None}))
            self.live[0].set_sinks(*sinks, default_blueprint=self.blueprint)
        except ViewerError as exc:
            self.report(f"failed: {exc}" + (f"; saving {target.path} only" if self.file is not None else ""))
            return
        except Exception as exc:  # any SDK failure: report it, keep draining the socket
            self.report(f"failed: {target.describe()}: {type(exc).__name__}: {exc}")
            return
        self.report(f"streaming to {target.describe()}", uri)

    def write(self, rows: np.ndarray, events: list[tuple], faults: list[tuple], final: bool = False) -> None:
        """A flush: the live stream gets it now, the file stream once a block is full (or at the end)."""
        if self.live is not None and (len(rows) or events or faults):
            self.live[1].write(rows, events, faults)
        if self.file is None:
            return
        if len(rows):
            self._file_rows.append(rows)
            self._file_ticks += len(rows)
        self._file_events.extend(events)
        self._file_faults.extend(faults)
        if self._file_ticks >= self.file_block_ticks or (final and (self._file_rows or self._file_events
                                                                     or self._file_faults)):
            block = np.concatenate(self._file_rows) if self._file_rows else np.empty((0, self.config.layout.width))
            self.file[1].write(block, self._file_events, self._file_faults)
            self._file_rows, self._file_events, self._file_faults, self._file_ticks = [], [], [], 0

    def run(self, frames: wire.FrameReader, early: Sequence[Any] = ()) -> None:
        """Every ``flush_s``: take whatever the socket holds and write it; on close/EOF, finish.

        The writer polls instead of waiting on the socket, so the daemon's ``send`` never wakes
        a process (a wake-up can preempt the sender on a busy CPU) and each flush is one block.
        """
        self.attach_file()
        self.attacher = threading.Thread(target=self.attach, name="rerun-attach", daemon=True)
        self.attacher.start()
        for pair in (self.live, self.file):
            if pair is not None:
                pair[1].log_static()
        width = self.config.layout.width
        flush_s = self.config.flush_s
        next_flush = time.monotonic() + flush_s
        messages, done = list(early), False  # frames that came in the same read as the config
        while True:
            rows: list[np.ndarray] = []
            events: list[tuple] = []
            faults: list[tuple] = []
            for msg in messages:
                if msg[0] == "rows":
                    _, n, raw, evs, fts = msg
                    rows.append(np.frombuffer(raw, dtype=np.float64).reshape(n, width))
                    events.extend(evs)
                    faults.extend(fts)
                elif msg[0] == "close":
                    done = True
            self.write(np.concatenate(rows) if rows else np.empty((0, width)), events, faults, final=done)
            if done:
                break
            time.sleep(max(0.0, next_flush - time.monotonic()))
            next_flush = max(next_flush + flush_s, time.monotonic())
            messages, done = self._receive(frames)  # at EOF (the daemon died) the next round is the last
        self.shutdown()

    def _receive(self, frames: wire.FrameReader) -> tuple[list[Any], bool]:
        """Everything the socket holds now, without waiting; (frames, EOF seen)."""
        messages: list[Any] = []
        while True:
            try:
                data = self.sock.recv(1 << 20, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return messages, False
            except OSError:
                return messages, True
            if not data:
                return messages, True
            messages.extend(frames.feed(data))

    def shutdown(self) -> None:
        """Flush and disconnect, each bounded; a watchdog ends the process if the SDK hangs."""
        watchdog = threading.Timer(self.config.watchdog_s, os._exit, (3,))
        watchdog.daemon = True
        watchdog.start()
        # the sinks must be attached before flushing, or a short run's data never reaches the .rrd
        attacher = getattr(self, "attacher", None)
        if attacher is not None:
            wait = SPAWN_WAIT_S if self.config.target.mode == "spawn" else ATTACH_WAIT_S
            attacher.join(min(wait, self.config.watchdog_s / 2))
        for stream in reversed(self.streams):  # the file first: it never waits on a network
            try:
                stream.flush(timeout_sec=self.config.flush_timeout_s)
            except Exception:  # a viewer that never answered: what it did not get is dropped
                pass
        threads = [threading.Thread(target=stream.disconnect, name="rerun-disconnect", daemon=True)
                   for stream in self.streams]
        deadline = time.monotonic() + self.config.disconnect_timeout_s
        for t in threads:
            t.start()
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))


def writer_process_main(argv: Optional[Sequence[str]] = None) -> None:
    """Entry of the writer process: ``argv[0]`` is the fd of its end of the socket pair."""
    args = list(sys.argv[1:] if argv is None else argv)
    sock = socket.socket(fileno=int(args[0]))
    sock.setblocking(True)
    frames = wire.FrameReader()
    config: Optional[wire.WriterConfig] = None
    early: list[Any] = []
    while config is None:
        data = sock.recv(1 << 20)
        if not data:
            os._exit(0)
        for msg in frames.feed(data):
            if config is None and msg[0] == "config":
                config = msg[1]
            elif config is not None:
                early.append(msg)
    code = 0
    try:
        _Writer(sock, config).run(frames, early)
    except BaseException:  # report whatever stopped the writer, then leave without teardown
        traceback.print_exc()
        code = 2
    finally:
        sys.stderr.flush()
        os._exit(code)  # skip interpreter teardown: the stream is flushed and disconnected (bounded)
