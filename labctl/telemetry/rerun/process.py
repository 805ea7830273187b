"""The daemon side of live Rerun telemetry: :class:`RerunTelemetry` runs the writer process
(:mod:`.child`) and hands it packed rows over a non-blocking socket.

Whatever the writer or its viewer does — stops reading (SIGSTOP, a viewer that never
answers), dies, writes garbage — the daemon never blocks and never buffers without bound:
frames wait in a buffer of at most ``max_pending_bytes`` and beyond it are dropped and
counted; ``close()`` takes at most ``close_wait_s`` and ``wait_closed(t)`` at most ``t``.
Rerun trouble never changes the run's outcome: it is counted (:meth:`fault_counts`) and
told (:attr:`status`, :meth:`trouble`).
"""

from __future__ import annotations

import collections
import os
import select
import socket
import subprocess
import sys
import time
import uuid
from array import array
from collections import deque
from typing import TYPE_CHECKING, Mapping, Optional

from labctl.runtime.placement import writer_cpus
from labctl.telemetry import TelemetrySample
from labctl.telemetry.rerun import wire
from labctl.telemetry.rerun.child import ENTRY
from labctl.telemetry.rerun.layout import RunLayout, event_tuple, fault_sample, pack_sample, wall_offset
from labctl.telemetry.rerun.target import RerunTarget

if TYPE_CHECKING:
    from labctl.profile import Profile

FAULT_CAUSES = ("writer_stalls", "writer_deaths", "writer_garbage", "writer_start_failed", "writer_killed_stopped",
                "sink_failed")
"""Causes counted in ``RerunTelemetry.faults`` (``fault_counts`` adds the two drop counts)."""
_POLL_READS = 8
"""Reads of writer status per ``consume`` at most (the writer sends a few messages a run)."""


FILE_BLOCK_S = (10.0, 120.0)
"""Bounds [s] of the ticks the writer holds before writing them to the ``.rrd`` (half the run)."""


def file_block_for(duration_s: float) -> float:
    """Ticks [s] per ``.rrd`` block: half the planned run, within :data:`FILE_BLOCK_S` — so a
    saved run has ~2–3 chunks per entity (``rerun rrd stats``' lower bound is ~1 for runs up to
    minutes) and the writer holds at most 120 s of rows (~50 kB/s for three robots)."""
    lo, hi = FILE_BLOCK_S
    return min(max(duration_s / 2.0, lo), hi)


class RerunTelemetry:
    """TelemetryConsumer that streams a run to Rerun through a writer process.

    ``start()`` launches the writer (``subprocess.Popen``, ~1 ms) and returns; the writer
    attaches its sinks (spawn/connect can take seconds) while already accepting rows, which
    the SDK buffers until a sink is attached. ``consume`` packs the batch and sends it without
    blocking; when the writer cannot keep up, frames wait in a bounded buffer
    (``max_pending_bytes``, beyond the kernel's ``socket_buffer_bytes`` each way) and beyond it
    are dropped and counted (``send_drops``). A writer that takes nothing for ``stall_s``
    while frames wait is reported stalled (it may be stopped or stuck in the SDK).
    ``close()`` hands over what is left within ``close_wait_s`` (it runs on the daemon's loop)
    and returns; the writer then finishes on its own within ``flush_timeout_s +
    disconnect_timeout_s`` (hard cap ``watchdog_s``); :meth:`wait_closed` waits for that.

    ``flush_s`` [s]: live sinks get a block this often, one chunk per entity per block; the
    entities do not grow with the robot count (3 for 3 or 12 robots, :class:`.writer.RerunWriter`),
    so 0.25 s is ≈12 chunks/s and a viewer sees the run ≤ ~0.3 s late: a viewer's cost grows
    with chunks, not rows (benchmarks/bench_viewer_lag.py, bench_rerun_chunks.py).
    ``file_block_s`` [s]: ticks per ``.rrd`` block (default :func:`file_block_for`).
    ``live_rate_hz`` [Hz]: ticks a second the live sinks get (every k-th tick by index, k =
    round(1 / (h · rate)); the ``.rrd`` gets every tick): a viewer's work grows with rows.

    Fault counters (:meth:`fault_counts`): ``dropped_hub``, ``dropped_send`` (samples),
    ``writer_stalls``, ``writer_deaths``, ``writer_garbage``, ``writer_start_failed``,
    ``writer_killed_stopped``, ``sink_failed`` (the writer could not attach its viewer or file).
    """

    name = "rerun"

    def __init__(
        self,
        profile: "Profile",
        target: RerunTarget,
        application_id: str = "labctl",
        recording_name: Optional[str] = None,
        *,
        recording_id: Optional[str] = None,
        queue_length: Optional[int] = None,
        flush_s: float = 0.25,
        file_block_s: Optional[float] = None,
        live_rate_hz: float = 50.0,
        max_pending_bytes: int = 8 * 1024 * 1024,
        socket_buffer_bytes: int = 4 * 1024 * 1024,
        close_wait_s: float = 0.01,
        stall_s: float = 2.0,
        flush_timeout_s: float = 2.0,
        disconnect_timeout_s: float = 6.0,
        watchdog_s: float = 20.0,
        python: str = sys.executable,
    ) -> None:
        self.profile = profile
        self.target = target
        self.layout = RunLayout.from_profile(profile)
        self.queue_length = int(queue_length) if queue_length is not None else max(int(round(2.0 / profile.tick_s)), 1)
        self.config = wire.WriterConfig(
            layout=self.layout,
            target=target,
            application_id=application_id,
            recording_id=recording_id or str(uuid.uuid4()),
            recording_name=recording_name or profile.name,
            flush_s=flush_s,
            file_block_s=file_block_s if file_block_s is not None else file_block_for(profile.duration_s),
            live_every=max(int(round(1.0 / (profile.tick_s * live_rate_hz))), 1),
            flush_timeout_s=flush_timeout_s,
            disconnect_timeout_s=disconnect_timeout_s,
            watchdog_s=watchdog_s,
        )
        self.max_pending_bytes = max_pending_bytes
        self.socket_buffer_bytes = socket_buffer_bytes
        self.close_wait_s = close_wait_s
        self.stall_s = stall_s
        self.python = python
        self._names = self.layout.names
        self._proc: Optional[subprocess.Popen] = None
        self._sock: Optional[socket.socket] = None
        self._out = bytearray()
        self._pending: deque[list[int]] = deque()  # [bytes of a frame not yet sent, its samples]
        self._in = wire.StatusReader()
        self._closed = False
        self._progress_at = 0.0  # time.monotonic() of the last byte the writer took
        self.stalled = False
        self.writer_dead = False
        self.hub_drops = 0
        self.send_drops = 0
        self.samples_sent = 0
        self.faults: collections.Counter[str] = collections.Counter()
        self.status = "not started"
        self.server_uri: Optional[str] = None
        self._wall_offset: Optional[float] = None  # Unix time − daemon clock [s], set at the first sample

    @property
    def drops(self) -> int:
        """Samples that never reached the writer: dropped by the hub queue or the send buffer."""
        return self.hub_drops + self.send_drops

    def fault_counts(self) -> Mapping[str, int]:
        """Rerun trouble by cause (running totals; samples for the ``dropped_*`` ones)."""
        counts = {"dropped_hub": self.hub_drops, "dropped_send": self.send_drops}
        counts.update((cause, self.faults[cause]) for cause in FAULT_CAUSES)
        return counts

    def trouble(self) -> Optional[str]:
        """A sentence when Rerun lost data or its writer misbehaved, else None."""
        counts = {k: v for k, v in self.fault_counts().items() if v}
        if not counts:
            return None
        return f"{self.status} ({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})"

    def start(self) -> None:
        """Launch the writer process; returns at once (idempotent). The writer runs SCHED_OTHER,
        niced, and off the calling (tick) thread's CPU when that thread is pinned (:data:`.child.ENTRY`):
        pin the tick first (``labctl run`` does, ``tests/test_run_writer_placement.py``)."""
        if self._proc is not None or self._closed:
            return
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            for sock in (parent, child):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.socket_buffer_bytes)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.socket_buffer_bytes)
        except OSError:
            pass
        cpus = writer_cpus(os.sched_getaffinity(0), os.cpu_count() or 1) if hasattr(os, "sched_getaffinity") else set()
        try:
            self._proc = subprocess.Popen(
                [self.python, "-c", ENTRY, str(child.fileno())] + ([",".join(map(str, sorted(cpus)))] if cpus else []),
                pass_fds=[child.fileno()],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                start_new_session=True,  # a Ctrl-C at the terminal must not cut the final flush
            )
        except OSError as exc:
            parent.close()
            self.writer_dead = True
            self.faults["writer_start_failed"] += 1
            self.status = f"failed: cannot start the Rerun writer: {exc}"
            return
        finally:
            child.close()
        parent.setblocking(False)
        self._sock = parent
        self.status = "starting"
        self._progress_at = time.monotonic()
        self._queue(wire.encode(("config", self.config)), 0)
        self._pump()

    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        """Pack a batch and hand it to the writer; never blocks."""
        if self._proc is None and not self._closed:
            self.start()
        self.hub_drops += dropped
        if not samples:
            return
        if self.writer_dead or self._sock is None:
            self.send_drops += len(samples)
            return
        row: list[float] = []
        events = []
        faults = []
        drops = self.drops
        names = self._names
        if self._wall_offset is None:
            self._wall_offset = wall_offset(samples[0].now, time.time(), time.monotonic())
        offset = self._wall_offset
        for s in samples:
            pack_sample(s, names, drops, row, offset)
            if s.out.events:
                events.extend(event_tuple(e) for e in s.out.events)
            if s.faults:
                faults.append(fault_sample(s))
        frame = wire.encode(("rows", len(samples), array("d", row).tobytes(), events, faults))
        if len(self._out) + len(frame) > self.max_pending_bytes:
            self.send_drops += len(samples)
        else:
            self._queue(frame, len(samples))
        self._pump()
        self._poll()
        self._watch_stall()

    def _queue(self, frame: bytes, samples: int) -> None:
        if not self._out:
            self._progress_at = time.monotonic()  # waiting starts now, not at the last send
        self._out += frame
        self._pending.append([len(frame), samples])

    def _pump(self) -> bool:
        """Send as much of the pending bytes as the socket takes now; False if the writer is gone."""
        sock = self._sock
        if sock is None or self.writer_dead:
            return False
        while self._out:
            try:
                sent = sock.send(self._out, socket.MSG_NOSIGNAL)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                self._writer_gone(f"writer gone: {exc.strerror or exc}")
                return False
            del self._out[:sent]
            self._account(sent)
            self._progress_at = time.monotonic()
        return True

    def _watch_stall(self) -> None:
        """Tell (once per episode) a writer that has taken nothing for ``stall_s`` while frames wait."""
        if self.writer_dead:
            return
        waiting = bool(self._out) and time.monotonic() - self._progress_at > self.stall_s
        if waiting and not self.stalled:
            self.stalled = True
            self.faults["writer_stalls"] += 1
            self.status = f"writer took nothing for {self.stall_s:g} s (stopped or stuck); dropping telemetry"
        elif self.stalled and not waiting:
            self.stalled = False
            self.status = "writer reading again"

    def _account(self, sent: int) -> None:
        pending = self._pending
        while sent and pending:
            head = pending[0]
            take = min(sent, head[0])
            head[0] -= take
            sent -= take
            if head[0] == 0:
                self.samples_sent += head[1]
                pending.popleft()

    def _drop_pending(self) -> None:
        self.send_drops += sum(n for _, n in self._pending)
        self._pending.clear()
        self._out.clear()

    def _writer_gone(self, why: str) -> None:
        if self.writer_dead:
            return
        self.writer_dead = True
        self.faults["writer_deaths"] += 1
        self._drop_pending()
        code = self._proc.poll() if self._proc is not None else None
        self.status = f"{why}" + (f" (exit code {code})" if code is not None else "")

    def _poll(self) -> None:
        """Read status messages from the writer without blocking (a bounded number of reads)."""
        sock = self._sock
        if sock is None or self.writer_dead:
            return
        for _ in range(_POLL_READS):
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._writer_gone(f"writer gone: {exc.strerror or exc}")
                return
            if not data:
                self._writer_gone("writer closed its socket")
                return
            try:
                messages = self._in.feed(data)
            except wire.WireError as exc:
                self.faults["writer_garbage"] += 1
                self._writer_gone(f"writer given up: {exc}")
                if self._proc is not None and self._proc.poll() is None:
                    self._proc.kill()
                return
            for text, uri in messages:
                self.status = text
                if text.startswith("failed:"):
                    self.faults["sink_failed"] += 1
                if uri:
                    self.server_uri = uri

    def close(self) -> None:
        """Hand the rest to the writer and return: on the daemon's loop, so a writer that does not
        take it within ``close_wait_s`` loses it (counted); the writer finishes by itself."""
        if self._closed:
            return
        self._closed = True
        sock = self._sock
        if sock is None:
            return
        deadline = time.monotonic() + self.close_wait_s
        if not self.writer_dead:
            self._queue(wire.encode(("close",)), 0)
            while self._pump() and self._out:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                select.select([], [sock], [], left)
        self._poll()
        if self._out:
            self.status += f"; closed with {sum(n for _, n in self._pending)} samples not handed to the writer"
            self._drop_pending()
        try:
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        sock.close()
        self._sock = None

    def wait_closed(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the writer to finish (e.g. before reading the .rrd).

        A writer still running then is left to finish by itself (it is bounded by its own
        timeouts), except a stopped one (SIGSTOP), which never would: that one is killed at
        once, without waiting, and counted (``writer_killed_stopped``).
        """
        proc = self._proc
        if proc is None:
            return True
        deadline = time.monotonic() + timeout_s
        while proc.poll() is None:
            if _stopped(proc.pid):
                proc.kill()
                self.faults["writer_killed_stopped"] += 1
                self.status = "writer was stopped (SIGSTOP) at the end of the run: killed"
                try:
                    proc.wait(0.5)
                except subprocess.TimeoutExpired:
                    pass
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                proc.wait(min(left, 0.05))
            except subprocess.TimeoutExpired:
                pass
        return True

    @property
    def writer_exit_code(self) -> Optional[int]:
        return None if self._proc is None else self._proc.poll()


def _stopped(pid: int) -> bool:
    """True when process ``pid`` is stopped by a signal (Linux ``/proc``; False elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (OSError, IndexError):
        return False
